//! Reading one run directory for a report, read-only.
//!
//! A report may be made of a run that is still going (or was killed): nothing here writes,
//! truncates or repairs a file, unlike `eval --resume`. What each file must hold:
//!
//! | file | when missing | when bad |
//! |---|---|---|
//! | `manifest.json` | error: not a run directory | error naming the field |
//! | `episodes.jsonl` | error | error naming the line; a torn *last* line is left out with a note, or is an error in a finished run |
//! | `ledger.jsonl` | error | the same |
//! | `metrics.json` | the run is *partial*: metrics are recomputed from the records | error naming line and column, or the field |
//!
//! A run is *finished* when `metrics.json` counts exactly the episodes of `episodes.jsonl`;
//! a `metrics.json` that counts fewer was left by an earlier attempt of a run resumed since,
//! and is not used.

use serde_json::{Map, Value};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use super::ReportError;
use crate::agents::EpisodeRecord;
use crate::benchmark::DatasetKind;
use crate::llm::CallRecord;
use crate::run::parse_episode_records;

/// What the manifest of a run says about it.
#[derive(Debug, Clone, PartialEq)]
pub struct RunManifest {
    /// The agent that ran (`manifest.agent`; `flexvln` for runs made before agents were
    /// chosen).
    pub agent: String,
    pub dataset: DatasetKind,
    pub split: String,
    /// The experiment file the run was started with.
    pub config_file: String,
    /// Episodes the run selected (`manifest.episodes`).
    pub selected: usize,
    pub started_unix_s: Option<u64>,
    /// How many times the run was resumed.
    pub resumed: usize,
    pub git_revision: Option<String>,
    /// `config.perception.source`: `annotations`, `precomputed` or `vlm`.
    pub perception_source: String,
    /// `config.planner.source` (`llm` for manifests written before the key existed).
    pub planner_source: String,
    /// The verifier ran on text (the rule of [`crate::run::dir::labels`]).
    pub text_verifier: bool,
    /// Whether the run's prompts carried the house regions' scenes (ground truth).
    pub scenes: bool,
    /// Role → (model key, provider model name), from `config.llm.roles` and `models`.
    pub roles: BTreeMap<String, (String, String)>,
    /// `(index, count)` of a shard.
    pub shard: Option<(u64, u64)>,
    /// Shards a merged run was joined from.
    pub merged_from: usize,
}

/// The files of one run directory, parsed.
#[derive(Debug, Clone)]
pub struct RunFiles {
    pub dir: PathBuf,
    /// The directory's name: the run's label.
    pub name: String,
    pub manifest: RunManifest,
    pub records: Vec<EpisodeRecord>,
    pub calls: Vec<CallRecord>,
    /// `metrics.json`, when it is the finished run's (see the module docs).
    pub metrics: Option<Map<String, Value>>,
    /// What a reader should know about the files (torn last lines, a stale metrics.json).
    pub notes: Vec<String>,
}

fn file_error(path: &Path, message: impl std::fmt::Display) -> ReportError {
    ReportError::File {
        path: path.to_path_buf(),
        message: message.to_string(),
    }
}

fn field_error(path: &Path, field: &str, expected: &str) -> ReportError {
    ReportError::Field {
        path: path.to_path_buf(),
        field: field.to_string(),
        expected: expected.to_string(),
    }
}

fn read_text(path: &Path, what: &str) -> Result<String, ReportError> {
    std::fs::read_to_string(path).map_err(|e| match e.kind() {
        std::io::ErrorKind::NotFound => file_error(path, format!("missing ({what})")),
        _ => file_error(path, e),
    })
}

fn read_json_object(path: &Path, text: &str) -> Result<Map<String, Value>, ReportError> {
    match serde_json::from_str::<Value>(text) {
        Ok(Value::Object(m)) => Ok(m),
        Ok(_) => Err(file_error(path, "expected a JSON object")),
        Err(e) => Err(ReportError::Line {
            path: path.to_path_buf(),
            line: e.line(),
            message: format!("not valid JSON (column {}): {e}", e.column()),
        }),
    }
}

impl RunManifest {
    /// The fields a report needs from `manifest.json` (already parsed); `path` names it.
    pub fn from_json(path: &Path, m: &Map<String, Value>) -> Result<RunManifest, ReportError> {
        let string = |field: &str| -> Result<String, ReportError> {
            m.get(field)
                .and_then(Value::as_str)
                .map(str::to_string)
                .ok_or_else(|| field_error(path, field, "a string"))
        };
        let name = string("dataset")?;
        let dataset: DatasetKind = name.parse().map_err(|_| {
            field_error(
                path,
                "dataset",
                &format!("one of reverie, r2r, cvdn, soon, not `{name}`"),
            )
        })?;
        let selected = m
            .get("episodes")
            .and_then(Value::as_array)
            .map(Vec::len)
            .ok_or_else(|| field_error(path, "episodes", "a list of episode ids"))?;
        let config = m
            .get("config")
            .and_then(Value::as_object)
            .ok_or_else(|| field_error(path, "config", "the experiment as an object"))?;
        let perception_source = config
            .get("perception")
            .and_then(|p| p.get("source"))
            .and_then(Value::as_str)
            .map(str::to_string)
            .ok_or_else(|| field_error(path, "config.perception.source", "a string"))?;
        let planner_source = config
            .get("planner")
            .and_then(|p| p.get("source"))
            .and_then(Value::as_str)
            .unwrap_or("llm")
            .to_string();
        let text_verifier = crate::run::dir::labels(&Value::Object(config.clone()))
            .iter()
            .any(|(k, _)| *k == "verifier_evidence");
        let provider = |key: &str| {
            m.get("models")
                .and_then(|ms| ms.get(key))
                .and_then(|x| x.get("model"))
                .and_then(Value::as_str)
                .unwrap_or(key)
                .to_string()
        };
        let mut roles = BTreeMap::new();
        if let Some(r) = config.get("llm").and_then(|l| l.get("roles")) {
            let r = r
                .as_object()
                .ok_or_else(|| field_error(path, "config.llm.roles", "an object of role = model key"))?;
            for (role, key) in r {
                let key = key
                    .as_str()
                    .ok_or_else(|| field_error(path, &format!("config.llm.roles.{role}"), "a model key"))?;
                roles.insert(role.clone(), (key.to_string(), provider(key)));
            }
        }
        let shard = m
            .get("shard")
            .filter(|s| !s.is_null())
            .map(|s| (s["index"].as_u64().unwrap_or(0), s["count"].as_u64().unwrap_or(0)));
        let agent = match m.get("agent") {
            None | Some(Value::Null) => "flexvln".to_string(),
            Some(Value::String(a)) => a.clone(),
            Some(_) => return Err(field_error(path, "agent", "the agent's name (a string)")),
        };
        Ok(RunManifest {
            agent,
            dataset,
            split: string("split")?,
            config_file: m.get("config_file").and_then(Value::as_str).unwrap_or("").to_string(),
            selected,
            started_unix_s: m.get("started_unix_s").and_then(Value::as_u64),
            resumed: m
                .get("resumed_unix_s")
                .and_then(Value::as_array)
                .map(Vec::len)
                .unwrap_or(0),
            git_revision: m.get("git_revision").and_then(Value::as_str).map(str::to_string),
            perception_source,
            planner_source,
            text_verifier,
            scenes: crate::run::config_uses_scenes(&Value::Object(config.clone())),
            roles,
            shard,
            merged_from: m
                .get("merged_from")
                .and_then(Value::as_array)
                .map(Vec::len)
                .unwrap_or(0),
        })
    }

    /// The config's file stem (`configs/reverie_val_unseen_gpt4o.toml` → `reverie_val_unseen_gpt4o`).
    pub fn config_name(&self) -> String {
        Path::new(&self.config_file)
            .file_stem()
            .and_then(|s| s.to_str())
            .unwrap_or("?")
            .to_string()
    }
}

/// Read the ledger without repairing it: the calls, and the 1-based number of a torn last
/// line left out.
fn read_ledger(path: &Path) -> Result<(Vec<CallRecord>, Option<usize>), ReportError> {
    let text = read_text(path, "every run writes its ledger from its start")?;
    let lines: Vec<&str> = text.lines().collect();
    let mut calls = Vec::with_capacity(lines.len());
    let mut torn = None;
    for (i, line) in lines.iter().enumerate() {
        if line.trim().is_empty() {
            continue;
        }
        match serde_json::from_str::<CallRecord>(line) {
            Ok(c) => calls.push(c),
            Err(_) if i + 1 == lines.len() && !text.ends_with('\n') => torn = Some(i + 1),
            Err(e) => {
                return Err(ReportError::Line {
                    path: path.to_path_buf(),
                    line: i + 1,
                    message: format!("not a ledger record: {e}"),
                })
            }
        }
    }
    Ok((calls, torn))
}

impl RunFiles {
    /// Read the run directory `dir` (see the module docs for what each file must hold).
    pub fn load(dir: &Path) -> Result<RunFiles, ReportError> {
        let manifest_path = dir.join("manifest.json");
        if !dir.is_dir() {
            return Err(file_error(
                dir,
                "not a directory (expected a run directory written by `flexvln eval` or `merge`)",
            ));
        }
        let text = read_text(
            &manifest_path,
            "is this a run directory? `flexvln eval` writes it first",
        )?;
        let manifest = RunManifest::from_json(&manifest_path, &read_json_object(&manifest_path, &text)?)?;

        let episodes_path = dir.join("episodes.jsonl");
        let text = read_text(&episodes_path, "every run writes it from its start")?;
        let parsed = parse_episode_records(&episodes_path, &text)?;
        let records = parsed.records;
        let (calls, ledger_torn) = read_ledger(&dir.join("ledger.jsonl"))?;

        let metrics_path = dir.join("metrics.json");
        let metrics = match std::fs::read_to_string(&metrics_path) {
            Ok(t) => Some(read_json_object(&metrics_path, &t)?),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => None,
            Err(e) => return Err(file_error(&metrics_path, e)),
        };
        let mut notes = Vec::new();
        let metrics = match metrics {
            Some(m) => {
                let counted = m
                    .get("episodes")
                    .and_then(Value::as_u64)
                    .ok_or_else(|| field_error(&metrics_path, "episodes", "a count of episodes"))?
                    as usize;
                let torn = usize::from(parsed.torn_line.is_some());
                if counted == records.len() + torn {
                    // A finished run: its files were complete when metrics.json was written.
                    if let Some(line) = parsed.torn_line {
                        return Err(ReportError::Line {
                            path: episodes_path,
                            line,
                            message: "torn record in a finished run (metrics.json counts it): the file is damaged"
                                .into(),
                        });
                    }
                    if let Some(line) = ledger_torn {
                        return Err(ReportError::Line {
                            path: dir.join("ledger.jsonl"),
                            line,
                            message: "torn record in a finished run: the file is damaged".into(),
                        });
                    }
                    Some(m)
                } else {
                    notes.push(format!(
                        "metrics.json counts {counted} episodes but episodes.jsonl holds {}: it is an earlier attempt's (the run was resumed); metrics are recomputed from the records",
                        records.len()
                    ));
                    None
                }
            }
            None => None,
        };
        if let Some(line) = parsed.torn_line {
            notes.push(format!(
                "episodes.jsonl: line {line} is torn (a write in progress or a crash) and is left out"
            ));
        }
        if let Some(line) = ledger_torn {
            notes.push(format!(
                "ledger.jsonl: line {line} is torn (a write in progress or a crash) and is left out"
            ));
        }
        let name = dir
            .canonicalize()
            .ok()
            .as_deref()
            .unwrap_or(dir)
            .file_name()
            .and_then(|n| n.to_str())
            .unwrap_or("run")
            .to_string();
        Ok(RunFiles {
            dir: dir.to_path_buf(),
            name,
            manifest,
            records,
            calls,
            metrics,
            notes,
        })
    }

    /// Finished: `metrics.json` is the run's own (see the module docs).
    pub fn finished(&self) -> bool {
        self.metrics.is_some()
    }
}
