//! The run directory: its files and how they are read and written.
//!
//! ```text
//! <out>/manifest.json     config (effective, and its hash), prompt hashes, models, git revision, episode list, start time
//! <out>/episodes.jsonl    one EpisodeRecord per finished episode (appended, fsynced)
//! <out>/ledger.jsonl      the gateway's per-call ledger
//! <out>/submission.json   the official submission file of the dataset
//! <out>/metrics.json      `flexvln score --json` of the submission (same code)
//! <out>/engine-<key>.log  the log of each local engine the run started (`spawn = true`)
//! ```

use std::collections::HashMap;
use std::io::Write;
use std::path::Path;

use super::{io, EvalError};
use crate::agents::{EndReason, EpisodeRecord};
use crate::benchmark::score::{score_entries, ScoreOptions, ScoringContext};
use crate::benchmark::submission;

pub fn read_manifest(dir: &Path) -> Result<serde_json::Value, EvalError> {
    let p = dir.join("manifest.json");
    let bytes = std::fs::read(&p).map_err(|e| io(&p, format!("{e} (is this a run directory?)")))?;
    serde_json::from_slice(&bytes).map_err(|e| io(&p, e))
}

/// The episode ids a manifest selected (`manifest.episodes`), in selection order.
pub fn manifest_episodes(m: &serde_json::Value) -> Option<Vec<String>> {
    m["episodes"]
        .as_array()
        .map(|a| a.iter().filter_map(|v| v.as_str().map(str::to_string)).collect())
}

/// Read `episodes.jsonl`; a torn last line (a crash mid-write) is dropped with a warning and
/// cut from the file. A bad line elsewhere is an error.
pub fn read_episode_records(path: &Path) -> Result<Vec<EpisodeRecord>, EvalError> {
    let text = match std::fs::read_to_string(path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(e) => return Err(io(path, e)),
    };
    let parsed = parse_episode_records(path, &text)?;
    if parsed.torn_line.is_some() {
        tracing::warn!(path = %path.display(), "dropping a torn last line of episodes.jsonl");
    }
    if parsed.whole_len < text.len() {
        let f = std::fs::OpenOptions::new()
            .write(true)
            .open(path)
            .map_err(|e| io(path, e))?;
        f.set_len(parsed.whole_len as u64).map_err(|e| io(path, e))?;
    } else if !text.is_empty() && !text.ends_with('\n') {
        // A complete last record without its newline: end the line before appending more.
        let mut f = std::fs::OpenOptions::new()
            .append(true)
            .open(path)
            .map_err(|e| io(path, e))?;
        f.write_all(b"\n").map_err(|e| io(path, e))?;
    }
    Ok(parsed.records)
}

/// What [`parse_episode_records`] found in the text of an `episodes.jsonl`.
#[derive(Debug, Clone)]
pub struct ParsedRecords {
    pub records: Vec<EpisodeRecord>,
    /// Bytes of the text that hold whole records (less than its length after a torn line).
    pub whole_len: usize,
    /// The 1-based number of a torn last line (a crash or a write in progress), left out.
    pub torn_line: Option<usize>,
}

/// Parse the text of `episodes.jsonl` without touching the file (readers of a run still in
/// progress must not). An unparseable last line is torn and left out; a bad line before it
/// is an error naming the line.
pub fn parse_episode_records(path: &Path, text: &str) -> Result<ParsedRecords, EvalError> {
    let mut records = Vec::new();
    let (mut whole_len, mut offset, mut torn_line) = (0, 0, None);
    let lines: Vec<&str> = text.split_inclusive('\n').collect();
    for (i, line) in lines.iter().enumerate() {
        offset += line.len();
        if line.trim().is_empty() {
            whole_len = offset;
            continue;
        }
        match serde_json::from_str::<EpisodeRecord>(line.trim_end()) {
            Ok(r) => {
                records.push(r);
                whole_len = offset;
            }
            Err(_) if i + 1 == lines.len() => torn_line = Some(i + 1),
            Err(e) => return Err(io(path, format!("line {}: not an episode record: {e}", i + 1))),
        }
    }
    Ok(ParsedRecords {
        records,
        whole_len,
        torn_line,
    })
}

/// Put `records` in split order and write `submission.json` and `metrics.json` (the
/// scorer's own output, over all the records) into `out`; returns the metrics. Used by
/// `eval` and `merge` alike.
pub(crate) fn write_results(
    scoring: &ScoringContext,
    records: &mut [EpisodeRecord],
    oracle: bool,
    scenes: bool,
    out: &Path,
) -> Result<serde_json::Value, EvalError> {
    let order: HashMap<&str, usize> = scoring
        .episodes
        .iter()
        .enumerate()
        .map(|(i, e)| (e.instr_id.as_str(), i))
        .collect();
    records.sort_by_key(|r| order.get(r.instr_id.as_str()).copied().unwrap_or(usize::MAX));
    let entries = submission_entries(records);
    let sub = submission::to_json(scoring.dataset, &entries);
    write_atomic(
        &out.join("submission.json"),
        serde_json::to_vec(&sub).unwrap_or_default().as_slice(),
    )?;
    let opts = ScoreOptions {
        expand: false,
        allow_missing: entries.len() < scoring.episodes.len(),
    };
    let mut metrics = score_entries(scoring, &entries, opts, "submission.json")?.to_json();
    // Results made with ground-truth annotations must say so.
    if oracle {
        metrics["perception_objects"] = ORACLE_NOTE.into();
    }
    if scenes {
        metrics["perception_scenes"] = SCENES_NOTE.into();
    }
    write_atomic(
        &out.join("metrics.json"),
        serde_json::to_vec_pretty(&metrics).unwrap_or_default().as_slice(),
    )?;
    Ok(metrics)
}

/// The submission entries of `records`, in their order, as a run scores them.
pub fn submission_entries(records: &[EpisodeRecord]) -> Vec<crate::benchmark::submission::Entry> {
    let mut entries: Vec<_> = records.iter().map(EpisodeRecord::entry).collect();
    // REVERIE scores grounding only when every entry names an object: an episode that ended
    // before locating anything names none (-1).
    if entries.iter().any(|e| e.pred_obj_id.is_some()) {
        for e in &mut entries {
            e.pred_obj_id.get_or_insert_with(|| "-1".to_string());
        }
    }
    entries
}

/// What `metrics.json` says when perception used ground-truth annotations.
pub const ORACLE_NOTE: &str =
    "REVERIE ground-truth object annotations (an oracle detector, stronger than the paper's Faster R-CNN)";

/// What `metrics.json` says when the prompts' scene descriptions came from the house regions.
pub const SCENES_NOTE: &str =
    "scene descriptions from CVDN's house regions and REVERIE's object annotations (ground truth, not an MLLM's description)";

/// Whether a run's effective config (the manifest's `config`) put the house regions' scenes
/// into its prompts (see [`crate::run::config::ExperimentConfig::uses_scenes`]). A manifest
/// from before scenes existed has no `perception.scenes`: its prompts had none.
pub fn config_uses_scenes(config: &serde_json::Value) -> bool {
    // The agent key is left out for FlexVLN, the default.
    config["perception"]["scenes"] == "regions"
        && config["run"]["mode"] != "follower"
        && config.get("agent").is_none_or(|a| a == "flexvln")
}

/// Write `bytes` to `path` atomically.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), EvalError> {
    let tmp = path.with_extension("tmp");
    std::fs::write(&tmp, bytes).map_err(|e| io(&tmp, e))?;
    std::fs::rename(&tmp, path).map_err(|e| io(path, e))
}

/// Hold `<dir>/.lock` exclusively for as long as the returned file lives (the OS drops it
/// when the process dies, SIGKILL included).
pub(crate) fn lock_dir(dir: &Path, what: &str) -> Result<std::fs::File, EvalError> {
    let p = dir.join(".lock");
    let f = std::fs::OpenOptions::new()
        .create(true)
        .truncate(false)
        .write(true)
        .open(&p)
        .map_err(|e| EvalError::Io {
            path: p.clone(),
            message: e.to_string(),
        })?;
    match f.try_lock() {
        Ok(()) => Ok(f),
        Err(std::fs::TryLockError::WouldBlock) => Err(EvalError::Selection(format!(
            "{}: another flexvln process is working on this {what}",
            dir.display()
        ))),
        Err(std::fs::TryLockError::Error(e)) => Err(EvalError::Io {
            path: p,
            message: e.to_string(),
        }),
    }
}

/// What makes two manifests the same experiment: these keys agree. A manifest written
/// before `config_sha256` hashed the effective experiment (it has no `config_hash`) is
/// compared by its `config`, the effective experiment it stored.
pub(crate) fn differences<'a>(old: &serde_json::Value, new: &serde_json::Value, keys: &[&'a str]) -> Vec<&'a str> {
    keys.iter()
        .copied()
        .filter(|k| match *k {
            "config_sha256" if old.get("config_hash").is_none() || new.get("config_hash").is_none() => {
                old["config"] != new["config"]
            }
            k => old[k] != new[k],
        })
        .collect()
}

/// Whether a record is one a fatal error cut short (its episode runs again on resume).
pub(crate) fn stopped_by_fatal(r: &EpisodeRecord) -> bool {
    r.end_reason == EndReason::Fatal
}
