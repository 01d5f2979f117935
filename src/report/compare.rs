//! Paired comparisons of run directories: `flexvln compare RUN_A RUN_B`, the report's
//! "Paired comparisons" section and the sweep summary's differences to its base run.
//!
//! The directories are read as the report reads them ([`RunFiles::load`]: read-only, a run
//! in progress is fine) and compared by [`crate::run::compare`]: every record scored with
//! the scorer `eval` uses, episodes that a fatal error stopped left out (and counted), the
//! statistics of [`crate::benchmark::compare`]. (The sweep's differences to its base run
//! are [`crate::run::compare::differences_to_base`].)

use std::path::Path;

use super::load::RunFiles;
use super::tables::{dataset_title, Align, Column, Table};
use super::{AnalysedRun, ReportError};
use crate::benchmark::compare::{compare, fmt_p, CompareError, Comparison, ScoredRun};
use crate::benchmark::score::ScoringContext;
use crate::benchmark::stats::CiOptions;
use crate::datadir::DataRoot;
use crate::run::compare::{compare_records, outcome_rows, RunCompareError};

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
    let (comparison, (fa, fb)) = compare_records(
        ctx,
        (names.0, &a.records, &a.dir.join("episodes.jsonl").display().to_string()),
        (names.1, &b.records, &b.dir.join("episodes.jsonl").display().to_string()),
        opts,
    )
    .map_err(|e| match e {
        RunCompareError::Compare(e) => ReportError::Compare(e),
        RunCompareError::Score(e) => ReportError::Score(e),
    })?;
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
