//! The report's tables, built from plain per-run summaries and rendered to Markdown or HTML.
//!
//! - metrics: one table per dataset and split, one row per run, the paper's columns in the
//!   paper's order (REVERIE Table I: TL, OSR, SR, SPL | RGS, RGSPL; R2R: TL, NE, SR, OSR,
//!   SPL, nDTW; SOON Table II: TL, OSR, SR, SPL | RGSPL; CVDN-target Table III: TL, GP);
//! - cost: Table XII's columns (LLM calls, total tokens, cost, inference time) per run, then
//!   per role;
//! - latency percentiles per model; episode outcomes and failure reasons by count.
//!
//! A [`Table`] is cells of text; [`Table::markdown`] and [`Table::html`] lay it out.

use std::collections::{BTreeMap, BTreeSet};

use crate::agents::EpisodeRecord;
use crate::benchmark::metrics::EpisodeMetrics;
use crate::benchmark::DatasetKind;
use crate::llm::bench::percentile;
use crate::llm::{CallRecord, LedgerSummary};

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Align {
    Left,
    Right,
}

#[derive(Debug, Clone, PartialEq)]
pub struct Column {
    pub name: String,
    pub align: Align,
}

fn col(name: &str, align: Align) -> Column {
    Column {
        name: name.to_string(),
        align,
    }
}

/// A table of text cells.
#[derive(Debug, Clone, PartialEq)]
pub struct Table {
    /// HTML id (`metrics-reverie-val_unseen`).
    pub id: String,
    pub title: String,
    /// Header groups over the columns after the first `lead` ones: `(label, span)` (the
    /// paper's "Navigation" / "Grounding"). Empty: one header row.
    pub groups: Vec<(String, usize)>,
    pub lead: usize,
    pub columns: Vec<Column>,
    pub rows: Vec<Vec<String>>,
    pub notes: Vec<String>,
}

/// Escape text for HTML element content and attribute values.
pub fn escape_html(s: &str) -> String {
    let mut out = String::with_capacity(s.len());
    for c in s.chars() {
        match c {
            '&' => out.push_str("&amp;"),
            '<' => out.push_str("&lt;"),
            '>' => out.push_str("&gt;"),
            '"' => out.push_str("&quot;"),
            '\'' => out.push_str("&#39;"),
            _ => out.push(c),
        }
    }
    out
}

fn escape_md(s: &str) -> String {
    s.replace('|', "\\|").replace('\n', " ")
}

impl Table {
    /// A GitHub-flavoured Markdown table under a `###` title, notes below it.
    pub fn markdown(&self) -> String {
        let mut s = format!("### {}\n\n", self.title);
        let header: Vec<String> = self.columns.iter().map(|c| escape_md(&c.name)).collect();
        s.push_str(&format!("| {} |\n", header.join(" | ")));
        let rule: Vec<&str> = self
            .columns
            .iter()
            .map(|c| if c.align == Align::Right { "---:" } else { "---" })
            .collect();
        s.push_str(&format!("|{}|\n", rule.join("|")));
        for row in &self.rows {
            let cells: Vec<String> = row.iter().map(|c| escape_md(c)).collect();
            s.push_str(&format!("| {} |\n", cells.join(" | ")));
        }
        if !self.notes.is_empty() {
            s.push('\n');
            for n in &self.notes {
                s.push_str(&format!("{}\n\n", escape_md(n)));
            }
        } else {
            s.push('\n');
        }
        s
    }

    /// An HTML `<table>` with its caption, the group header row when there are groups, and
    /// the notes in a list after it.
    pub fn html(&self) -> String {
        let mut s = format!(
            "<table class=\"t\" id=\"{}\">\n<caption>{}</caption>\n<thead>\n",
            escape_html(&self.id),
            escape_html(&self.title)
        );
        let th = |c: &Column, extra: &str| {
            format!(
                "<th{}{extra}>{}</th>",
                if c.align == Align::Right { " class=\"num\"" } else { "" },
                escape_html(&c.name)
            )
        };
        if self.groups.is_empty() {
            s.push_str("<tr>");
            for c in &self.columns {
                s.push_str(&th(c, ""));
            }
            s.push_str("</tr>\n");
        } else {
            s.push_str("<tr>");
            for c in &self.columns[..self.lead] {
                s.push_str(&th(c, " rowspan=\"2\""));
            }
            for (label, span) in &self.groups {
                s.push_str(&format!(
                    "<th class=\"group\" colspan=\"{span}\">{}</th>",
                    escape_html(label)
                ));
            }
            s.push_str("</tr>\n<tr>");
            for c in &self.columns[self.lead..] {
                s.push_str(&th(c, ""));
            }
            s.push_str("</tr>\n");
        }
        s.push_str("</thead>\n<tbody>\n");
        for row in &self.rows {
            s.push_str("<tr>");
            for (i, cell) in row.iter().enumerate() {
                let num = self.columns.get(i).is_some_and(|c| c.align == Align::Right);
                s.push_str(&format!(
                    "<td{}>{}</td>",
                    if num { " class=\"num\"" } else { "" },
                    escape_html(cell)
                ));
            }
            s.push_str("</tr>\n");
        }
        s.push_str("</tbody>\n</table>\n");
        if !self.notes.is_empty() {
            s.push_str("<ul class=\"notes\">\n");
            for n in &self.notes {
                s.push_str(&format!("<li>{}</li>\n", escape_html(n)));
            }
            s.push_str("</ul>\n");
        }
        s
    }
}

/// How far a run has got.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RunStatus {
    /// `metrics.json` written, every selected episode recorded.
    Complete,
    /// `metrics.json` written, but a fatal error (budget, quota, key) stopped the run early.
    Stopped,
    /// No (current) `metrics.json`: in progress or interrupted.
    Partial,
}

/// Latency of one model's calls (cache hits excluded).
#[derive(Debug, Clone, PartialEq)]
pub struct ModelLatency {
    /// The model key of the config.
    pub model: String,
    pub provider_model: String,
    pub calls: usize,
    pub failed: usize,
    pub rate_limited: u64,
    pub p50_ms: f64,
    pub p90_ms: f64,
    pub p95_ms: f64,
    pub p99_ms: f64,
    pub max_ms: f64,
    pub queue_p50_ms: f64,
    pub queue_p95_ms: f64,
}

/// Latency percentiles (nearest rank) per model key, of the calls that reached the provider.
pub fn latency_by_model(calls: &[CallRecord]) -> Vec<ModelLatency> {
    let mut by: BTreeMap<&str, Vec<&CallRecord>> = BTreeMap::new();
    for c in calls.iter().filter(|c| !c.cache_hit) {
        by.entry(c.model.as_str()).or_default().push(c);
    }
    by.into_iter()
        .map(|(model, cs)| {
            let sorted = |f: fn(&CallRecord) -> f64| {
                let mut v: Vec<f64> = cs.iter().map(|c| f(c)).collect();
                v.sort_by(f64::total_cmp);
                v
            };
            let lat = sorted(|c| c.latency_ms);
            let queue = sorted(|c| c.queue_wait_ms);
            let providers: BTreeSet<&str> = cs.iter().map(|c| c.provider_model.as_str()).collect();
            ModelLatency {
                model: model.to_string(),
                provider_model: providers.into_iter().collect::<Vec<_>>().join(", "),
                calls: cs.len(),
                failed: cs.iter().filter(|c| c.error.is_some()).count(),
                rate_limited: cs.iter().map(|c| u64::from(c.rate_limited)).sum(),
                p50_ms: percentile(&lat, 50.0),
                p90_ms: percentile(&lat, 90.0),
                p95_ms: percentile(&lat, 95.0),
                p99_ms: percentile(&lat, 99.0),
                max_ms: lat.last().copied().unwrap_or(0.0),
                queue_p50_ms: percentile(&queue, 50.0),
                queue_p95_ms: percentile(&queue, 95.0),
            }
        })
        .collect()
}

/// Everything the tables need of one run.
#[derive(Debug, Clone)]
pub struct RunSummary {
    /// The run directory's name.
    pub name: String,
    /// The agent that ran (`flexvln`, `navgpt`).
    pub agent: String,
    /// Seconds from start to record, summed over the recorded episodes.
    pub episode_s: f64,
    /// The experiment file's stem.
    pub config: String,
    /// The LLMs, e.g. `gpt-4o` or `gpt-4o (planner, verifier); gpt-4o-mini (arbiter)`.
    pub llm: String,
    /// `perception.source`.
    pub perception: String,
    /// What `metrics.json` says about the objects perception used (the oracle note).
    pub oracle_note: Option<String>,
    /// What `metrics.json` says when the oracle planner wrote the guidance (`planner_source`).
    pub planner_note: Option<String>,
    /// What `metrics.json` says when the verifier saw text, not an image (`verifier_evidence`).
    pub verifier_note: Option<String>,
    /// What `metrics.json` says about the scene descriptions (ground truth from the regions).
    pub scene_note: Option<String>,
    pub dataset: DatasetKind,
    pub split: String,
    /// CVDN-target, rebuilt by flexvln.
    pub reconstructed: bool,
    pub status: RunStatus,
    /// Episodes recorded.
    pub episodes: usize,
    /// Episodes the run selected.
    pub selected: usize,
    /// Episodes in the split.
    pub split_total: usize,
    /// Metric key (lower case) → value: metrics.json's, or recomputed from the records.
    pub metrics: BTreeMap<String, f64>,
    pub ledger: LedgerSummary,
    /// Role → the model keys its calls went to.
    pub role_models: BTreeMap<String, BTreeSet<String>>,
    pub latency: Vec<ModelLatency>,
    /// Outcome → episodes, in [`outcome_rank`] order.
    pub outcomes: Vec<(String, usize)>,
    /// From the run's start to its last ledger record.
    pub wall_s: Option<f64>,
    /// Bootstrap intervals of the metrics, from the records (none without records).
    pub intervals: Option<crate::benchmark::stats::IntervalSet>,
}

/// The columns of the paper's table for a dataset: (group, [(key, header)]).
pub fn paper_columns(kind: DatasetKind) -> Vec<(&'static str, Vec<(&'static str, &'static str)>)> {
    match kind {
        DatasetKind::Reverie => vec![
            (
                "Navigation",
                vec![("tl", "TL"), ("osr", "OSR↑"), ("sr", "SR↑"), ("spl", "SPL↑")],
            ),
            ("Grounding", vec![("rgs", "RGS↑"), ("rgspl", "RGSPL↑")]),
        ],
        DatasetKind::R2r => vec![(
            "",
            vec![
                ("tl", "TL"),
                ("ne", "NE↓"),
                ("sr", "SR↑"),
                ("osr", "OSR↑"),
                ("spl", "SPL↑"),
                ("ndtw", "nDTW↑"),
            ],
        )],
        DatasetKind::Soon => vec![
            (
                "Navigation",
                vec![("tl", "TL"), ("osr", "OSR↑"), ("sr", "SR↑"), ("spl", "SPL↑")],
            ),
            ("Grounding", vec![("rgspl", "RGSPL↑")]),
        ],
        DatasetKind::Cvdn => vec![("", vec![("tl", "TL"), ("gp", "GP↑")])],
    }
}

/// The dataset's name as the paper writes it.
pub fn dataset_title(kind: DatasetKind) -> &'static str {
    match kind {
        DatasetKind::Reverie => "REVERIE",
        DatasetKind::R2r => "R2R",
        DatasetKind::Soon => "SOON",
        DatasetKind::Cvdn => "CVDN-target",
    }
}

/// `1234567` → `1,234,567` (the paper's Table XII).
pub fn thousands(n: u64) -> String {
    let s = n.to_string();
    let mut out = String::new();
    for (i, c) in s.chars().enumerate() {
        if i > 0 && (s.len() - i).is_multiple_of(3) {
            out.push(',');
        }
        out.push(c);
    }
    out
}

/// `x` with `decimals` digits, never `-0.00` (an empty float sum is −0.0).
pub fn fixed(x: f64, decimals: usize) -> String {
    let s = format!("{:.*}", decimals, x);
    match s.strip_prefix('-') {
        Some(rest) if rest.chars().all(|c| c == '0' || c == '.') => rest.to_string(),
        _ => s,
    }
}

fn dollars(x: f64) -> String {
    if x.abs() < 10.0 {
        format!("{x:.4}")
    } else {
        format!("{x:.2}")
    }
}

fn minutes(s: f64) -> String {
    format!("{:.1}", s / 60.0)
}

fn episodes_cell(r: &RunSummary) -> String {
    let mut s = thousands(r.episodes as u64);
    if r.status == RunStatus::Partial {
        s.push_str(&format!(" of {} (partial)", thousands(r.selected as u64)));
    } else if r.status == RunStatus::Stopped {
        s.push_str(&format!(" of {} (stopped)", thousands(r.selected as u64)));
    }
    if r.selected < r.split_total {
        s.push_str(&format!(" [split: {}]", thousands(r.split_total as u64)));
    }
    s
}

const ORACLE_MARK: &str = "†";
const PLANNER_MARK: &str = "‡";
const VERIFIER_MARK: &str = "§";

/// One metric table per (dataset, split), in the order the runs first name them.
pub fn metric_tables(runs: &[RunSummary]) -> Vec<Table> {
    let mut order: Vec<(DatasetKind, &str)> = Vec::new();
    for r in runs {
        if !order.contains(&(r.dataset, r.split.as_str())) {
            order.push((r.dataset, &r.split));
        }
    }
    order
        .into_iter()
        .map(|(kind, split)| {
            let group: Vec<&RunSummary> = runs.iter().filter(|r| r.dataset == kind && r.split == split).collect();
            let reconstructed = group.iter().any(|r| r.reconstructed);
            let spec = paper_columns(kind);
            let mut columns = vec![col("Run", Align::Left), col("Agent", Align::Left), col("Config", Align::Left), col("LLM", Align::Left), col("Perception", Align::Left), col("Episodes", Align::Right)];
            let lead = columns.len();
            let mut groups = Vec::new();
            for (g, cols) in &spec {
                groups.push((g.to_string(), cols.len()));
                columns.extend(cols.iter().map(|(_, h)| col(h, Align::Right)));
            }
            if spec.iter().all(|(g, _)| g.is_empty()) {
                groups.clear();
            }
            let mut notes = Vec::new();
            let mut oracle_notes: BTreeSet<&str> = BTreeSet::new();
            let mut planner_notes: BTreeSet<&str> = BTreeSet::new();
            let mut verifier_notes: BTreeSet<&str> = BTreeSet::new();
            let mut scene_notes: BTreeSet<&str> = BTreeSet::new();
            let mut ci_notes: Vec<String> = Vec::new();
            let mut ci_level = None;
            let rows = group
                .iter()
                .flat_map(|r| {
                    let oracle = r.oracle_note.as_deref().inspect(|n| {
                        oracle_notes.insert(n);
                    });
                    let scenes = r.scene_note.as_deref().inspect(|n| {
                        scene_notes.insert(n);
                    });
                    let perception = match (oracle, scenes) {
                        (Some(_), Some(_)) => format!("{} (oracle objects, scenes){ORACLE_MARK}", r.perception),
                        (Some(_), None) => format!("{} (oracle objects){ORACLE_MARK}", r.perception),
                        (None, Some(_)) => format!("{} (oracle scenes){ORACLE_MARK}", r.perception),
                        (None, None) => r.perception.clone(),
                    };
                    let llm = match &r.planner_note {
                        Some(n) => {
                            planner_notes.insert(n);
                            match r.llm.as_str() {
                                "–" => format!("oracle planner, no LLM{PLANNER_MARK}"),
                                llm => format!("oracle planner{PLANNER_MARK}; {llm}"),
                            }
                        }
                        None => r.llm.clone(),
                    };
                    let llm = match &r.verifier_note {
                        Some(n) => {
                            verifier_notes.insert(n);
                            format!("{llm}{VERIFIER_MARK}")
                        }
                        None => llm,
                    };
                    let mut row = vec![r.name.clone(), r.agent.clone(), r.config.clone(), llm, perception, episodes_cell(r)];
                    for (_, cols) in &spec {
                        row.extend(cols.iter().map(|(k, _)| r.metrics.get(*k).map(|v| fixed(*v, 2)).unwrap_or_else(|| "–".into())));
                    }
                    let mut out = vec![row];
                    // The interval row under the run's row.
                    if let Some(ci) = r.intervals.as_ref().filter(|c| !c.intervals.is_empty()) {
                        ci_level.get_or_insert(ci.level);
                        if let Some(n) = &ci.note {
                            ci_notes.push(format!("{}: {n}", r.name));
                        }
                        let over = match ci.method {
                            crate::benchmark::stats::Resampling::Scans => format!("bootstrap over {} scans", ci.clusters),
                            crate::benchmark::stats::Resampling::Episodes => format!("bootstrap over {} episodes", ci.episodes),
                        };
                        // Under the run's lead columns (run, agent, config, …), then one interval per metric.
                        let mut iv = vec![format!("↳ {} % CI", crate::benchmark::stats::fmt_level(ci.level)), over];
                        iv.resize(lead, String::new());
                        for (_, cols) in &spec {
                            iv.extend(cols.iter().map(|(k, _)| ci.get(k).map(|i| format!("[{}, {}]", fixed(i.lo, 2), fixed(i.hi, 2))).unwrap_or_else(|| "–".into())));
                        }
                        out.push(iv);
                    }
                    out
                })
                .collect();
            if let Some(level) = ci_level {
                let r = group.iter().find_map(|r| r.intervals.as_ref()).map(|c| (c.resamples, c.seed)).unwrap_or_default();
                notes.push(format!("↳ {} % CI: percentile bootstrap of the records' per-episode metrics ({} resamples, seed {}), resampling whole scans where episodes share scans, else episodes (docs/statistics.md).", crate::benchmark::stats::fmt_level(level), r.0, r.1));
            }
            notes.extend(ci_notes);
            for n in oracle_notes {
                notes.push(format!("{ORACLE_MARK} Objects from {n}: not comparable with the paper's detector-based results."));
            }
            for n in planner_notes {
                notes.push(format!("{PLANNER_MARK} {n}."));
            }
            for n in verifier_notes {
                notes.push(format!("{VERIFIER_MARK} Verifier: {n}."));
            }
            for n in scene_notes {
                notes.push(format!("{ORACLE_MARK} Scenes: {n}."));
            }
            if group.iter().any(|r| r.status == RunStatus::Partial) {
                notes.push("partial: the run has no metrics.json of its own yet (in progress or interrupted); its metrics are recomputed from the episodes recorded so far, per episode.".into());
            }
            if group.iter().any(|r| r.status == RunStatus::Stopped) {
                notes.push("stopped: a fatal error (budget, quota, key or model) stopped the run before every selected episode ran.".into());
            }
            if reconstructed {
                notes.push("CVDN-target is reconstructed by flexvln from NDH (VLN-Copilot's split is not public): not the paper's episodes.".into());
            }
            notes.push(units_note(&spec));
            Table {
                id: format!("metrics-{}-{}", kind.name(), split.replace('/', "-")),
                title: format!("{} {split}{}", dataset_title(kind), if reconstructed { " (reconstructed)" } else { "" }),
                groups,
                lead,
                columns,
                rows,
                notes,
            }
        })
        .collect()
}

fn units_note(spec: &[(&str, Vec<(&str, &str)>)]) -> String {
    let keys: Vec<&str> = spec.iter().flat_map(|(_, c)| c.iter().map(|(k, _)| *k)).collect();
    let (rates, metres): (Vec<&str>, Vec<&str>) =
        keys.iter().partition(|k| crate::benchmark::metrics::is_percentage(k));
    let up = |v: &[&str]| {
        v.iter()
            .map(|k| k.to_uppercase().replace("NDTW", "nDTW"))
            .collect::<Vec<_>>()
            .join(", ")
    };
    match (rates.is_empty(), metres.is_empty()) {
        (false, false) => format!("{} in %; {} in metres.", up(&rates), up(&metres)),
        (true, _) => format!("{} in metres.", up(&metres)),
        (false, true) => format!("{} in %.", up(&rates)),
    }
}

/// Table XII: LLM calls, total tokens, cost and inference time per run.
pub fn cost_table(runs: &[RunSummary]) -> Table {
    let columns = vec![
        col("Run", Align::Left),
        col("Episodes", Align::Right),
        col("LLM calls", Align::Right),
        col("Total tokens", Align::Right),
        col("Cost ($)", Align::Right),
        col("Inf. time (min)", Align::Right),
        col("Wall (min)", Align::Right),
        col("Calls / episode", Align::Right),
        col("Cost / episode ($)", Align::Right),
    ];
    let rows = runs
        .iter()
        .map(|r| {
            let t = &r.ledger.total;
            let per = |x: f64| if r.episodes > 0 { x / r.episodes as f64 } else { 0.0 };
            vec![
                r.name.clone(),
                episodes_cell(r),
                thousands(t.calls),
                thousands(t.total_tokens()),
                dollars(t.cost_usd),
                minutes(t.inference_s),
                r.wall_s.map(minutes).unwrap_or_else(|| "–".into()),
                format!("{:.1}", per(t.calls as f64)),
                dollars(per(t.cost_usd)),
            ]
        })
        .collect();
    Table {
        id: "cost".into(),
        title: "LLM cost (the paper's Table XII)".into(),
        groups: Vec::new(),
        lead: 0,
        columns,
        rows,
        notes: vec![
            "From ledger.jsonl, one record per call. Total tokens: prompt + completion of the calls that reached the provider (cache hits are free and not counted). Inf. time: the provider's answer time summed over calls (calls run concurrently, so it exceeds the wall time). Wall: from the run's start to its last ledger record (downtime included for resumed runs).".into(),
        ],
    }
}

/// The paper's Table XII: the agents side by side, one row per agent (and dataset and
/// split), summed over its runs from their ledgers and records: LLM calls, tokens, cost and
/// time, in total and per episode.
pub fn agent_table(runs: &[RunSummary]) -> Table {
    let columns = vec![
        col("Agent", Align::Left),
        col("Dataset", Align::Left),
        col("Runs", Align::Right),
        col("Episodes", Align::Right),
        col("LLM calls", Align::Right),
        col("Total tokens", Align::Right),
        col("Cost ($)", Align::Right),
        col("Inf. time (min)", Align::Right),
        col("Calls / episode", Align::Right),
        col("Tokens / episode", Align::Right),
        col("Cost / episode ($)", Align::Right),
        col("Episode time (s)", Align::Right),
    ];
    // (agent, dataset, split) and its runs, in first-seen order.
    type Group<'r> = ((String, DatasetKind, String), Vec<&'r RunSummary>);
    let mut groups: Vec<Group> = Vec::new();
    for r in runs {
        let key = (r.agent.clone(), r.dataset, r.split.clone());
        match groups.iter_mut().find(|(k, _)| *k == key) {
            Some((_, g)) => g.push(r),
            None => groups.push((key, vec![r])),
        }
    }
    let rows = groups
        .iter()
        .map(|((agent, kind, split), g)| {
            let episodes: usize = g.iter().map(|r| r.episodes).sum();
            let calls: u64 = g.iter().map(|r| r.ledger.total.calls).sum();
            let tokens: u64 = g.iter().map(|r| r.ledger.total.total_tokens()).sum();
            let cost: f64 = g.iter().map(|r| r.ledger.total.cost_usd).sum();
            let inference: f64 = g.iter().map(|r| r.ledger.total.inference_s).sum();
            let elapsed: f64 = g.iter().map(|r| r.episode_s).sum();
            let per = |x: f64| if episodes > 0 { x / episodes as f64 } else { 0.0 };
            vec![
                agent.clone(),
                format!("{} {split}", dataset_title(*kind)),
                g.len().to_string(),
                thousands(episodes as u64),
                thousands(calls),
                thousands(tokens),
                dollars(cost),
                minutes(inference),
                format!("{:.1}", per(calls as f64)),
                thousands(per(tokens as f64).round() as u64),
                dollars(per(cost)),
                format!("{:.1}", per(elapsed)),
            ]
        })
        .collect();
    Table {
        id: "cost-agents".into(),
        title: "Agents side by side (the paper's Table XII)".into(),
        groups: Vec::new(),
        lead: 0,
        columns,
        rows,
        notes: vec![
            "One row per agent and split, summed over its runs. Calls and tokens: ledger.jsonl, as in the cost table (re-asks and cache hits are calls; cache hits cost no tokens). Episode time: seconds from an episode's start to its record, averaged (episodes run concurrently, so it is not the run's wall time over its episodes). The paper's Table XII, GPT-4o-mini on the ablation set: NavGPT 1,430 calls, 3,288,733 tokens, $0.58, 70 min; FlexVLN 692 calls, 405,853 tokens, $0.08, 34 min (100 episodes).".into(),
        ],
    }
}

/// Table XII per role.
pub fn role_table(runs: &[RunSummary]) -> Table {
    let columns = vec![
        col("Run", Align::Left),
        col("Role", Align::Left),
        col("Model", Align::Left),
        col("Calls", Align::Right),
        col("Cache hits", Align::Right),
        col("Re-asks", Align::Right),
        col("Failed", Align::Right),
        col("Prompt tokens", Align::Right),
        col("Completion tokens", Align::Right),
        col("Cost ($)", Align::Right),
        col("Inf. time (min)", Align::Right),
    ];
    let mut rows = Vec::new();
    for r in runs {
        for (role, t) in &r.ledger.by_role {
            let models = r
                .role_models
                .get(role)
                .map(|m| m.iter().cloned().collect::<Vec<_>>().join(", "))
                .unwrap_or_default();
            rows.push(vec![
                r.name.clone(),
                role.clone(),
                models,
                thousands(t.calls),
                thousands(t.cache_hits),
                thousands(t.reasks),
                thousands(t.failed),
                thousands(t.prompt_tokens),
                thousands(t.completion_tokens),
                dollars(t.cost_usd),
                minutes(t.inference_s),
            ]);
        }
    }
    Table {
        id: "cost-by-role".into(),
        title: "LLM cost by role".into(),
        groups: Vec::new(),
        lead: 0,
        columns,
        rows,
        notes: vec!["Re-asks: asks after an unusable answer (each is also a call).".into()],
    }
}

/// Latency percentiles per model.
pub fn latency_table(runs: &[RunSummary]) -> Table {
    let columns = vec![
        col("Run", Align::Left),
        col("Model", Align::Left),
        col("Calls", Align::Right),
        col("p50 (ms)", Align::Right),
        col("p90 (ms)", Align::Right),
        col("p95 (ms)", Align::Right),
        col("p99 (ms)", Align::Right),
        col("Max (ms)", Align::Right),
        col("Queue p50 (ms)", Align::Right),
        col("Queue p95 (ms)", Align::Right),
        col("429s", Align::Right),
        col("Failed", Align::Right),
    ];
    let ms = |x: f64| format!("{x:.0}");
    let mut rows = Vec::new();
    for r in runs {
        for l in &r.latency {
            let model = if l.model == l.provider_model {
                l.model.clone()
            } else {
                format!("{} ({})", l.model, l.provider_model)
            };
            rows.push(vec![
                r.name.clone(),
                model,
                thousands(l.calls as u64),
                ms(l.p50_ms),
                ms(l.p90_ms),
                ms(l.p95_ms),
                ms(l.p99_ms),
                ms(l.max_ms),
                ms(l.queue_p50_ms),
                ms(l.queue_p95_ms),
                thousands(l.rate_limited),
                thousands(l.failed as u64),
            ]);
        }
    }
    Table {
        id: "latency".into(),
        title: "LLM latency per model".into(),
        groups: Vec::new(),
        lead: 0,
        columns,
        rows,
        notes: vec!["Calls that reached the provider (cache hits excluded); latency from request to answer, retries included; queue: the wait for the rate limiters before it; nearest-rank percentiles.".into()],
    }
}

/// A short, groupable form of an error message: ids and numbers become `…`.
pub fn error_kind(message: &str) -> String {
    let words: Vec<&str> = message
        .split_whitespace()
        .map(|w| {
            let digits = w.chars().any(|c| c.is_ascii_digit());
            if (digits && w.len() >= 6) || w.len() > 24 || (w.starts_with('`') && w.len() > 2) {
                "…"
            } else {
                w
            }
        })
        .collect();
    let s = words.join(" ");
    match s.char_indices().nth(120) {
        Some((i, _)) => format!("{}…", &s[..i]),
        None => s,
    }
}

/// What became of one episode: success, or why not.
pub fn outcome(kind: DatasetKind, record: &EpisodeRecord, metrics: Option<&EpisodeMetrics>) -> String {
    let success = metrics.and_then(|m| m.sr).map(|sr| sr > 0.5);
    if success == Some(true) {
        return "success".into();
    }
    match record.end_reason.as_str() {
        "finished" if kind == DatasetKind::Cvdn || success.is_none() => match metrics.and_then(|m| m.gp) {
            Some(gp) if gp > 0.0 => "finished, made progress (GP > 0)".into(),
            Some(_) => "finished, no progress (GP ≤ 0)".into(),
            None => "finished".into(),
        },
        "finished" if metrics.and_then(|m| m.osr).is_some_and(|o| o > 0.5) => {
            "stopped after passing the goal (OSR without SR)".into()
        }
        "finished" => "stopped, goal never reached".into(),
        "planner_budget" => "planner call budget spent (planner_budget)".into(),
        "step_cap" => "step cap reached (step_cap)".into(),
        r @ ("error" | "fatal" | "infrastructure" | "budget") => {
            format!("{r}: {}", error_kind(record.error.as_deref().unwrap_or("(no message)")))
        }
        "" => "no end reason recorded".into(),
        other => other.to_string(),
    }
}

/// Where an outcome sorts: success, navigation failures, budgets, errors.
pub fn outcome_rank(outcome: &str) -> u8 {
    match outcome {
        "success" => 0,
        o if o.starts_with("finished, made") => 1,
        o if o.starts_with("stopped after") => 1,
        o if o.starts_with("stopped, goal") || o.starts_with("finished") => 2,
        o if o.starts_with("planner call") => 3,
        o if o.starts_with("step cap") => 4,
        o if o.starts_with("error:") => 5,
        o if o.starts_with("fatal:") => 6,
        _ => 7,
    }
}

/// Count outcomes, in rank order, most frequent first within a rank.
pub fn count_outcomes(outcomes: impl IntoIterator<Item = String>) -> Vec<(String, usize)> {
    let mut counts: BTreeMap<String, usize> = BTreeMap::new();
    for o in outcomes {
        *counts.entry(o).or_default() += 1;
    }
    let mut v: Vec<(String, usize)> = counts.into_iter().collect();
    v.sort_by(|a, b| {
        outcome_rank(&a.0)
            .cmp(&outcome_rank(&b.0))
            .then(b.1.cmp(&a.1))
            .then(a.0.cmp(&b.0))
    });
    v
}

/// Outcomes and failure reasons by count: one row per outcome, one column per run.
pub fn outcome_table(runs: &[RunSummary]) -> Table {
    let mut totals: BTreeMap<&str, usize> = BTreeMap::new();
    for r in runs {
        for (o, n) in &r.outcomes {
            *totals.entry(o).or_default() += n;
        }
    }
    let mut keys: Vec<(&str, usize)> = totals.into_iter().collect();
    keys.sort_by(|a, b| {
        outcome_rank(a.0)
            .cmp(&outcome_rank(b.0))
            .then(b.1.cmp(&a.1))
            .then(a.0.cmp(b.0))
    });
    let mut columns = vec![col("Outcome", Align::Left)];
    columns.extend(runs.iter().map(|r| col(&r.name, Align::Right)));
    let rows = keys
        .iter()
        .map(|(o, _)| {
            let mut row = vec![o.to_string()];
            for r in runs {
                let n = r.outcomes.iter().find(|(k, _)| k == o).map(|(_, n)| *n).unwrap_or(0);
                row.push(if n == 0 {
                    "–".into()
                } else {
                    format!(
                        "{} ({:.1}%)",
                        thousands(n as u64),
                        100.0 * n as f64 / r.episodes.max(1) as f64
                    )
                });
            }
            row
        })
        .collect();
    Table {
        id: "outcomes".into(),
        title: "Episode outcomes and failure reasons".into(),
        groups: Vec::new(),
        lead: 0,
        columns,
        rows,
        notes: vec!["From the end reason in episodes.jsonl and the episode's own metrics: success = SR; error messages are grouped with ids and numbers left out (…).".into()],
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn run(name: &str, kind: DatasetKind, metrics: &[(&str, f64)]) -> RunSummary {
        RunSummary {
            name: name.into(),
            agent: "flexvln".into(),
            episode_s: 0.0,
            config: "cfg".into(),
            llm: "gpt-4o-mini".into(),
            perception: "annotations".into(),
            oracle_note: None,
            planner_note: None,
            verifier_note: None,
            scene_note: None,
            dataset: kind,
            split: "val_unseen".into(),
            reconstructed: false,
            status: RunStatus::Complete,
            episodes: 3521,
            selected: 3521,
            split_total: 3521,
            metrics: metrics.iter().map(|(k, v)| (k.to_string(), *v)).collect(),
            ledger: LedgerSummary::default(),
            role_models: BTreeMap::new(),
            latency: Vec::new(),
            outcomes: Vec::new(),
            wall_s: None,
            intervals: None,
        }
    }

    #[test]
    fn reverie_rows_follow_the_papers_columns_under_navigation_and_grounding() {
        let mut a = run(
            "a",
            DatasetKind::Reverie,
            &[
                ("tl", 12.345),
                ("osr", 70.591),
                ("sr", 32.94),
                ("spl", 24.336),
                ("rgs", 22.75),
                ("rgspl", 16.1),
                ("ndtw", 1.0),
            ],
        );
        a.oracle_note = Some("ground-truth objects (an oracle)".into());
        let mut b = run("b", DatasetKind::Reverie, &[("sr", 1.0)]);
        b.status = RunStatus::Partial;
        b.episodes = 5;
        b.selected = 20;
        let t = &metric_tables(&[a, b])[0];
        assert_eq!(t.title, "REVERIE val_unseen");
        let names: Vec<&str> = t.columns.iter().map(|c| c.name.as_str()).collect();
        assert_eq!(
            names,
            [
                "Run",
                "Agent",
                "Config",
                "LLM",
                "Perception",
                "Episodes",
                "TL",
                "OSR↑",
                "SR↑",
                "SPL↑",
                "RGS↑",
                "RGSPL↑"
            ]
        );
        assert_eq!(
            t.groups,
            vec![("Navigation".to_string(), 4), ("Grounding".to_string(), 2)]
        );
        assert_eq!(t.rows[0][6..], ["12.35", "70.59", "32.94", "24.34", "22.75", "16.10"]);
        assert_eq!(t.rows[0][1], "flexvln");
        assert_eq!(t.rows[0][4], "annotations (oracle objects)†");
        assert_eq!(t.rows[1][5], "5 of 20 (partial) [split: 3,521]");
        assert_eq!(t.rows[1][6], "–", "a metric the run does not have");
        assert!(
            t.notes
                .iter()
                .any(|n| n.starts_with("† Objects from ground-truth objects (an oracle)")),
            "{:?}",
            t.notes
        );
        assert!(t.notes.iter().any(|n| n.starts_with("partial:")));
        // Scenes from the house regions are ground truth too, and say so.
        let mut c = run("c", DatasetKind::Reverie, &[("sr", 1.0)]);
        c.oracle_note = Some("ground-truth objects (an oracle)".into());
        c.scene_note = Some("scenes from the house regions".into());
        let tc = &metric_tables(&[c])[0];
        assert_eq!(tc.rows[0][4], "annotations (oracle objects, scenes)†");
        assert!(
            tc.notes.iter().any(|n| n == "† Scenes: scenes from the house regions."),
            "{:?}",
            tc.notes
        );
        let md = t.markdown();
        let lines: Vec<&str> = md.lines().collect();
        assert_eq!(lines[0], "### REVERIE val_unseen");
        assert_eq!(
            lines[2],
            "| Run | Agent | Config | LLM | Perception | Episodes | TL | OSR↑ | SR↑ | SPL↑ | RGS↑ | RGSPL↑ |"
        );
        assert_eq!(lines[3], "|---|---|---|---|---|---:|---:|---:|---:|---:|---:|---:|");
        assert!(
            lines[4].starts_with("| a | flexvln | cfg | gpt-4o-mini | annotations (oracle objects)† | 3,521 | 12.35 |"),
            "{}",
            lines[4]
        );
        let html = t.html();
        assert!(
            html.contains("<th rowspan=\"2\">Run</th>")
                && html.contains(
                    "<th class=\"group\" colspan=\"4\">Navigation</th><th class=\"group\" colspan=\"2\">Grounding</th>"
                ),
            "{html}"
        );
    }

    #[test]
    fn each_dataset_and_split_gets_its_own_table_and_cvdn_says_reconstructed() {
        let mut c = run("c", DatasetKind::Cvdn, &[("tl", 30.0), ("gp", 3.63)]);
        c.reconstructed = true;
        let r = run(
            "r",
            DatasetKind::R2r,
            &[
                ("tl", 9.0),
                ("ne", 5.0),
                ("sr", 40.0),
                ("osr", 50.0),
                ("spl", 35.0),
                ("ndtw", 50.0),
                ("sdtw", 30.0),
            ],
        );
        let mut r2 = r.clone();
        r2.split = "val_seen".into();
        let t = metric_tables(&[c, r.clone(), r2, r]);
        assert_eq!(
            t.iter().map(|t| t.title.as_str()).collect::<Vec<_>>(),
            [
                "CVDN-target val_unseen (reconstructed)",
                "R2R val_unseen",
                "R2R val_seen"
            ]
        );
        assert_eq!(t[0].rows[0][6..], ["30.00", "3.63"]);
        assert!(t[0].notes.iter().any(|n| n.contains("reconstructed by flexvln")));
        assert_eq!(t[1].rows.len(), 2, "one row per run");
        assert!(t[1].groups.is_empty(), "R2R's table has no groups");
        let heads: Vec<&str> = t[1].columns[6..].iter().map(|c| c.name.as_str()).collect();
        assert_eq!(heads, ["TL", "NE↓", "SR↑", "OSR↑", "SPL↑", "nDTW↑"]);
        assert_eq!(t[1].notes.last().unwrap(), "SR, OSR, SPL, nDTW in %; TL, NE in metres.");
    }

    #[test]
    fn cells_are_escaped_for_markdown_and_html() {
        let mut a = run("a|b", DatasetKind::Cvdn, &[]);
        a.llm = "<script>alert(1)</script>".into();
        let t = &metric_tables(&[a])[0];
        assert!(t.markdown().contains("| a\\|b |"));
        let html = t.html();
        assert!(!html.contains("<script>") && html.contains("&lt;script&gt;"));
    }

    #[test]
    fn cost_table_has_table_x_columns_with_thousands_separators() {
        let mut a = run("a", DatasetKind::Reverie, &[]);
        a.episodes = 100;
        let rec = |role: &str, p: u64, c: u64, cost: f64, ms: f64, hit: bool| CallRecord {
            role: role.into(),
            model: "m".into(),
            provider_model: "gpt-4o-mini".into(),
            prompt_tokens: p,
            completion_tokens: c,
            cost_usd: cost,
            latency_ms: ms,
            cache_hit: hit,
            ..Default::default()
        };
        let calls = vec![
            rec("planner", 400_000, 5_853, 0.07, 60_000.0, false),
            rec("verifier", 1000, 0, 0.01, 30_000.0, false),
            rec("planner", 9999, 9, 0.0, 5.0, true),
        ];
        a.ledger = LedgerSummary::from_records(&calls);
        a.wall_s = Some(90.0);
        a.latency = latency_by_model(&calls);
        let t = cost_table(&[a.clone()]);
        assert_eq!(
            t.columns.iter().take(6).map(|c| c.name.as_str()).collect::<Vec<_>>(),
            [
                "Run",
                "Episodes",
                "LLM calls",
                "Total tokens",
                "Cost ($)",
                "Inf. time (min)"
            ]
        );
        assert_eq!(
            t.rows[0][2..9],
            ["3", "406,853", "0.0800", "1.5", "1.5", "0.0", "0.0008"]
        );
        let roles = role_table(&[a.clone()]);
        assert_eq!(roles.rows.len(), 2);
        assert_eq!(roles.rows[0][1..5], ["planner", "", "2", "1"]);
        let l = latency_table(&[a]);
        assert_eq!(
            l.rows[0][1..4],
            ["m (gpt-4o-mini)", "2", "30000"],
            "cache hits are not latency samples"
        );
    }

    #[test]
    fn outcomes_sort_success_first_and_group_errors_without_ids() {
        assert_eq!(
            error_kind("no precomputed observation for scan 2azQ1b91cZZ viewpoint 8e8d691920d14c8e8a3a2371edeb6edd"),
            "no precomputed observation for scan … viewpoint …"
        );
        let v = count_outcomes([
            "error: x".to_string(),
            "success".into(),
            "planner call budget spent (planner_budget)".into(),
            "error: x".into(),
            "stopped, goal never reached".into(),
        ]);
        assert_eq!(
            v.iter().map(|(o, n)| (o.as_str(), *n)).collect::<Vec<_>>(),
            [
                ("success", 1),
                ("stopped, goal never reached", 1),
                ("planner call budget spent (planner_budget)", 1),
                ("error: x", 2)
            ]
        );
        let mut a = run("a", DatasetKind::Reverie, &[]);
        a.episodes = 4;
        a.outcomes = v;
        let t = outcome_table(&[a]);
        assert_eq!(t.rows[3], ["error: x", "2 (50.0%)"]);
    }

    #[test]
    fn fixed_never_writes_minus_zero() {
        assert_eq!(
            [fixed(-0.0, 2), fixed(-0.001, 2), fixed(-0.5, 1), fixed(2.345, 2)],
            ["0.00", "0.00", "-0.5", "2.35"]
        );
    }

    #[test]
    fn thousands_separates_groups_of_three() {
        assert_eq!(
            [thousands(0), thousands(999), thousands(1000), thousands(3_288_733)],
            ["0", "999", "1,000", "3,288,733"]
        );
    }
}
