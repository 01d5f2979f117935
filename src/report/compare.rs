//! Paired comparisons of run directories: `flexvln compare RUN_A RUN_B`, the report's
//! "Paired comparisons" section and the sweep summary's differences to its base run.
//!
//! The directories are read as the report reads them ([`RunFiles::load`]: read-only, a run
//! in progress is fine) and every record is scored with the scorer `eval` uses; episodes
//! that a fatal error stopped are not outcomes and are left out of the comparison (and
//! counted). The statistics are [`crate::benchmark::compare`]'s.

use std::collections::HashMap;
use std::path::Path;

use super::load::RunFiles;
use super::tables::{dataset_title, Align, Column, Table};
use super::{AnalysedRun, ReportError};
use crate::benchmark::compare::{compare, fmt_p, CompareError, Comparison, ScoredRun};
use crate::benchmark::metrics::EpisodeMetrics;
use crate::benchmark::score::{score_entries, ScoreOptions, ScoreReport, ScoringContext};
use crate::benchmark::stats::CiOptions;
use crate::datadir::DataRoot;
use crate::pipeline::episode::EpisodeRecord;
use crate::pipeline::run::submission_entries;

/// Score a run's records (in split order) with the scorer `eval` uses.
pub fn score_records(
    ctx: &ScoringContext,
    records: &[EpisodeRecord],
    source: &str,
) -> Result<ScoreReport, ReportError> {
    let order: HashMap<&str, usize> = ctx
        .episodes
        .iter()
        .enumerate()
        .map(|(i, e)| (e.instr_id.as_str(), i))
        .collect();
    let mut sorted = records.to_vec();
    sorted.sort_by_key(|r| order.get(r.instr_id.as_str()).copied().unwrap_or(usize::MAX));
    let entries = submission_entries(&sorted);
    Ok(score_entries(
        ctx,
        &entries,
        ScoreOptions {
            expand: false,
            allow_missing: true,
        },
        source,
    )?)
}

/// The rows (and their scans) of `scored` whose records a fatal error did not stop, and how
/// many it did.
pub fn outcome_rows(scored: &ScoreReport, records: &[EpisodeRecord]) -> (Vec<EpisodeMetrics>, Vec<String>, usize) {
    let fatal: std::collections::HashSet<&str> = records
        .iter()
        .filter(|r| r.end_reason == "fatal")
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

/// A comparison of two run directories.
#[derive(Debug, Clone)]
pub struct RunComparison {
    pub dataset: crate::benchmark::DatasetKind,
    pub split: String,
    pub comparison: Comparison,
    /// Records of A and of B left out because a fatal error stopped them.
    pub fatal: (usize, usize),
    /// What a reader should know about the files (torn lines, partial runs).
    pub notes: Vec<String>,
}

impl RunComparison {
    /// `flexvln compare --json`: the comparison with `dataset`, `split` and `fatal_excluded`.
    pub fn to_json(&self) -> serde_json::Value {
        let mut v = serde_json::to_value(&self.comparison).unwrap_or_default();
        v["dataset"] = self.dataset.name().into();
        v["split"] = self.split.clone().into();
        v["fatal_excluded"] = serde_json::json!({"a": self.fatal.0, "b": self.fatal.1});
        if !self.notes.is_empty() {
            v["notes"] = self.notes.clone().into();
        }
        v
    }

    /// `flexvln compare`'s text.
    pub fn text(&self) -> String {
        let mut s = format!("{} {}\n", dataset_title(self.dataset), self.split);
        s.push_str(&self.comparison.table());
        if self.fatal != (0, 0) {
            s.push_str(&format!(
                "left out: episodes a fatal error stopped (not outcomes): {} in A, {} in B\n",
                self.fatal.0, self.fatal.1
            ));
        }
        for n in &self.notes {
            s.push_str(&format!("note: {n}\n"));
        }
        s
    }
}

/// Compare two loaded runs (`b` against `a`) scored against `ctx`; they must be of one
/// dataset and split.
pub fn compare_loaded(
    a: &RunFiles,
    b: &RunFiles,
    names: (&str, &str),
    ctx: &ScoringContext,
    opts: &CiOptions,
) -> Result<RunComparison, ReportError> {
    let (ma, mb) = (&a.manifest, &b.manifest);
    if (ma.dataset, &ma.split) != (mb.dataset, &mb.split) {
        return Err(CompareError::DifferentSplits {
            a: names.0.into(),
            b: names.1.into(),
            a_split: format!("{} {}", ma.dataset, ma.split),
            b_split: format!("{} {}", mb.dataset, mb.split),
        }
        .into());
    }
    let sa = score_records(ctx, &a.records, &a.dir.join("episodes.jsonl").display().to_string())?;
    let sb = score_records(ctx, &b.records, &b.dir.join("episodes.jsonl").display().to_string())?;
    let (ra, sca, fa) = outcome_rows(&sa, &a.records);
    let (rb, scb, fb) = outcome_rows(&sb, &b.records);
    let comparison = compare(
        ScoredRun {
            name: names.0,
            rows: &ra,
            scans: &sca,
        },
        ScoredRun {
            name: names.1,
            rows: &rb,
            scans: &scb,
        },
        opts,
    )?;
    let mut notes = Vec::new();
    for (name, f) in [(names.0, a), (names.1, b)] {
        for n in &f.notes {
            notes.push(format!("{name}: {n}"));
        }
        if !f.finished() {
            notes.push(format!(
                "{name}: partial run (no metrics.json yet): {} of {} selected episodes recorded",
                f.records.len(),
                f.manifest.selected
            ));
        }
    }
    Ok(RunComparison {
        dataset: ma.dataset,
        split: ma.split.clone(),
        comparison,
        fatal: (fa, fb),
        notes,
    })
}

/// `flexvln compare RUN_A RUN_B`: read both directories, score them, compare B with A.
pub fn compare_dirs(root: &DataRoot, a: &Path, b: &Path, opts: &CiOptions) -> Result<RunComparison, ReportError> {
    opts.validate().map_err(CompareError::from)?;
    let fa = RunFiles::load(a)?;
    let fb = RunFiles::load(b)?;
    let ctx = ScoringContext::load(root, fa.manifest.dataset, &fa.manifest.split)?;
    let (na, nb) = (a.display().to_string(), b.display().to_string());
    compare_loaded(&fa, &fb, (&na, &nb), &ctx, opts)
}

/// The report's paired comparisons: in each dataset and split with two or more runs, every
/// run against the first one given (the base), where they share episodes. One row per
/// metric.
pub fn compare_tables(runs: &[AnalysedRun], opts: &CiOptions) -> Vec<Table> {
    let mut groups: Vec<Vec<&AnalysedRun>> = Vec::new();
    for r in runs {
        let key = (r.summary.dataset, r.summary.split.as_str());
        match groups
            .iter_mut()
            .find(|g| (g[0].summary.dataset, g[0].summary.split.as_str()) == key)
        {
            Some(g) => g.push(r),
            None => groups.push(vec![r]),
        }
    }
    let c = |n: &str, align| Column { name: n.into(), align };
    let mut out = Vec::new();
    for g in groups.iter().filter(|g| g.len() >= 2) {
        let base = g[0];
        let (ra, sa, _) = outcome_rows(&base.scored, &base.files.records);
        let mut rows = Vec::new();
        let mut notes = Vec::new();
        let mut describe = None;
        for other in &g[1..] {
            let (rb, sb, _) = outcome_rows(&other.scored, &other.files.records);
            let result = compare(
                ScoredRun {
                    name: &base.summary.name,
                    rows: &ra,
                    scans: &sa,
                },
                ScoredRun {
                    name: &other.summary.name,
                    rows: &rb,
                    scans: &sb,
                },
                opts,
            );
            let cmp = match result {
                Ok(c) => c,
                Err(e) => {
                    notes.push(format!("{} is not compared: {e}", other.summary.name));
                    continue;
                }
            };
            if let Some(n) = &cmp.note {
                notes.push(format!("{} vs {}: {n}", other.summary.name, base.summary.name));
            }
            describe.get_or_insert_with(|| cmp.describe());
            for m in &cmp.metrics {
                let test = match m.discordant {
                    Some(d) => format!("{} {}:{}", m.test.label(), d.b_only, d.a_only),
                    None => m.test.label().to_string(),
                };
                rows.push(vec![
                    other.summary.name.clone(),
                    format!("{} / {} / {}", cmp.common, cmp.only_a, cmp.only_b),
                    m.key.to_uppercase().replace("NDTW", "nDTW").replace("SDTW", "sDTW"),
                    format!("{:.2}", m.a),
                    format!("{:.2}", m.b),
                    format!("{:+.2}{}", m.diff, if m.significant { " *" } else { "" }),
                    format!("[{:+.2}, {:+.2}]", m.ci.lo, m.ci.hi),
                    test,
                    fmt_p(m.p),
                    m.p_scans.map(fmt_p).unwrap_or_else(|| "–".into()),
                ]);
            }
        }
        notes.insert(
            0,
            format!(
                "B − A over the episodes both runs scored (episodes stopped by a fatal error left out), A = {} (the first run of this split given to the report). Interval: {}. * = the interval excludes 0 and the test rejects at the same level (p (scans) where scans are resampled, else p). McNemar k:l = episodes only B succeeds in : episodes only A succeeds in. Both tests treat episodes as independent; p (scans) is the sign-flip test over the scans' summed differences (docs/statistics.md).",
                base.summary.name,
                describe.unwrap_or_else(|| "–".into())
            ),
        );
        out.push(Table {
            id: format!(
                "compare-{}-{}",
                base.summary.dataset.name(),
                base.summary.split.replace('/', "-")
            ),
            title: format!(
                "Paired differences to {}: {} {}",
                base.summary.name,
                dataset_title(base.summary.dataset),
                base.summary.split
            ),
            groups: Vec::new(),
            lead: 0,
            columns: vec![
                c("Run (B)", Align::Left),
                c("Common / only A / only B", Align::Right),
                c("Metric", Align::Left),
                c("A", Align::Right),
                c("B", Align::Right),
                c("B − A", Align::Right),
                c(
                    &format!("{} % interval", crate::benchmark::stats::fmt_level(opts.level)),
                    Align::Right,
                ),
                c("Test", Align::Left),
                c("p", Align::Right),
                c("p (scans)", Align::Right),
            ],
            rows,
            notes,
        });
    }
    out
}

/// The sweep summary's differences to its base run: fills `vs_base` of every other row of
/// the sweep in `out` with the comparison's JSON (default intervals), or `{"error": …}` when
/// the runs cannot be compared (another split, no common episodes, unreadable files).
pub fn differences_to_base(
    shared: &mut crate::pipeline::run::SharedData,
    out: &Path,
    base: &str,
    rows: &mut [crate::pipeline::sweep::SummaryRow],
) {
    let opts = CiOptions::default();
    let base_files = RunFiles::load(&out.join(base));
    for r in rows.iter_mut().filter(|r| r.name != base) {
        let mut one = || -> Result<serde_json::Value, String> {
            let a = base_files.as_ref().map_err(|e| format!("base run: {e}"))?;
            let b = RunFiles::load(&out.join(&r.name)).map_err(|e| e.to_string())?;
            let ctx = shared
                .scoring(a.manifest.dataset, &a.manifest.split)
                .map_err(|e| e.to_string())?;
            let c = compare_loaded(a, &b, (base, &r.name), &ctx, &opts).map_err(|e| e.to_string())?;
            Ok(c.to_json())
        };
        r.vs_base = Some(one().unwrap_or_else(|e| serde_json::json!({ "error": e })));
    }
}
