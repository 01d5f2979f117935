//! `manifest.json`, typed: what a run is (the effective experiment, its prompts, models,
//! dataset, split and episode selection), where it read its inputs (absolute paths), the
//! command-line settings it runs with, and when it ran. [`Manifest::differences`] is the one
//! comparison of two runs' experiments: `eval --resume`, `merge` and `sweep --resume` all ask
//! it.

use serde::{Deserialize, Serialize};
use serde_json::{Map, Value};
use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use super::DirError;
use crate::benchmark::DatasetKind;

/// Shard `index` of `count` (round-robin over the selection).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Shard {
    pub index: usize,
    pub count: usize,
}

/// The command-line settings that change how a run behaves (not what its episodes send):
/// stored so that `--resume` applies them again. A flag given to the resume replaces its
/// value (and says so in the log).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct RunSettings {
    /// `--max-usd`: the run's budget (the dollars of every process that worked on it).
    #[serde(default)]
    pub max_usd: Option<f64>,
    /// `--concurrency`: episodes in flight (unset: the experiment's `run.concurrency`).
    #[serde(default)]
    pub concurrency: Option<usize>,
}

/// Where the run read its inputs, absolute, so that `--resume` from any directory reads the
/// same ones.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct RunPaths {
    /// The data root (`--data-dir`, `FLEXVLN_DATA`, ...).
    #[serde(default)]
    pub data_dir: Option<PathBuf>,
    /// The response cache (`llm.cache.dir`, made absolute from the working directory).
    #[serde(default)]
    pub cache_dir: Option<PathBuf>,
    /// The prompt files (`FLEXVLN_PROMPTS`, `./prompts` or the crate's).
    #[serde(default)]
    pub prompts_dir: Option<PathBuf>,
}

/// A run directory's `manifest.json`. Keys this version does not know (written by a newer
/// flexvln) are kept in `other` and written back as they were.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    /// The experiment file, absolute.
    pub config_file: PathBuf,
    /// The agent that ran (`flexvln` in manifests written before agents were chosen).
    #[serde(default = "default_agent")]
    pub agent: String,
    /// [`crate::run::ExperimentConfig::sha256`] of the effective experiment.
    pub config_sha256: String,
    /// `"effective"`: `config_sha256` hashes the effective experiment (absent in manifests
    /// written before it did; those are compared by their `config`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub config_hash: Option<String>,
    /// The effective experiment, as run (keys inside base URLs masked where the gateway
    /// masks them).
    pub config: Value,
    /// SHA-256 of each prompt file.
    pub prompts: BTreeMap<String, String>,
    /// Each model key: provider model and endpoint (or the spawned engine).
    pub models: Map<String, Value>,
    #[serde(default)]
    pub git_revision: Option<String>,
    /// `reverie`, `r2r`, `cvdn` or `soon`.
    pub dataset: String,
    pub split: String,
    /// The selected episodes (after `--limit`, `--episodes` and the shard), in order.
    pub episodes: Vec<String>,
    /// SHA-256 of the selection before sharding (equal for the shards of one run).
    #[serde(default)]
    pub selection_sha256: String,
    #[serde(default)]
    pub shard: Option<Shard>,
    #[serde(default)]
    pub started_unix_s: u64,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub resumed_unix_s: Vec<u64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub perception_note: Option<String>,
    #[serde(default)]
    pub settings: RunSettings,
    #[serde(default)]
    pub paths: RunPaths,
    /// A merged run: the run directories it was joined from.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub merged_from: Option<Vec<PathBuf>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub merged_shards: Option<Vec<Option<Shard>>>,
    /// A merged run: selected episodes that no run finished.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub missing_episodes: Option<Vec<String>>,
    #[serde(flatten)]
    pub other: Map<String, Value>,
}

fn default_agent() -> String {
    "flexvln".to_string()
}

/// What a comparison of two experiments is for (what must agree differs).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Purpose {
    /// `eval --resume`: the same experiment and the same episode selection.
    Resume,
    /// `merge`: the same experiment (selections are checked apart: shards and parts).
    Merge,
}

impl Manifest {
    pub const FILE: &'static str = "manifest.json";

    /// Read `<dir>/manifest.json`.
    pub fn read(dir: &Path) -> Result<Manifest, DirError> {
        let p = dir.join(Self::FILE);
        let bytes = std::fs::read(&p).map_err(|e| match e.kind() {
            std::io::ErrorKind::NotFound => DirError::NotARun {
                path: dir.to_path_buf(),
                what: "run",
            },
            _ => DirError::io(&p, e),
        })?;
        serde_json::from_slice(&bytes).map_err(|e| DirError::Invalid {
            path: p,
            message: e.to_string(),
        })
    }

    /// The dataset, parsed.
    pub fn dataset_kind(&self) -> Result<DatasetKind, DirError> {
        self.dataset.parse().map_err(|e: String| DirError::Invalid {
            path: PathBuf::from(Self::FILE),
            message: format!("dataset: {e}"),
        })
    }

    /// Whether perception used the ground-truth annotations (the metrics must say so).
    pub fn oracle_perception(&self) -> bool {
        self.config["perception"]["source"] != "precomputed"
    }

    /// What differs between this run's experiment and `other`'s, one readable line each
    /// (empty: the same experiment). The effective experiments are compared by hash and,
    /// where they differ, key by key.
    pub fn differences(&self, other: &Manifest, purpose: Purpose) -> Vec<String> {
        let mut out = Vec::new();
        let comparable_hashes = self.config_hash.is_some() && other.config_hash.is_some();
        let config_differs = if comparable_hashes {
            self.config_sha256 != other.config_sha256
        } else {
            // Manifests written before the hash covered the effective experiment.
            !config_differences(&self.config, &other.config).is_empty()
        };
        if config_differs {
            let keys = config_differences(&self.config, &other.config);
            if keys.is_empty() {
                out.push("config_sha256 (the effective experiment)".to_string());
            } else {
                out.push(format!("config_sha256 (the effective experiment: {})", keys.join("; ")));
            }
        }
        if self.prompts != other.prompts {
            let names: BTreeSet<&String> = self.prompts.keys().chain(other.prompts.keys()).collect();
            let changed: Vec<&str> = names
                .into_iter()
                .filter(|n| self.prompts.get(*n) != other.prompts.get(*n))
                .map(String::as_str)
                .collect();
            out.push(format!("prompts ({})", changed.join(", ")));
        }
        if self.models != other.models {
            let fields = config_differences(
                &Value::Object(self.models.clone()),
                &Value::Object(other.models.clone()),
            );
            if fields.is_empty() {
                out.push("models".to_string());
            } else {
                out.push(format!("models ({})", fields.join("; ")));
            }
        }
        if self.dataset != other.dataset {
            out.push(format!("dataset ({} vs {})", self.dataset, other.dataset));
        }
        if self.split != other.split {
            out.push(format!("split ({} vs {})", self.split, other.split));
        }
        if purpose == Purpose::Resume && self.episodes != other.episodes {
            out.push(format!(
                "episodes (the selection: {} vs {} episodes)",
                self.episodes.len(),
                other.episodes.len()
            ));
        }
        out
    }
}

/// Keys of the effective experiment that change when a run stops, never what an episode
/// sends: left out of its hash and of comparisons, so a resume may change them.
pub const OPERATIONAL_KEYS: [(&str, &str); 2] = [("run", "breaker_consecutive_failures"), ("run", "stop_grace_s")];

/// `config` without the [`OPERATIONAL_KEYS`].
pub fn without_operational(config: &Value) -> Value {
    let mut c = config.clone();
    for (table, key) in OPERATIONAL_KEYS {
        if let Some(t) = c.get_mut(table).and_then(Value::as_object_mut) {
            t.remove(key);
        }
    }
    c
}

/// The leaves (dotted keys) where two effective experiments differ, as `key: old -> new`.
pub fn config_differences(old: &Value, new: &Value) -> Vec<String> {
    fn leaves(prefix: &str, v: &Value, out: &mut BTreeMap<String, String>) {
        match v {
            Value::Object(m) => {
                for (k, v) in m {
                    let key = if prefix.is_empty() {
                        k.clone()
                    } else {
                        format!("{prefix}.{k}")
                    };
                    leaves(&key, v, out);
                }
            }
            other => {
                out.insert(prefix.to_string(), other.to_string());
            }
        }
    }
    let (mut a, mut b) = (BTreeMap::new(), BTreeMap::new());
    leaves("", &without_operational(old), &mut a);
    leaves("", &without_operational(new), &mut b);
    let keys: BTreeSet<&String> = a.keys().chain(b.keys()).collect();
    keys.into_iter()
        .filter(|k| a.get(*k) != b.get(*k))
        .map(|k| {
            format!(
                "{k}: {} -> {}",
                a.get(k).map(String::as_str).unwrap_or("(unset)"),
                b.get(k).map(String::as_str).unwrap_or("(unset)")
            )
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    fn manifest(config: Value) -> Manifest {
        serde_json::from_value(json!({
            "config_file": "/x/exp.toml", "config_sha256": "h", "config_hash": "effective",
            "config": config, "prompts": {"p": "1"}, "models": {}, "dataset": "reverie",
            "split": "val_unseen", "episodes": ["a", "b"], "agent": "navgpt", "future": 1,
        }))
        .unwrap()
    }

    #[test]
    fn unknown_keys_are_kept_and_differences_name_the_leaves() {
        let a = manifest(json!({"run": {"seed": 0, "stop_grace_s": 30}}));
        assert_eq!(a.agent, "navgpt");
        assert_eq!(a.other.get("future"), Some(&json!(1)));
        let back: Value = serde_json::to_value(&a).unwrap();
        assert_eq!((&back["agent"], &back["future"]), (&json!("navgpt"), &json!(1)));
        let mut b = manifest(json!({"run": {"seed": 1, "stop_grace_s": 5}}));
        b.config_sha256 = "other".into();
        let d = a.differences(&b, Purpose::Merge);
        assert_eq!(
            d,
            vec!["config_sha256 (the effective experiment: run.seed: 0 -> 1)".to_string()]
        );
        // The operational keys never differ.
        let mut c = manifest(json!({"run": {"seed": 0, "stop_grace_s": 5}}));
        c.episodes.pop();
        assert!(a.differences(&c, Purpose::Merge).is_empty());
        assert_eq!(a.differences(&c, Purpose::Resume).len(), 1);
    }
}
