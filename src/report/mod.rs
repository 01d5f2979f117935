//! `flexvln report RUN_DIR... [--out report.html]`: what a set of runs did, as one
//! self-contained HTML page and the same tables in Markdown.
//!
//! Everything comes from the run directories' own files ([`load`]), never from averages:
//! finished runs' metrics are their `metrics.json`; a run still in progress (no
//! `metrics.json` yet) is scored per episode from the records it has, with the same scorer
//! `eval` uses, and labelled *partial*. Per-episode metrics are always recomputed from the
//! records (for the outcome counts and the plots), and a `metrics.json` that disagrees with
//! them is pointed out.
//!
//! The page ([`html`]) holds, in order: the runs; one metric table per dataset and split laid
//! out like the paper's tables, one row per run, labelled with its config, LLMs and
//! perception source (oracle annotations are flagged; CVDN-target is "reconstructed");
//! Table XII's cost columns per run and per role; latency percentiles per model; outcomes and
//! failure reasons by count; and trajectory plots ([`plot`]) for a capped number of
//! episodes per run (the first `--plots N` in split order plus up to N failed ones), each in
//! a closed `<details>` so that a page of thousands of episodes stays light. No external
//! resource of any kind: CSS, SVG and a few lines of script are inline.
//!
//! ```text
//! flexvln report runs/rvu-gpt4o runs/rvu-gpt4o-mini --out report.html   # + report.md
//! ```

pub mod compare;
pub mod html;
pub mod load;
pub mod plot;
pub mod tables;

use std::collections::{BTreeMap, BTreeSet, HashMap, HashSet};
use std::path::PathBuf;

use crate::benchmark::compare::CompareError;
use crate::benchmark::metrics::EpisodeMetrics;
use crate::benchmark::score::{score_entries, ScoreError, ScoreOptions, ScoreReport, ScoringContext};
use crate::benchmark::stats::CiOptions;
use crate::benchmark::DatasetKind;
use crate::datadir::DataRoot;
use crate::llm::LedgerSummary;
use crate::run::{submission_entries, EvalError, ORACLE_NOTE, SCENES_NOTE};
use load::RunFiles;
use tables::{RunStatus, RunSummary, Table};

#[derive(Debug, thiserror::Error)]
pub enum ReportError {
    #[error("{path}: {message}")]
    File { path: PathBuf, message: String },
    #[error("{path}: line {line}: {message}")]
    Line {
        path: PathBuf,
        line: usize,
        message: String,
    },
    #[error("{path}: field `{field}`: expected {expected}")]
    Field {
        path: PathBuf,
        field: String,
        expected: String,
    },
    #[error(transparent)]
    Eval(#[from] EvalError),
    #[error(transparent)]
    Dir(#[from] crate::run::DirError),
    #[error(transparent)]
    Score(#[from] ScoreError),
    #[error(transparent)]
    Compare(#[from] CompareError),
    #[error("{0}")]
    Usage(String),
}

#[derive(Debug, Clone)]
pub struct ReportOptions {
    pub runs: Vec<PathBuf>,
    /// Plots per run: the first `plots` episodes in split order, plus up to `plots` failed ones.
    pub plots: usize,
    /// Plot exactly these episodes (in every run that has them) instead.
    pub plot_episodes: Option<Vec<String>>,
    /// The metric tables' intervals and the paired comparisons.
    pub ci: CiOptions,
}

/// One run, read and scored.
#[derive(Debug)]
pub struct AnalysedRun {
    pub files: RunFiles,
    pub summary: RunSummary,
    /// Per-episode metrics by id, recomputed from the records.
    pub rows: HashMap<String, EpisodeMetrics>,
    /// The records scored (split order, with each row's scan).
    pub scored: ScoreReport,
    /// Outcome of each record (same order as `files.records`, which is split order).
    pub outcomes: Vec<String>,
    /// Indices into `files.records` to plot.
    pub plots: Vec<usize>,
    /// What a reader should know (from the files, and disagreements found here).
    pub notes: Vec<String>,
}

/// The report, rendered.
#[derive(Debug)]
pub struct Report {
    pub html: String,
    pub markdown: String,
    pub runs: Vec<AnalysedRun>,
    /// Plots on the page, over all runs.
    pub plots: usize,
}

/// Metric values that differ by more than this are reported as a disagreement.
const METRIC_TOLERANCE: f64 = 1e-6;

/// Read, score and render the runs of `opts`.
pub fn build(root: &DataRoot, opts: &ReportOptions) -> Result<Report, ReportError> {
    if opts.runs.is_empty() {
        return Err(ReportError::Usage("report needs at least one run directory".into()));
    }
    // Every file first, so that a bad one is reported before the slow part.
    let files: Vec<RunFiles> = opts.runs.iter().map(|d| RunFiles::load(d)).collect::<Result<_, _>>()?;
    let mut contexts: HashMap<(DatasetKind, String), ScoringContext> = HashMap::new();
    for f in &files {
        let key = (f.manifest.dataset, f.manifest.split.clone());
        if let std::collections::hash_map::Entry::Vacant(slot) = contexts.entry(key.clone()) {
            slot.insert(ScoringContext::load(root, key.0, &key.1)?);
        }
    }
    if let Some(ids) = &opts.plot_episodes {
        let known: HashSet<&str> = files
            .iter()
            .flat_map(|f| f.records.iter().map(|r| r.instr_id.as_str()))
            .collect();
        if let Some(bad) = ids.iter().find(|i| !known.contains(i.as_str())) {
            return Err(ReportError::Usage(format!(
                "--plot-episodes: `{bad}` is not an episode of any of the runs"
            )));
        }
    }
    let mut names: HashMap<String, usize> = HashMap::new();
    for f in &files {
        *names.entry(f.name.clone()).or_default() += 1;
    }
    let mut runs = Vec::with_capacity(files.len());
    for mut f in files {
        // Two runs of the same name (a/run, b/run): label them with their parent too.
        if names[&f.name] > 1 {
            let parent = f.dir.canonicalize().ok().and_then(|p| {
                p.parent()
                    .and_then(|p| p.file_name())
                    .map(|n| n.to_string_lossy().into_owned())
            });
            f.name = format!("{}/{}", parent.unwrap_or_default(), f.name);
        }
        let ctx = &contexts[&(f.manifest.dataset, f.manifest.split.clone())];
        runs.push(analyse(f, ctx, opts)?);
    }
    let tables = all_tables(&runs, &opts.ci);
    let html = html::page(&runs, &contexts, &tables);
    let markdown = markdown(&runs, &tables);
    let plots = runs.iter().map(|r| r.plots.len()).sum();
    Ok(Report {
        html,
        markdown,
        runs,
        plots,
    })
}

/// The tables of the page, in order: runs, metrics, compare, cost, agents side by side, cost by
/// role, latency, outcomes.
fn all_tables(runs: &[AnalysedRun], ci: &CiOptions) -> Vec<Table> {
    let summaries: Vec<RunSummary> = runs.iter().map(|r| r.summary.clone()).collect();
    let mut out = vec![runs_table(runs)];
    out.extend(tables::metric_tables(&summaries));
    out.extend(compare::compare_tables(runs, ci));
    out.push(tables::cost_table(&summaries));
    out.push(tables::agent_table(&summaries));
    out.push(tables::role_table(&summaries));
    out.push(tables::latency_table(&summaries));
    out.push(tables::outcome_table(&summaries));
    out
}

/// `YYYY-MM-DD HH:MM UTC` of a Unix time (Howard Hinnant's civil-from-days).
pub fn utc(unix_s: u64) -> String {
    let days = (unix_s / 86_400) as i64;
    let secs = unix_s % 86_400;
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + i64::from(m <= 2);
    format!("{y:04}-{m:02}-{d:02} {:02}:{:02} UTC", secs / 3600, secs % 3600 / 60)
}

fn runs_table(runs: &[AnalysedRun]) -> Table {
    use tables::{Align, Column};
    let c = |n: &str| Column {
        name: n.into(),
        align: Align::Left,
    };
    let columns = vec![
        c("Run"),
        c("Directory"),
        c("Status"),
        c("Dataset"),
        c("Config"),
        c("Started"),
        c("Git revision"),
    ];
    let rows = runs
        .iter()
        .map(|r| {
            let m = &r.files.manifest;
            let mut status = match r.summary.status {
                RunStatus::Complete => "complete".to_string(),
                RunStatus::Stopped => "stopped early (fatal error)".to_string(),
                RunStatus::Partial => "partial (no metrics.json yet)".to_string(),
            };
            if m.resumed > 0 {
                status.push_str(&format!(", resumed {}×", m.resumed));
            }
            if let Some((i, n)) = m.shard {
                status.push_str(&format!(", shard {i}/{n}"));
            }
            if m.merged_from > 0 {
                status.push_str(&format!(", merged from {} shards", m.merged_from));
            }
            vec![
                r.summary.name.clone(),
                r.files.dir.display().to_string(),
                status,
                format!(
                    "{} {}{}",
                    tables::dataset_title(m.dataset),
                    m.split,
                    if r.summary.reconstructed {
                        " (reconstructed)"
                    } else {
                        ""
                    }
                ),
                m.config_file.clone(),
                m.started_unix_s.map(utc).unwrap_or_else(|| "–".into()),
                m.git_revision
                    .as_deref()
                    .map(|g| g.chars().take(12).collect())
                    .unwrap_or_else(|| "–".into()),
            ]
        })
        .collect();
    let notes = runs
        .iter()
        .flat_map(|r| r.notes.iter().map(move |n| format!("{}: {n}", r.summary.name)))
        .collect();
    Table {
        id: "runs".into(),
        title: "Run directories".into(),
        groups: Vec::new(),
        lead: 0,
        columns,
        rows,
        notes,
    }
}

/// The models of a run's roles: one name, or `a (planner, verifier); b (arbiter)`.
fn llm_label(roles: &BTreeMap<String, (String, String)>) -> String {
    let mut by: BTreeMap<&str, Vec<&str>> = BTreeMap::new();
    for (role, (_, provider)) in roles {
        by.entry(provider).or_default().push(role);
    }
    match by.len() {
        0 => "–".into(),
        1 => by.keys().next().map(|s| s.to_string()).unwrap_or_default(),
        _ => by
            .iter()
            .map(|(m, roles)| format!("{m} ({})", roles.join(", ")))
            .collect::<Vec<_>>()
            .join("; "),
    }
}

fn analyse(mut f: RunFiles, ctx: &ScoringContext, opts: &ReportOptions) -> Result<AnalysedRun, ReportError> {
    let kind = f.manifest.dataset;
    let episodes_path = f.dir.join("episodes.jsonl");
    let order: HashMap<&str, usize> = ctx
        .episodes
        .iter()
        .enumerate()
        .map(|(i, e)| (e.instr_id.as_str(), i))
        .collect();
    f.records
        .sort_by_key(|r| order.get(r.instr_id.as_str()).copied().unwrap_or(usize::MAX));
    let entries = submission_entries(&f.records);
    let scored = score_entries(
        ctx,
        &entries,
        ScoreOptions {
            expand: false,
            allow_missing: true,
        },
        &episodes_path.display().to_string(),
    )?;
    let rows: HashMap<String, EpisodeMetrics> = scored.rows.iter().map(|r| (r.instr_id.clone(), r.clone())).collect();
    let recomputed: BTreeMap<String, f64> = kind
        .metric_keys()
        .iter()
        .filter_map(|k| scored.summary.get(k).map(|v| (k.to_string(), v)))
        .collect();
    let mut notes = f.notes.clone();
    let metrics_path = f.dir.join("metrics.json");
    let planner_note = match &f.metrics {
        Some(m) => m.get("planner_source").and_then(|v| v.as_str()).map(str::to_string),
        // The rule eval and merge apply when they write metrics.json.
        None => (f.manifest.planner_source == "oracle")
            .then(|| crate::agents::flexvln::planner::oracle::ORACLE_PLANNER_NOTE.to_string()),
    };
    let verifier_note = match &f.metrics {
        Some(m) => m.get("verifier_evidence").and_then(|v| v.as_str()).map(str::to_string),
        None => f
            .manifest
            .text_verifier
            .then(|| crate::run::dir::TEXT_VERIFIER_NOTE.to_string()),
    };
    let (metrics, oracle_note, scene_note, reconstructed) = match &f.metrics {
        Some(m) => {
            let mut values = BTreeMap::new();
            for key in kind.metric_keys() {
                match m.get(*key) {
                    None => {}
                    Some(v) => {
                        let x = v.as_f64().ok_or_else(|| ReportError::Field {
                            path: metrics_path.clone(),
                            field: key.to_string(),
                            expected: "a number".into(),
                        })?;
                        values.insert(key.to_string(), x);
                    }
                }
            }
            for key in kind.metric_keys() {
                let (a, b) = (values.get(*key), recomputed.get(*key));
                let differ = match (a, b) {
                    (Some(a), Some(b)) => (a - b).abs() > METRIC_TOLERANCE * a.abs().max(1.0),
                    (None, None) => false,
                    _ => true,
                };
                if differ {
                    let show = |v: Option<&f64>| v.map(|v| format!("{v:.4}")).unwrap_or_else(|| "absent".into());
                    notes.push(format!(
                        "metrics.json's {key} ({}) differs from the records' ({}); the table shows metrics.json's",
                        show(a),
                        show(b)
                    ));
                }
            }
            let oracle = m.get("perception_objects").and_then(|v| v.as_str()).map(str::to_string);
            let scenes = m.get("perception_scenes").and_then(|v| v.as_str()).map(str::to_string);
            (
                values,
                oracle,
                scenes,
                m.get("reconstructed").and_then(|v| v.as_bool()).unwrap_or(false) || scored.reconstructed,
            )
        }
        // The rule eval and merge apply when they write metrics.json.
        None => (
            recomputed,
            (f.manifest.perception_source != "precomputed").then(|| ORACLE_NOTE.to_string()),
            f.manifest.scenes.then(|| SCENES_NOTE.to_string()),
            scored.reconstructed,
        ),
    };
    let status = match (f.finished(), f.records.len() < f.manifest.selected) {
        (false, _) => RunStatus::Partial,
        (true, true) => RunStatus::Stopped,
        (true, false) => RunStatus::Complete,
    };
    let outcomes: Vec<String> = f
        .records
        .iter()
        .map(|r| tables::outcome(kind, r, rows.get(&r.instr_id)))
        .collect();
    let plots = select_plots(&f.records, &outcomes, opts);
    let ledger = LedgerSummary::from_records(&f.calls);
    let mut role_models: BTreeMap<String, BTreeSet<String>> = BTreeMap::new();
    for c in &f.calls {
        role_models
            .entry(c.role.clone())
            .or_default()
            .insert(c.provider_model.clone());
    }
    let last_ms = f.calls.iter().map(|c| c.ts_ms).max();
    let wall_s = match (f.manifest.started_unix_s, last_ms) {
        (Some(s), Some(ms)) if ms / 1000 >= s => Some(ms as f64 / 1000.0 - s as f64),
        _ => None,
    };
    let intervals = (!scored.rows.is_empty()).then(|| scored.intervals(&opts.ci));
    let summary = RunSummary {
        intervals,
        name: f.name.clone(),
        agent: f.manifest.agent.clone(),
        episode_s: f.records.iter().map(|r| r.elapsed_s).sum(),
        config: f.manifest.config_name(),
        llm: llm_label(&f.manifest.roles),
        perception: f.manifest.perception_source.clone(),
        oracle_note,
        planner_note,
        verifier_note,
        scene_note,
        dataset: kind,
        split: f.manifest.split.clone(),
        reconstructed,
        status,
        episodes: f.records.len(),
        selected: f.manifest.selected,
        split_total: ctx.episodes.len(),
        metrics,
        latency: tables::latency_by_model(&f.calls),
        outcomes: tables::count_outcomes(outcomes.iter().cloned()),
        ledger,
        role_models,
        wall_s,
    };
    for n in &notes {
        tracing::warn!(run = %f.dir.display(), "{n}");
    }
    Ok(AnalysedRun {
        files: f,
        summary,
        rows,
        scored,
        outcomes,
        plots,
        notes,
    })
}

/// Whether an outcome counts as a failure for the plots.
fn failed(outcome: &str) -> bool {
    outcome != "success" && !outcome.starts_with("finished, made progress")
}

/// Which records to plot (indices, in split order): the ids asked for; else the first
/// `opts.plots`, then failed ones up to `opts.plots` more.
pub fn select_plots(records: &[crate::agents::EpisodeRecord], outcomes: &[String], opts: &ReportOptions) -> Vec<usize> {
    if let Some(ids) = &opts.plot_episodes {
        let wanted: HashSet<&str> = ids.iter().map(String::as_str).collect();
        return (0..records.len())
            .filter(|&i| wanted.contains(records[i].instr_id.as_str()))
            .collect();
    }
    let first = records.len().min(opts.plots);
    let mut out: Vec<usize> = (0..first).collect();
    out.extend(
        (first..records.len())
            .filter(|&i| failed(&outcomes[i]))
            .take(opts.plots),
    );
    out
}

/// A section of the page and of the Markdown: (HTML id, title, which tables it holds).
pub(crate) type Section = (&'static str, &'static str, fn(&Table) -> bool);

pub(crate) fn sections() -> [Section; 5] {
    [
        ("runs", "Runs", |t| t.id == "runs"),
        ("metrics", "Metrics", |t| t.id.starts_with("metrics-")),
        ("compare", "Paired comparisons", |t| t.id.starts_with("compare-")),
        ("cost", "Cost and latency", |t| {
            t.id.starts_with("cost") || t.id == "latency"
        }),
        ("outcomes", "Outcomes", |t| t.id == "outcomes"),
    ]
}

/// The Markdown twin of the page: the same tables, the plots named.
fn markdown(runs: &[AnalysedRun], tables: &[Table]) -> String {
    let mut s = format!(
        "# flexvln report\n\n{} run(s), written by flexvln {}.\n\n",
        runs.len(),
        env!("CARGO_PKG_VERSION")
    );
    for (_, title, pick) in sections() {
        // Only the comparisons can be empty (a report of runs that share no split).
        if !tables.iter().any(pick) {
            continue;
        }
        s.push_str(&format!("## {title}\n\n"));
        for t in tables.iter().filter(|t| pick(t)) {
            s.push_str(&t.markdown());
        }
    }
    s.push_str("## Trajectory plots\n\nIn the HTML page (open it in a browser):\n\n");
    for r in runs {
        let ids: Vec<&str> = r.plots.iter().map(|&i| r.files.records[i].instr_id.as_str()).collect();
        s.push_str(&format!(
            "- {}: {} of {} episodes{}\n",
            r.summary.name,
            ids.len(),
            tables::thousands(r.files.records.len() as u64),
            if ids.is_empty() {
                String::new()
            } else {
                format!(" ({})", ids.join(", "))
            }
        ));
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn utc_formats_unix_times() {
        assert_eq!(utc(0), "1970-01-01 00:00 UTC");
        assert_eq!(utc(951_782_400), "2000-02-29 00:00 UTC");
        assert_eq!(utc(1_797_428_522), "2026-12-16 13:42 UTC");
    }

    #[test]
    fn one_model_for_every_role_is_named_once() {
        let r = |pairs: &[(&str, &str)]| {
            pairs
                .iter()
                .map(|(role, m)| (role.to_string(), (m.to_string(), m.to_string())))
                .collect::<BTreeMap<_, _>>()
        };
        assert_eq!(
            llm_label(&r(&[("planner", "gpt-4o"), ("verifier", "gpt-4o")])),
            "gpt-4o"
        );
        assert_eq!(
            llm_label(&r(&[
                ("planner", "gpt-4o"),
                ("arbiter", "gpt-4o-mini"),
                ("verifier", "gpt-4o")
            ])),
            "gpt-4o (planner, verifier); gpt-4o-mini (arbiter)"
        );
        assert_eq!(llm_label(&BTreeMap::new()), "–");
    }

    #[test]
    fn plots_are_the_first_n_then_failures_up_to_n() {
        let recs: Vec<_> = (0..10)
            .map(|i| {
                let mut r: crate::agents::EpisodeRecord = serde_json::from_value(serde_json::json!({
                    "instr_id": format!("e{i}"), "scan": "s", "instruction": "", "trajectory": [], "plans": [], "planner_calls": 0,
                    "arbitrations": 0, "end_reason": "finished", "error": null, "target_phrase": null, "pred_obj_id": null
                }))
                .unwrap();
                r.instr_id = format!("e{i}");
                r
            })
            .collect();
        let outcomes: Vec<String> = (0..10)
            .map(|i| {
                if i % 3 == 0 {
                    "success".into()
                } else {
                    "stopped, goal never reached".into()
                }
            })
            .collect();
        let opts = |n: usize, ids: Option<Vec<String>>| ReportOptions {
            runs: Vec::new(),
            plots: n,
            plot_episodes: ids,
            ci: CiOptions::default(),
        };
        assert_eq!(select_plots(&recs, &outcomes, &opts(2, None)), vec![0, 1, 2, 4]);
        assert_eq!(select_plots(&recs, &outcomes, &opts(0, None)), Vec::<usize>::new());
        assert_eq!(
            select_plots(&recs, &outcomes, &opts(20, None)),
            (0..10).collect::<Vec<_>>()
        );
        assert_eq!(
            select_plots(&recs, &outcomes, &opts(2, Some(vec!["e9".into(), "e3".into()]))),
            vec![3, 9]
        );
    }
}
