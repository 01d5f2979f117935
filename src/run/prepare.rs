//! Preparing a run: the experiment loaded and checked, the episodes chosen, the manifest
//! written, what an earlier process recorded read back ([`prepare`]); and finishing it
//! ([`PreparedRun::finish`]: submission and metrics). [`SharedData`] is what the runs of a
//! session load once. The session ([`super::session`]) executes prepared runs; nothing here
//! depends on it.

use serde_json::json;
use sha2::{Digest, Sha256};
use std::collections::HashMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use super::config::{ExperimentConfig, InstructionSource};
use super::dir::{
    differences, lock_dir, manifest_episodes, read_episode_records, read_manifest, stopped_by_fatal, write_atomic,
    write_results,
};
use super::{io, EvalError};
use crate::actors::flexvln::locator::EmbedderFactory;
use crate::agents::flexvln::followers::spec::{FollowerSpec, KEYWORD};
use crate::agents::flexvln::followers::world::{FollowerWorld, RegionIndex};
use crate::agents::flexvln::locator::Ranker;
use crate::agents::flexvln::perception::precomputed::PrecomputedObservations;
use crate::agents::flexvln::perception::{PerceptionSource, SceneSource, Scenes};
use crate::agents::{AgentKind, EpisodeRecord};
use crate::benchmark::objects::ObjectIndex;
use crate::benchmark::score::ScoringContext;
use crate::datadir::DataRoot;
use crate::llm::Ledger;
use crate::models::embedding::TextEmbedder;
use crate::prompts::PromptSet;

#[derive(Debug, Clone, Default)]
pub struct EvalOptions {
    pub config: PathBuf,
    pub out: PathBuf,
    pub limit: Option<usize>,
    pub episodes: Option<Vec<String>>,
    pub concurrency: Option<usize>,
    pub max_usd: Option<f64>,
    pub progress: bool,
    /// Run only shard `index` of `count` of the selected episodes (round-robin, so every
    /// shard gets a mix of scans).
    pub shard: Option<(usize, usize)>,
    /// Continue the run in `out` (its manifest must match): finished episodes are kept,
    /// the others (and those a fatal error stopped) run.
    pub resume: bool,
    /// Crash test: inject panics into every model actor during the run.
    #[doc(hidden)]
    pub chaos: Option<ChaosPlan>,
}

/// When and how often the crash test makes the model actors panic.
#[doc(hidden)]
#[derive(Debug, Clone, Copy)]
pub struct ChaosPlan {
    pub every: std::time::Duration,
    pub times: u32,
}

impl EvalOptions {
    /// Options to resume the run in `dir`: the experiment file is the one its manifest names.
    pub fn resuming(dir: &Path) -> Result<EvalOptions, EvalError> {
        let m = read_manifest(dir)?;
        let config = m["config_file"]
            .as_str()
            .map(PathBuf::from)
            .ok_or_else(|| EvalError::Selection(format!("{}: manifest.json has no config_file", dir.display())))?;
        // The run's own episode selection (it may have been --limit or --episodes).
        let episodes = manifest_episodes(&m);
        Ok(EvalOptions {
            config,
            out: dir.to_path_buf(),
            resume: true,
            episodes,
            ..Default::default()
        })
    }
}
/// What a finished run reports.
#[derive(Debug, Clone)]
pub struct EvalSummary {
    pub out: PathBuf,
    pub episodes: usize,
    pub metrics: serde_json::Value,
    pub ledger: crate::llm::LedgerSummary,
    pub end_reasons: std::collections::BTreeMap<String, usize>,
    pub wall_s: f64,
    /// Restarts of the supervised model actors and the gateway during the run.
    pub model_restarts: u32,
    /// Crashes of local engines recovered during the session.
    pub engine_restarts: u32,
    /// Mean seconds per episode of the episodes run now (from start to record).
    pub mean_episode_s: f64,
    /// Episodes that were in flight at once.
    pub concurrency: usize,
}

/// A run ready to execute: its directory holds its manifest, the episodes still to run are
/// chosen, what an earlier process recorded is read back (on `--resume`).
pub struct PreparedRun {
    pub name: String,
    pub out: PathBuf,
    pub config: ExperimentConfig,
    pub scoring: Arc<ScoringContext>,
    pub objects: Arc<ObjectIndex>,
    pub precomputed: Option<Arc<PrecomputedObservations>>,
    pub embedder: Option<EmbedderFactory>,
    /// What the trained followers read (objects by heading, house regions), when any runs.
    pub follower_world: Option<Arc<FollowerWorld>>,
    /// The house regions' scenes, with `perception.scenes = "regions"`.
    pub scenes: Option<Arc<Scenes>>,
    /// The experiment file (relative `onnx:` follower paths start from its directory).
    pub config_path: PathBuf,
    /// The episodes to run now (finished ones left out on resume).
    pub episodes: Vec<crate::benchmark::Episode>,
    /// Records kept from earlier processes.
    pub previous: Vec<EpisodeRecord>,
    pub ledger: Arc<Ledger>,
    /// Overrides the config's `llm.max_usd` for this run.
    pub max_usd: Option<f64>,
    pub episodes_path: PathBuf,
    pub episodes_file: std::fs::File,
    pub started: std::time::Instant,
    /// Held while the run executes: no second process works on this directory meanwhile.
    _lock: std::fs::File,
    /// Position of each episode id in the split (for the progress line's SR).
    index: HashMap<String, usize>,
}

/// What the runs of a session load once: prompts, splits with their graphs and objects, the
/// embedding model.
pub struct SharedData {
    pub root: DataRoot,
    pub prompts: PromptSet,
    scoring: HashMap<(crate::benchmark::DatasetKind, String), Arc<ScoringContext>>,
    bboxes: Option<Arc<ObjectIndex>>,
    embedder: Option<EmbedderFactory>,
    /// What the trained followers read, per split (a sweep's runs share one).
    follower_worlds: HashMap<(crate::benchmark::DatasetKind, String), Arc<FollowerWorld>>,
    scenes: HashMap<(crate::benchmark::DatasetKind, String), Arc<Scenes>>,
}

impl SharedData {
    pub fn new(root: &DataRoot) -> Result<SharedData, EvalError> {
        Ok(SharedData {
            root: root.clone(),
            prompts: PromptSet::load(&PromptSet::default_dir())?,
            scoring: HashMap::new(),
            bboxes: None,
            embedder: None,
            follower_worlds: HashMap::new(),
            scenes: HashMap::new(),
        })
    }

    pub fn scoring(
        &mut self,
        kind: crate::benchmark::DatasetKind,
        split: &str,
    ) -> Result<Arc<ScoringContext>, EvalError> {
        if let Some(s) = self.scoring.get(&(kind, split.to_string())) {
            return Ok(s.clone());
        }
        let s = Arc::new(ScoringContext::load(&self.root, kind, split)?);
        self.scoring.insert((kind, split.to_string()), s.clone());
        Ok(s)
    }

    fn objects(&mut self, scoring: &ScoringContext) -> Result<Arc<ObjectIndex>, EvalError> {
        if let Some(o) = &scoring.objects {
            return Ok(o.clone());
        }
        if self.bboxes.is_none() {
            self.bboxes = Some(Arc::new(ObjectIndex::load(&self.root.reverie_bboxes())?));
        }
        Ok(self.bboxes.clone().unwrap_or_default())
    }

    /// What the trained followers read for a split (objects by heading, house regions), built
    /// once per session.
    fn follower_world(
        &mut self,
        scoring: &ScoringContext,
        objects: &ObjectIndex,
    ) -> Result<Arc<FollowerWorld>, EvalError> {
        let key = (scoring.dataset, scoring.split.clone());
        if let Some(w) = self.follower_worlds.get(&key) {
            return Ok(w.clone());
        }
        let regions = RegionIndex::load(&self.root)?;
        let w = Arc::new(FollowerWorld::build(&scoring.graphs, objects, &regions));
        self.follower_worlds.insert(key, w.clone());
        Ok(w)
    }

    /// The house regions' scenes of a split's graphs, built once per session.
    fn scenes(&mut self, scoring: &ScoringContext, objects: &ObjectIndex) -> Result<Arc<Scenes>, EvalError> {
        let key = (scoring.dataset, scoring.split.clone());
        if let Some(s) = self.scenes.get(&key) {
            return Ok(s.clone());
        }
        let regions = RegionIndex::load(&self.root)?;
        let s = Arc::new(Scenes::build(&scoring.graphs, objects, &regions));
        self.scenes.insert(key, s.clone());
        Ok(s)
    }

    fn embedder(&mut self) -> Result<EmbedderFactory, EvalError> {
        if let Some(e) = &self.embedder {
            return Ok(e.clone());
        }
        // Load once here so that a missing model is an error before any episode runs;
        // the actor reuses it, and reloads only after a crash.
        let first = Arc::new(
            TextEmbedder::load(&TextEmbedder::default_dir()).map_err(|e| EvalError::Embedding(e.to_string()))?,
        );
        let f: EmbedderFactory = Arc::new(move || Ok(first.clone()));
        self.embedder = Some(f.clone());
        Ok(f)
    }
}

/// Check, before anything runs, that every shared (Redis) limiter the config names is
/// reachable and agrees with the other processes' limits.
pub fn check_limiters(llm: &crate::llm::LlmConfig) -> Result<(), EvalError> {
    for (key, m) in &llm.models {
        if m.limiter.backend == crate::llm::config::LimiterBackend::Redis {
            crate::llm::limiter::redis::check(key, m, m.rpm, m.tpm)
                .map_err(|e| EvalError::Llm(crate::llm::LlmError::Config(e)))?;
        }
    }
    Ok(())
}

/// The episodes `opts` selects of the experiment's split (subset, `--episodes`, `--limit`,
/// fine instructions, then the shard), and the hash of the selection before sharding.
fn select_episodes(
    config: &ExperimentConfig,
    scoring: &ScoringContext,
    opts: &EvalOptions,
) -> Result<(Vec<crate::benchmark::Episode>, String), EvalError> {
    let mut episodes = config.run.subset.select(&scoring.episodes, config.run.seed);
    if let Some(ids) = &opts.episodes {
        let known: std::collections::HashSet<&str> = episodes.iter().map(|e| e.instr_id.as_str()).collect();
        if let Some(bad) = ids.iter().find(|i| !known.contains(i.as_str())) {
            return Err(EvalError::Selection(format!(
                "--episodes: `{bad}` is not an episode of {} {}",
                config.run.dataset.kind(),
                config.run.split
            )));
        }
        let wanted: std::collections::HashSet<&str> = ids.iter().map(String::as_str).collect();
        episodes.retain(|e| wanted.contains(e.instr_id.as_str()));
    }
    if let Some(n) = opts.limit {
        episodes.truncate(n);
    }
    if config.run.instructions == InstructionSource::Fine {
        // REVERIE `instructions_l`: the first fine-grained instruction of each episode.
        for e in &mut episodes {
            let Some(fine) = e.fine_instructions.first() else {
                return Err(EvalError::Selection(format!(
                    "run.instructions = \"fine\": episode {} of {} has no instructions_l (the v1 REVERIE split files carry them; data_v2 does not)",
                    e.instr_id, config.run.split
                )));
            };
            e.instruction = fine.clone();
        }
    }
    let selection_sha256 = hex::encode(Sha256::digest(
        episodes
            .iter()
            .map(|e| e.instr_id.as_str())
            .collect::<Vec<_>>()
            .join("\n")
            .as_bytes(),
    ));
    if let Some((index, count)) = opts.shard {
        if count == 0 || index >= count {
            return Err(EvalError::Selection(format!(
                "--shard {index}/{count}: expected i/n with 0 <= i < n"
            )));
        }
        episodes = episodes
            .into_iter()
            .enumerate()
            .filter(|(i, _)| i % count == index)
            .map(|(_, e)| e)
            .collect();
    }
    Ok((episodes, selection_sha256))
}

/// Load and check the experiment, choose the episodes, write the manifest, read back what
/// an earlier process recorded (`opts.resume`). `parent` is the session's ledger when the run
/// is one of several.
pub fn prepare(
    shared: &mut SharedData,
    opts: &EvalOptions,
    parent: Option<Arc<Ledger>>,
) -> Result<PreparedRun, EvalError> {
    let started = std::time::Instant::now();
    let config = ExperimentConfig::load(&opts.config)?;
    config.check_roles(&opts.config)?;
    let prompts = shared.prompts.clone();
    let kind = config.run.dataset.kind();
    let scoring = shared.scoring(kind, &config.run.split)?;
    let objects = shared.objects(&scoring)?;
    let (mut episodes, selection_sha256) = select_episodes(&config, &scoring, opts)?;
    let embedder = match (config.locator.ranker, kind) {
        (Ranker::Minilm, crate::benchmark::DatasetKind::Reverie) => Some(shared.embedder()?),
        _ => None,
    };
    let precomputed = match (&config.perception.source, &config.perception.file) {
        (PerceptionSource::Precomputed, Some(f)) => {
            // Relative to the experiment file.
            let f = if f.is_relative() {
                opts.config.parent().unwrap_or(Path::new(".")).join(f)
            } else {
                f.clone()
            };
            Some(Arc::new(PrecomputedObservations::load(&f)?))
        }
        _ => None,
    };
    check_limiters(&config.llm)?;
    std::fs::create_dir_all(&opts.out).map_err(|e| io(&opts.out, e))?;
    let lock = lock_dir(&opts.out, "run")?;
    // Keys inside base URLs never reach the run directory.
    let mut shown_config = config.clone();
    shown_config.llm = config.llm.redacted();
    let mut manifest = json!({
        "config_file": opts.config.display().to_string(),
        "agent": config.agent().name(),
        "config_sha256": config.sha256(),
        "config_hash": "effective",
        "config": shown_config,
        "prompts": prompts.hashes_where(|name| config.agent().reads_prompt(name)),
        "models": config.llm.models.iter().map(|(k, m)| (k.clone(), m.describe())).collect::<serde_json::Map<_, _>>(),
        "git_revision": crate::GIT_REVISION,
        "dataset": kind.name(),
        "split": config.run.split,
        "episodes": episodes.iter().map(|e| e.instr_id.clone()).collect::<Vec<_>>(),
        "selection_sha256": selection_sha256,
        "shard": opts.shard.map(|(i, n)| json!({"index": i, "count": n})),
        "started_unix_s": std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_secs()).unwrap_or(0),
        "perception_note": "annotations perception uses REVERIE's ground-truth object annotations (an oracle detector)",
    });
    let episodes_path = opts.out.join("episodes.jsonl");
    let mut previous: Vec<EpisodeRecord> = Vec::new();
    if opts.resume {
        let old = read_manifest(&opts.out)?;
        let differences = differences(
            &old,
            &manifest,
            &["config_sha256", "prompts", "models", "dataset", "split", "episodes"],
        );
        if !differences.is_empty() {
            return Err(EvalError::Selection(format!(
                "{}: resume refused: {} differ from the run's manifest (start a new run, or restore them)",
                opts.out.display(),
                differences.join(", ")
            )));
        }
        manifest["started_unix_s"] = old["started_unix_s"].clone();
        manifest["selection_sha256"] = old["selection_sha256"].clone();
        manifest["shard"] = old["shard"].clone();
        let mut resumed = old["resumed_unix_s"].as_array().cloned().unwrap_or_default();
        resumed.push(json!(std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_secs())
            .unwrap_or(0)));
        manifest["resumed_unix_s"] = json!(resumed);
        // Episodes a fatal error stopped were not evaluated: they run again.
        let all = read_episode_records(&episodes_path)?;
        let kept: Vec<EpisodeRecord> = all.iter().filter(|r| !stopped_by_fatal(r)).cloned().collect();
        if kept.len() != all.len() {
            let text: String = kept
                .iter()
                .filter_map(|r| serde_json::to_string(r).ok())
                .map(|l| l + "\n")
                .collect();
            write_atomic(&episodes_path, text.as_bytes())?;
        }
        let done: std::collections::HashSet<&str> = kept.iter().map(|r| r.instr_id.as_str()).collect();
        episodes.retain(|e| !done.contains(e.instr_id.as_str()));
        tracing::info!(
            kept = kept.len(),
            to_run = episodes.len(),
            "resuming {}",
            opts.out.display()
        );
        previous = kept;
    } else if episodes_path.exists() {
        return Err(EvalError::Selection(format!(
            "{} already holds a run: use --resume {} to continue it, or another --out",
            opts.out.display(),
            opts.out.display()
        )));
    }
    write_atomic(
        &opts.out.join("manifest.json"),
        serde_json::to_vec_pretty(&manifest).unwrap_or_default().as_slice(),
    )?;

    // What the trained followers read: objects by heading and house regions, per viewpoint.
    let trained = config.agent() == AgentKind::Flexvln
        && config.follower.models.iter().any(|m| match m {
            FollowerSpec::Http(_) => false,
            FollowerSpec::Builtin(n) => !KEYWORD.contains(&n.as_str()),
            FollowerSpec::Onnx(_) => true,
        });
    let follower_world = if trained {
        Some(shared.follower_world(&scoring, &objects)?)
    } else {
        None
    };

    let scenes = match config.perception.scenes {
        SceneSource::Regions if config.uses_scenes() => Some(shared.scenes(&scoring, &objects)?),
        _ => None,
    };

    let ledger_path = opts.out.join("ledger.jsonl");
    let earlier_calls = if opts.resume && ledger_path.exists() {
        Ledger::repair(&ledger_path)?;
        Ledger::read(&ledger_path)?
    } else {
        Vec::new()
    };
    let name = opts
        .out
        .file_name()
        .and_then(|n| n.to_str())
        .unwrap_or("run")
        .to_string();
    let mut ledger = Ledger::open(name.clone(), Some(&ledger_path))?;
    if let Some(p) = parent {
        ledger = ledger.with_parent(p);
    }
    let ledger = Arc::new(ledger);
    ledger.absorb(&earlier_calls);
    let episodes_file = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&episodes_path)
        .map_err(|e| io(&episodes_path, e))?;
    let index = scoring
        .episodes
        .iter()
        .enumerate()
        .map(|(i, e)| (e.instr_id.clone(), i))
        .collect();
    Ok(PreparedRun {
        name,
        out: opts.out.clone(),
        max_usd: None,
        config,
        scoring,
        objects,
        precomputed,
        embedder,
        follower_world,
        scenes,
        config_path: opts.config.clone(),
        episodes,
        previous,
        ledger,
        episodes_path,
        episodes_file,
        started,
        _lock: lock,
        index,
    })
}

impl PreparedRun {
    /// Whether an episode's record scores as a success (for the progress line; the same
    /// metric code as `score`).
    pub(crate) fn success(&self, rec: &EpisodeRecord) -> Option<bool> {
        let scoring = &self.scoring;
        let ep = scoring.episodes.get(*self.index.get(&rec.instr_id)?)?;
        let g = scoring.graphs.get(&ep.scan)?;
        let mut path: Vec<_> = rec.trajectory.iter().filter_map(|s| g.ix(&s.viewpoint)).collect();
        path.dedup();
        let outcome = crate::benchmark::metrics::Outcome {
            path: &path,
            pred_obj_id: rec.pred_obj_id.as_deref(),
            obj_heading: None,
            obj_elevation: None,
        };
        crate::benchmark::metrics::evaluate(g, scoring.objects.as_deref(), ep, &outcome)
            .ok()?
            .sr
            .map(|sr| sr > 0.5)
    }

    /// Append a finished episode's record (with its calls, tokens and cost from the ledger)
    /// to `episodes.jsonl`, fsynced.
    pub(crate) fn append(&mut self, rec: &mut EpisodeRecord) {
        if let Some(t) = self.ledger.episode_totals(&rec.instr_id) {
            rec.llm_calls = t.calls;
            rec.tokens = t.total_tokens();
            rec.cost_usd = t.cost_usd;
        }
        if let Ok(line) = serde_json::to_string(&rec) {
            if writeln!(self.episodes_file, "{line}")
                .and_then(|_| self.episodes_file.sync_data())
                .is_err()
            {
                tracing::error!(path = %self.episodes_path.display(), "cannot append to episodes.jsonl");
            }
        }
    }

    /// Write the submission and metrics over every record (earlier and new).
    pub fn finish(self, records: Vec<EpisodeRecord>, model_restarts: u32) -> Result<EvalSummary, EvalError> {
        if model_restarts > 0 {
            tracing::warn!(run = %self.name, model_restarts, "model actors were restarted during the run");
        }
        self.ledger.flush()?;
        let mean_episode_s = records.iter().map(|r| r.elapsed_s).sum::<f64>() / records.len().max(1) as f64;
        // Submission in split order, metrics by the scorer.
        let mut sorted = self.previous;
        sorted.extend(records);
        let oracle = self.config.perception.source != PerceptionSource::Precomputed;
        let metrics = write_results(&self.scoring, &mut sorted, oracle, self.config.uses_scenes(), &self.out)?;
        let mut end_reasons = std::collections::BTreeMap::new();
        for r in &sorted {
            *end_reasons.entry(r.end_reason.as_str().to_string()).or_insert(0) += 1;
        }
        Ok(EvalSummary {
            out: self.out,
            episodes: sorted.len(),
            metrics,
            ledger: self.ledger.summary(),
            end_reasons,
            wall_s: self.started.elapsed().as_secs_f64(),
            model_restarts,
            engine_restarts: 0,
            mean_episode_s,
            concurrency: 0,
        })
    }
}
