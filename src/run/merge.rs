//! `flexvln merge RUN_DIR... --out DIR`: join the shards of one run.
//!
//! The shards must come from the same experiment (config hash, prompt hashes, models,
//! dataset, split, episode selection, shard count); an episode may appear in one shard only.
//! A run of the same experiment whose selection differs is taken as a *part* when every
//! episode it selected is one the first run selected: that is how a slow run is finished by a
//! second process (`eval --episodes <the rest>` beside `eval --resume`). Metrics and cost are
//! recomputed from the per-episode records and ledger rows (never averaged from the shards'
//! own summaries); selected episodes that no run finished are counted and listed, not hidden.

use std::collections::HashSet;
use std::path::{Path, PathBuf};

use super::dir::{check_records, read_records_readonly, resolved, write_results, DirKind, Manifest, Purpose, RunDir};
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

/// Join `runs` into `out`. `out` must be new (or an empty directory); `force` lets it
/// replace an earlier merge's output (never a run of `eval`, a locked directory, or one that
/// holds an input). Nothing is written when a run does not belong, and the inputs are only
/// read.
pub fn merge(root: &DataRoot, runs: &[PathBuf], out: &Path, force: bool) -> Result<MergeSummary, EvalError> {
    let Some(first) = runs.first() else {
        return Err(EvalError::Selection("merge needs at least one run directory".into()));
    };
    // The output is none of the inputs, and holds none; no input holds it.
    let out_r = resolved(out);
    for r in runs {
        let r_r = resolved(r);
        if r_r == out_r || out_r.starts_with(&r_r) || r_r.starts_with(&out_r) {
            return Err(super::dir::DirError::IsInput {
                path: out.to_path_buf(),
                input: format!(
                    "or holds, or is inside, the run {} (merge into a new directory)",
                    r.display()
                ),
            }
            .into());
        }
    }
    // Claimed before anything is read, so a refused output costs nothing; removed again
    // (when this merge made it) if the inputs turn out not to belong together.
    let target = match RunDir::create(out, DirKind::Merge, None) {
        Ok(d) => d,
        Err(super::dir::DirError::Exists { .. }) if force => RunDir::replace_merge(out, runs)?,
        Err(e) => return Err(e.into()),
    };
    match merge_into(root, runs, first, &target) {
        Ok(m) => Ok(m),
        Err(e) => {
            target.abandon();
            Err(e)
        }
    }
}

/// The merge itself, into the claimed `target`.
fn merge_into(root: &DataRoot, runs: &[PathBuf], first: &Path, target: &RunDir) -> Result<MergeSummary, EvalError> {
    let base = Manifest::read(first)?;
    let mut records: Vec<EpisodeRecord> = Vec::new();
    let mut calls = Vec::new();
    let mut seen: HashSet<String> = HashSet::new();
    let mut shards = Vec::new();
    let base_ids: HashSet<&str> = base.episodes.iter().map(String::as_str).collect();
    let mut selection: Vec<String> = Vec::new();
    let mut selected: HashSet<String> = HashSet::new();
    for dir in runs {
        let m = Manifest::read(dir)?;
        // Named first: a mix of agents also differs in its config hash, but that says less.
        if m.agent != base.agent {
            return Err(EvalError::Selection(format!(
                "{}: not a shard of the same run as {}: it ran agent `{}`, {} ran `{}` (merge joins one agent's runs; `flexvln report` shows agents side by side)",
                dir.display(),
                first.display(),
                m.agent,
                first.display(),
                base.agent
            )));
        }
        let differ = m.differences(&base, Purpose::Merge);
        if !differ.is_empty() {
            return Err(EvalError::Selection(format!(
                "{}: not a shard of the same run as {}: {} differ",
                dir.display(),
                first.display(),
                differ.join(", ")
            )));
        }
        if m.selection_sha256 != base.selection_sha256 {
            // Not a shard: a part, if it selected only episodes the first run selected.
            if let Some(other) = m.episodes.iter().find(|id| !base_ids.contains(id.as_str())) {
                return Err(EvalError::Selection(format!(
                    "{}: not a shard of the same run as {}: selection_sha256 differs, and its episode {} is not among the {} episodes {} selected",
                    dir.display(),
                    first.display(),
                    crate::redact::escape_control(other),
                    base_ids.len(),
                    first.display()
                )));
            }
        } else if m.shard.map(|s| s.count) != base.shard.map(|s| s.count) {
            let count = |m: &Manifest| m.shard.map(|s| s.count.to_string()).unwrap_or_else(|| "null".into());
            return Err(EvalError::Selection(format!(
                "{}: shard count {} differs from {}'s {}",
                dir.display(),
                count(&m),
                first.display(),
                count(&base)
            )));
        }
        for id in &m.episodes {
            if selected.insert(id.clone()) {
                selection.push(id.clone());
            }
        }
        shards.push(m.shard);
        // Read only: a shard still running (or killed) is not repaired here.
        let path = dir.join("episodes.jsonl");
        let parsed = read_records_readonly(&path)?;
        check_records(&path, &parsed, &m.episodes)?;
        for r in parsed.records.into_iter().filter(super::dir::is_outcome) {
            if !seen.insert(r.instr_id.clone()) {
                return Err(EvalError::Selection(format!(
                    "{}: episode {} is also in another shard",
                    dir.display(),
                    crate::redact::escape_control(&r.instr_id)
                )));
            }
            records.push(r);
        }
        let ledger = dir.join("ledger.jsonl");
        if ledger.exists() {
            calls.extend(Ledger::read(&ledger)?);
        }
    }
    let dataset = base.dataset_kind()?;
    let scoring = ScoringContext::load(root, dataset, &base.split)?;
    let metrics = write_results(&scoring, &mut records, selection.len(), &base.config, target.path())?;
    let lines = |it: &mut dyn Iterator<Item = String>| it.map(|l| l + "\n").collect::<String>();
    target.write(
        "episodes.jsonl",
        lines(&mut records.iter().filter_map(|r| serde_json::to_string(r).ok())).as_bytes(),
    )?;
    target.write(
        "ledger.jsonl",
        lines(&mut calls.iter().filter_map(|c| serde_json::to_string(c).ok())).as_bytes(),
    )?;
    let mut manifest = base.clone();
    manifest.shard = None;
    manifest.merged_from = Some(runs.iter().map(|r| resolved(r)).collect());
    manifest.merged_shards = Some(shards.clone());
    manifest.episodes = records.iter().map(|r| r.instr_id.clone()).collect();
    let missing: Vec<String> = selection.iter().filter(|id| !seen.contains(*id)).cloned().collect();
    manifest.missing_episodes = Some(missing.clone());
    target.write_manifest(&manifest)?;
    Ok(MergeSummary {
        episodes: records.len(),
        metrics,
        ledger: LedgerSummary::from_records(&calls),
        selected: selection.len(),
        missing,
    })
}
