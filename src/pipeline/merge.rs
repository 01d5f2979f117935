//! `flexvln merge RUN_DIR... --out DIR`: join the shards of one run.
//!
//! The shards must come from the same experiment (config hash, prompt hashes, models,
//! dataset, split, episode selection, shard count); an episode may appear in one shard only.
//! Metrics and cost are recomputed from the per-episode records and ledger rows (never
//! averaged from the shards' own summaries).

use serde_json::json;
use std::collections::HashSet;
use std::path::{Path, PathBuf};

use crate::benchmark::score::ScoringContext;
use crate::datadir::DataRoot;
use crate::llm::{Ledger, LedgerSummary};
use crate::pipeline::episode::EpisodeRecord;
use crate::pipeline::run::{read_episode_records, read_manifest, write_atomic, write_results, EvalError};

/// What a merge produced.
#[derive(Debug, Clone)]
pub struct MergeSummary {
    pub episodes: usize,
    pub metrics: serde_json::Value,
    pub ledger: LedgerSummary,
}

const SAME: [&str; 6] = ["config_sha256", "prompts", "models", "dataset", "split", "selection_sha256"];

pub fn merge(root: &DataRoot, runs: &[PathBuf], out: &Path) -> Result<MergeSummary, EvalError> {
    let Some(first) = runs.first() else { return Err(EvalError::Selection("merge needs at least one run directory".into())) };
    let base = read_manifest(first)?;
    let mut records: Vec<EpisodeRecord> = Vec::new();
    let mut calls = Vec::new();
    let mut seen: HashSet<String> = HashSet::new();
    let mut shards = Vec::new();
    for dir in runs {
        let m = read_manifest(dir)?;
        let differ: Vec<&str> = SAME.into_iter().filter(|k| m[*k] != base[*k]).collect();
        if !differ.is_empty() {
            return Err(EvalError::Selection(format!("{}: not a shard of the same run as {}: {} differ", dir.display(), first.display(), differ.join(", "))));
        }
        if m["shard"]["count"] != base["shard"]["count"] {
            return Err(EvalError::Selection(format!("{}: shard count {} differs from {}'s {}", dir.display(), m["shard"]["count"], first.display(), base["shard"]["count"])));
        }
        shards.push(m["shard"].clone());
        for r in read_episode_records(&dir.join("episodes.jsonl"))? {
            if !seen.insert(r.instr_id.clone()) {
                return Err(EvalError::Selection(format!("{}: episode {} is also in another shard", dir.display(), r.instr_id)));
            }
            records.push(r);
        }
        let ledger = dir.join("ledger.jsonl");
        if ledger.exists() {
            calls.extend(Ledger::read(&ledger)?);
        }
    }
    let dataset: crate::benchmark::DatasetKind = base["dataset"].as_str().unwrap_or("").parse().map_err(EvalError::Selection)?;
    let split = base["split"].as_str().unwrap_or("").to_string();
    let scoring = ScoringContext::load(root, dataset, &split)?;
    std::fs::create_dir_all(out).map_err(|e| EvalError::Io { path: out.to_path_buf(), message: e.to_string() })?;
    let metrics = write_results(&scoring, &mut records, base["config"]["perception"]["source"] != "precomputed", out)?;
    let lines = |it: &mut dyn Iterator<Item = String>| it.map(|l| l + "\n").collect::<String>();
    write_atomic(&out.join("episodes.jsonl"), lines(&mut records.iter().filter_map(|r| serde_json::to_string(r).ok())).as_bytes())?;
    write_atomic(&out.join("ledger.jsonl"), lines(&mut calls.iter().filter_map(|c| serde_json::to_string(c).ok())).as_bytes())?;
    let mut manifest = base.clone();
    manifest["shard"] = serde_json::Value::Null;
    manifest["merged_from"] = json!(runs.iter().map(|r| r.display().to_string()).collect::<Vec<_>>());
    manifest["merged_shards"] = json!(shards);
    manifest["episodes"] = json!(records.iter().map(|r| r.instr_id.clone()).collect::<Vec<_>>());
    write_atomic(&out.join("manifest.json"), serde_json::to_vec_pretty(&manifest).unwrap_or_default().as_slice())?;
    Ok(MergeSummary { episodes: records.len(), metrics, ledger: LedgerSummary::from_records(&calls) })
}
