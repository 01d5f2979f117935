//! A trained follower on ONNX Runtime: `model.onnx` (input `features` f32 `[rows, width]`,
//! output `scores` f32 `[rows]`), `vocab.txt` (its bag-of-words vocabulary) and `meta.json`
//! (kind, feature version, width) in one directory.
//!
//! The built-in models live in `models/followers/<name>/` of the repository (they are the
//! project's own artefacts, trained by `scripts/train_followers.py`); `$FLEXVLN_FOLLOWERS`
//! points elsewhere.

use ndarray::ArrayView2;
use ort::session::Session;
use ort::value::TensorRef;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use super::ensemble::{Follower, FollowerInput, Proposal};
use super::features::{
    to_logits, FeatureSpec, ModelKind, ParsedInstruction, StepRows, StepState, TextKind, Vocab, FEATURE_VERSION,
};
use super::world::FollowerWorld;

#[derive(Debug, thiserror::Error)]
pub enum FollowerModelError {
    #[error("{path}: {message}")]
    Load { path: PathBuf, message: String },
    #[error("follower {name}: {message}")]
    Run { name: String, message: String },
}

/// `meta.json` of a model directory.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ModelMeta {
    pub name: String,
    pub kind: ModelKind,
    pub feature_version: u32,
    pub width: usize,
    pub vocab_size: usize,
    /// What it was trained on and how (free text, for the README and reports).
    #[serde(default)]
    pub trained: serde_json::Value,
}

/// `$FLEXVLN_FOLLOWERS`, else `<crate root>/models/followers`, else `./models/followers`.
pub fn followers_root() -> PathBuf {
    if let Some(dir) = std::env::var_os("FLEXVLN_FOLLOWERS").filter(|d| !d.is_empty()) {
        return PathBuf::from(dir);
    }
    let crate_dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("models").join("followers");
    if crate_dir.is_dir() {
        return crate_dir;
    }
    std::env::current_dir()
        .unwrap_or_default()
        .join("models")
        .join("followers")
}

/// A loaded model: its feature layout and one ONNX Runtime session.
pub struct FollowerModel {
    pub meta: ModelMeta,
    pub spec: FeatureSpec,
    session: Session,
    path: PathBuf,
}

impl std::fmt::Debug for FollowerModel {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("FollowerModel")
            .field("meta", &self.meta)
            .field("path", &self.path)
            .finish_non_exhaustive()
    }
}

impl FollowerModel {
    /// Load from a model directory (or the `model.onnx` inside one).
    pub fn load(path: &Path) -> Result<FollowerModel, FollowerModelError> {
        let dir = if path.extension().is_some_and(|e| e == "onnx") {
            path.parent().unwrap_or(Path::new(".")).to_path_buf()
        } else {
            path.to_path_buf()
        };
        let model_path = if path.extension().is_some_and(|e| e == "onnx") {
            path.to_path_buf()
        } else {
            dir.join("model.onnx")
        };
        let load_err = |p: &Path, message: String| FollowerModelError::Load {
            path: p.to_path_buf(),
            message,
        };
        let meta_path = dir.join("meta.json");
        let bytes = std::fs::read(&meta_path).map_err(|e| {
            load_err(
                &meta_path,
                format!("{e} (a follower model directory holds model.onnx, vocab.txt and meta.json)"),
            )
        })?;
        let meta: ModelMeta = serde_json::from_slice(&bytes).map_err(|e| load_err(&meta_path, e.to_string()))?;
        if meta.feature_version != FEATURE_VERSION {
            return Err(load_err(&meta_path, format!("field `feature_version`: the model was trained on features v{}, this build computes v{FEATURE_VERSION}; retrain it", meta.feature_version)));
        }
        let vocab_path = dir.join("vocab.txt");
        let vocab = Vocab::load(&vocab_path).map_err(|m| load_err(&vocab_path, m))?;
        if vocab.len() != meta.vocab_size {
            return Err(load_err(
                &meta_path,
                format!(
                    "field `vocab_size`: {} but vocab.txt has {} words",
                    meta.vocab_size,
                    vocab.len()
                ),
            ));
        }
        let spec = FeatureSpec { kind: meta.kind, vocab };
        if spec.width() != meta.width {
            return Err(load_err(
                &meta_path,
                format!(
                    "field `width`: {} but a {} model with this vocabulary has {} features",
                    meta.width,
                    meta.kind.name(),
                    spec.width()
                ),
            ));
        }
        if !model_path.is_file() {
            return Err(load_err(&model_path, "not found".into()));
        }
        let env = crate::models::embedding::ort_environment(None).map_err(|e| load_err(&model_path, e.to_string()))?;
        let ort_err = |e: String| load_err(&model_path, e);
        let session = Session::builder(&env)
            .map_err(|e| ort_err(e.to_string()))?
            .with_intra_threads(1)
            .map_err(|e| ort_err(e.to_string()))?
            .with_inter_threads(1)
            .map_err(|e| ort_err(e.to_string()))?
            .commit_from_file(&model_path)
            .map_err(|e| ort_err(e.to_string()))?;
        let inputs: Vec<String> = session.inputs().iter().map(|i| i.name().to_string()).collect();
        let outputs: Vec<String> = session.outputs().iter().map(|o| o.name().to_string()).collect();
        if inputs != ["features"] || outputs != ["scores"] {
            return Err(load_err(
                &model_path,
                format!("expected input `features` and output `scores`, found inputs {inputs:?} outputs {outputs:?}"),
            ));
        }
        Ok(FollowerModel {
            meta,
            spec,
            session,
            path: model_path,
        })
    }

    /// Score rows of width `spec.width()`.
    pub fn score(&mut self, rows: &StepRows) -> Result<Vec<f32>, FollowerModelError> {
        let run = |m: String| FollowerModelError::Run {
            name: self.meta.name.clone(),
            message: m,
        };
        let n = rows.targets.len();
        let view = ArrayView2::from_shape((n, rows.width), &rows.data).map_err(|e| run(e.to_string()))?;
        let input = TensorRef::from_array_view(view).map_err(|e| run(e.to_string()))?;
        let outputs = self
            .session
            .run(ort::inputs!["features" => input])
            .map_err(|e| run(e.to_string()))?;
        let (shape, data) = outputs["scores"]
            .try_extract_tensor::<f32>()
            .map_err(|e| run(e.to_string()))?;
        if shape.iter().product::<i64>() != n as i64 {
            return Err(run(format!("output `scores` has shape {shape:?}, want [{n}]")));
        }
        Ok(data.to_vec())
    }
}

/// A trained model as a pipeline [`Follower`]: parses each new guidance once (the text of
/// all guidances so far and where the current one begins), builds the step's rows, scores
/// them, and returns logits over the neighbours and stop.
pub struct OnnxFollower {
    name: String,
    model: FollowerModel,
    world: Arc<FollowerWorld>,
    /// Parsed guidance text per (text, byte offset of the current guidance).
    parsed: HashMap<(String, usize, TextKind), Arc<ParsedInstruction>>,
}

impl OnnxFollower {
    pub fn new(name: String, model: FollowerModel, world: Arc<FollowerWorld>) -> OnnxFollower {
        OnnxFollower {
            name,
            model,
            world,
            parsed: HashMap::new(),
        }
    }
}

impl Follower for OnnxFollower {
    fn name(&self) -> &str {
        &self.name
    }

    fn propose(&mut self, input: &FollowerInput<'_>) -> Result<Proposal, String> {
        let places = self
            .world
            .scan(input.scan)
            .ok_or_else(|| format!("follower {}: no places for scan {}", self.name, input.scan))?;
        if self.parsed.len() > 4096 {
            self.parsed.clear();
        }
        let ins = self
            .parsed
            .entry((input.guidance.to_string(), input.guidance_start, input.kind))
            .or_insert_with(|| {
                Arc::new(ParsedInstruction::parse_at(
                    input.guidance,
                    input.guidance_start,
                    input.kind,
                ))
            })
            .clone();
        let state = StepState {
            graph: input.graph,
            places,
            current: input.current,
            heading: input.heading,
            moves: input.moves,
            visited: input.visited,
        };
        let rows = self.model.spec.rows(&ins, &state);
        let scores = self.model.score(&rows).map_err(|e| e.to_string())?;
        let (candidates, logits, stop) = to_logits(input.graph, input.current, &rows, &scores);
        Ok(Proposal {
            candidates,
            logits,
            stop,
        })
    }
}
