//! Run directories compared episode by episode: the records scored with `eval`'s scorer,
//! the episodes a fatal error stopped left out (they are not outcomes), then
//! [`crate::benchmark::compare`]'s statistics. `flexvln compare` and the report read the
//! directories through [`crate::report::load`]; the sweep summary's differences to its base
//! run ([`differences_to_base`]) read them here, read-only.

use serde_json::{json, Value};
use std::collections::{HashMap, HashSet};
use std::path::Path;

use super::dir::{parse_episode_records, read_manifest, stopped_by_fatal, submission_entries};
use super::prepare::SharedData;
use crate::agents::EpisodeRecord;
use crate::benchmark::compare::{compare, CompareError, Comparison, ScoredRun};
use crate::benchmark::metrics::EpisodeMetrics;
use crate::benchmark::score::{score_entries, ScoreError, ScoreOptions, ScoreReport, ScoringContext};
use crate::benchmark::stats::CiOptions;

/// Score a run's records (in split order) with the scorer `eval` uses; `source` names them
/// in errors.
pub fn score_records(ctx: &ScoringContext, records: &[EpisodeRecord], source: &str) -> Result<ScoreReport, ScoreError> {
    let order: HashMap<&str, usize> = ctx
        .episodes
        .iter()
        .enumerate()
        .map(|(i, e)| (e.instr_id.as_str(), i))
        .collect();
    let mut sorted = records.to_vec();
    sorted.sort_by_key(|r| order.get(r.instr_id.as_str()).copied().unwrap_or(usize::MAX));
    let entries = submission_entries(&sorted);
    score_entries(
        ctx,
        &entries,
        ScoreOptions {
            expand: false,
            allow_missing: true,
        },
        source,
    )
}

/// The rows (and their scans) of `scored` whose records a fatal error did not stop, and how
/// many it did.
pub fn outcome_rows(scored: &ScoreReport, records: &[EpisodeRecord]) -> (Vec<EpisodeMetrics>, Vec<String>, usize) {
    let fatal: HashSet<&str> = records
        .iter()
        .filter(|r| stopped_by_fatal(r))
        .map(|r| r.instr_id.as_str())
        .collect();
    let (rows, scans): (Vec<_>, Vec<_>) = scored
        .rows
        .iter()
        .zip(&scored.scans)
        .filter(|(r, _)| !fatal.contains(r.instr_id.as_str()))
        .map(|(r, s)| (r.clone(), s.clone()))
        .unzip();
    (rows, scans, fatal.len())
}

#[derive(Debug, thiserror::Error)]
pub enum RunCompareError {
    #[error(transparent)]
    Compare(#[from] CompareError),
    #[error(transparent)]
    Score(#[from] ScoreError),
}

/// Compare run B's records with run A's, both of `ctx`'s split: the comparison and the
/// records of A and of B left out because a fatal error stopped them.
pub fn compare_records(
    ctx: &ScoringContext,
    a: (&str, &[EpisodeRecord], &str),
    b: (&str, &[EpisodeRecord], &str),
    opts: &CiOptions,
) -> Result<(Comparison, (usize, usize)), RunCompareError> {
    let sa = score_records(ctx, a.1, a.2)?;
    let sb = score_records(ctx, b.1, b.2)?;
    let (ra, sca, fa) = outcome_rows(&sa, a.1);
    let (rb, scb, fb) = outcome_rows(&sb, b.1);
    let c = compare(
        ScoredRun {
            name: a.0,
            rows: &ra,
            scans: &sca,
        },
        ScoredRun {
            name: b.0,
            rows: &rb,
            scans: &scb,
        },
        opts,
    )?;
    Ok((c, (fa, fb)))
}

/// The sweep summary's differences to its base run: fills `vs_base` of every other row of
/// the sweep in `out` with the comparison's JSON (default intervals), or `{"error": …}` when
/// the runs cannot be compared (another split, no common episodes, unreadable files).
pub fn differences_to_base(shared: &mut SharedData, out: &Path, base: &str, rows: &mut [super::sweep::SummaryRow]) {
    let opts = CiOptions::default();
    let read = |name: &str| -> Result<(Value, Vec<EpisodeRecord>), String> {
        let dir = out.join(name);
        let m = read_manifest(&dir).map_err(|e| e.to_string())?;
        let path = dir.join("episodes.jsonl");
        let text = std::fs::read_to_string(&path).map_err(|e| format!("{}: {e}", path.display()))?;
        let records = parse_episode_records(&path, &text).map_err(|e| e.to_string())?.records;
        Ok((m, records))
    };
    let base_run = read(base);
    for r in rows.iter_mut().filter(|r| r.name != base) {
        let mut one = || -> Result<Value, String> {
            let (ma, ra) = base_run.as_ref().map_err(|e| format!("base run: {e}"))?;
            let (mb, rb) = read(&r.name)?;
            let split = |m: &Value| {
                format!(
                    "{} {}",
                    m["dataset"].as_str().unwrap_or("?"),
                    m["split"].as_str().unwrap_or("?")
                )
            };
            if split(ma) != split(&mb) {
                return Err(CompareError::DifferentSplits {
                    a: base.into(),
                    b: r.name.clone(),
                    a_split: split(ma),
                    b_split: split(&mb),
                }
                .to_string());
            }
            let kind = ma["dataset"]
                .as_str()
                .and_then(|d| d.parse().ok())
                .ok_or_else(|| format!("{base}: manifest.json: field `dataset`: expected a dataset name"))?;
            let ctx = shared
                .scoring(kind, ma["split"].as_str().unwrap_or_default())
                .map_err(|e| e.to_string())?;
            let (c, fatal) =
                compare_records(&ctx, (base, ra, base), (&r.name, &rb, &r.name), &opts).map_err(|e| e.to_string())?;
            let mut v = serde_json::to_value(&c).unwrap_or_default();
            v["fatal_excluded"] = json!({"a": fatal.0, "b": fatal.1});
            Ok(v)
        };
        r.vs_base = Some(one().unwrap_or_else(|e| json!({ "error": e })));
    }
}
