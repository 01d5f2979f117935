//! `flexvln merge RUN_DIR... --out DIR`: join the shards of one run.
//!
//! The shards must come from the same experiment (config hash, prompt hashes, models,
//! dataset, split, episode selection, shard count); an episode may appear in one shard only.
//! A run of the same experiment whose selection differs is taken as a *part* when every
//! episode it selected is one the first run selected: that is how a slow run is finished by a
//! second process (`eval --episodes <the rest>` beside `eval --resume`). Metrics and cost are
//! recomputed from the per-episode records and ledger rows (never averaged from the shards'
//! own summaries); selected episodes that no run finished are counted and listed, not hidden.

use serde_json::json;
use std::collections::HashSet;
use std::path::{Path, PathBuf};

use super::dir::{differences, manifest_episodes, read_episode_records, read_manifest, write_atomic, write_results};
use super::EvalError;
use crate::agents::EpisodeRecord;
use crate::benchmark::score::ScoringContext;
use crate::datadir::DataRoot;
use crate::llm::{Ledger, LedgerSummary};

/// What a merge produced.
#[derive(Debug, Clone)]
pub struct MergeSummary {
    pub episodes: usize,
    pub metrics: serde_json::Value,
    pub ledger: LedgerSummary,
    /// Episodes the runs selected (the union of their manifests' `episodes`).
    pub selected: usize,
    /// Selected episodes that no run finished, in selection order.
    pub missing: Vec<String>,
}

/// The agent a manifest records (`flexvln` for runs made before agents were chosen).
pub fn manifest_agent(m: &serde_json::Value) -> String {
    m["agent"].as_str().unwrap_or("flexvln").to_string()
}

/// What makes two runs the same experiment.
const SAME: [&str; 5] = ["config_sha256", "prompts", "models", "dataset", "split"];

pub fn merge(root: &DataRoot, runs: &[PathBuf], out: &Path) -> Result<MergeSummary, EvalError> {
    let Some(first) = runs.first() else {
        return Err(EvalError::Selection("merge needs at least one run directory".into()));
    };
    let base = read_manifest(first)?;
    let mut records: Vec<EpisodeRecord> = Vec::new();
    let mut calls = Vec::new();
    let mut seen: HashSet<String> = HashSet::new();
    let mut shards = Vec::new();
    let base_ids: HashSet<String> = manifest_episodes(&base).unwrap_or_default().into_iter().collect();
    let mut selection: Vec<String> = Vec::new();
    let mut selected: HashSet<String> = HashSet::new();
    let base_agent = manifest_agent(&base);
    for dir in runs {
        let m = read_manifest(dir)?;
        // Named first: a mix of agents also differs in its config hash, but that says less.
        let agent = manifest_agent(&m);
        if agent != base_agent {
            return Err(EvalError::Selection(format!(
                "{}: not a shard of the same run as {}: it ran agent `{agent}`, {} ran `{base_agent}` (merge joins one agent's runs; `flexvln report` shows agents side by side)",
                dir.display(),
                first.display(),
                first.display()
            )));
        }
        let differ = differences(&m, &base, &SAME);
        if !differ.is_empty() {
            return Err(EvalError::Selection(format!(
                "{}: not a shard of the same run as {}: {} differ",
                dir.display(),
                first.display(),
                differ.join(", ")
            )));
        }
        let ids = manifest_episodes(&m).unwrap_or_default();
        if m["selection_sha256"] != base["selection_sha256"] {
            // Not a shard: a part, if it selected only episodes the first run selected.
            if let Some(other) = ids.iter().find(|id| !base_ids.contains(*id)) {
                return Err(EvalError::Selection(format!(
                    "{}: not a shard of the same run as {}: selection_sha256 differs, and its episode {other} is not among the {} episodes {} selected",
                    dir.display(),
                    first.display(),
                    base_ids.len(),
                    first.display()
                )));
            }
        } else if m["shard"]["count"] != base["shard"]["count"] {
            return Err(EvalError::Selection(format!(
                "{}: shard count {} differs from {}'s {}",
                dir.display(),
                m["shard"]["count"],
                first.display(),
                base["shard"]["count"]
            )));
        }
        for id in ids {
            if selected.insert(id.clone()) {
                selection.push(id);
            }
        }
        shards.push(m["shard"].clone());
        for r in read_episode_records(&dir.join("episodes.jsonl"))? {
            if !seen.insert(r.instr_id.clone()) {
                return Err(EvalError::Selection(format!(
                    "{}: episode {} is also in another shard",
                    dir.display(),
                    r.instr_id
                )));
            }
            records.push(r);
        }
        let ledger = dir.join("ledger.jsonl");
        if ledger.exists() {
            calls.extend(Ledger::read(&ledger)?);
        }
    }
    let dataset: crate::benchmark::DatasetKind = base["dataset"]
        .as_str()
        .unwrap_or("")
        .parse()
        .map_err(EvalError::Selection)?;
    let split = base["split"].as_str().unwrap_or("").to_string();
    let scoring = ScoringContext::load(root, dataset, &split)?;
    std::fs::create_dir_all(out).map_err(|e| EvalError::Io {
        path: out.to_path_buf(),
        message: e.to_string(),
    })?;
    let metrics = write_results(
        &scoring,
        &mut records,
        base["config"]["perception"]["source"] != "precomputed",
        super::dir::config_uses_scenes(&base["config"]),
        out,
    )?;
    let lines = |it: &mut dyn Iterator<Item = String>| it.map(|l| l + "\n").collect::<String>();
    write_atomic(
        &out.join("episodes.jsonl"),
        lines(&mut records.iter().filter_map(|r| serde_json::to_string(r).ok())).as_bytes(),
    )?;
    write_atomic(
        &out.join("ledger.jsonl"),
        lines(&mut calls.iter().filter_map(|c| serde_json::to_string(c).ok())).as_bytes(),
    )?;
    let mut manifest = base.clone();
    manifest["shard"] = serde_json::Value::Null;
    manifest["merged_from"] = json!(runs.iter().map(|r| r.display().to_string()).collect::<Vec<_>>());
    manifest["merged_shards"] = json!(shards);
    manifest["episodes"] = json!(records.iter().map(|r| r.instr_id.clone()).collect::<Vec<_>>());
    let missing: Vec<String> = selection.iter().filter(|id| !seen.contains(*id)).cloned().collect();
    manifest["missing_episodes"] = json!(missing);
    write_atomic(
        &out.join("manifest.json"),
        serde_json::to_vec_pretty(&manifest).unwrap_or_default().as_slice(),
    )?;
    Ok(MergeSummary {
        episodes: records.len(),
        metrics,
        ledger: LedgerSummary::from_records(&calls),
        selected: selection.len(),
        missing,
    })
}
