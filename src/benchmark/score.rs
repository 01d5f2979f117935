//! `flexvln score`: check a submission like the official tools do, then score it.
//!
//! Checks, each reported with the entry it concerns:
//! - every id belongs to the split, none appears twice, none is missing (unless
//!   `allow_missing`, which scores what is there and reports coverage);
//! - `trajectory[0]` is the episode's start viewpoint;
//! - every viewpoint is a node of the scan, and consecutive distinct viewpoints are graph
//!   neighbours (with `expand`, gaps are filled with shortest paths instead).

use serde::Serialize;
use std::collections::{HashMap, HashSet};
use std::path::Path;
use std::sync::Arc;

use super::datasets;
use super::episode::{DatasetKind, Episode};
use super::metrics::{self, EpisodeMetrics, MetricError, Outcome, Summary};
use super::objects::ObjectIndex;
use super::record::DatasetError;
use super::stats::{CiOptions, IntervalSet, Sample};
use super::submission::{self, Entry};
use crate::datadir::DataRoot;
use crate::env::{GraphError, GraphStore, NavGraph, NodeIx};

#[derive(Debug, thiserror::Error)]
pub enum ScoreError {
    #[error(transparent)]
    Dataset(#[from] DatasetError),
    #[error(transparent)]
    Graph(#[from] GraphError),
    #[error(transparent)]
    Metric(#[from] MetricError),
    #[error("{path}: {count} problem(s) found, the submission was not scored:\n  {}{more}", shown.join("\n  "),
        more = if *count > shown.len() { format!("\n  ... and {} more", count - shown.len()) } else { String::new() })]
    Rejected {
        path: String,
        count: usize,
        shown: Vec<String>,
    },
}

/// A split ready to be scored against: its episodes, graphs and (REVERIE) objects.
pub struct ScoringContext {
    pub dataset: DatasetKind,
    pub split: String,
    pub episodes: Vec<Episode>,
    pub graphs: HashMap<String, Arc<NavGraph>>,
    pub objects: Option<Arc<ObjectIndex>>,
}

impl ScoringContext {
    /// Load a split, the graphs of its scans (in parallel) and, for REVERIE, BBoxes.json.
    pub fn load(root: &DataRoot, dataset: DatasetKind, split: &str) -> Result<ScoringContext, ScoreError> {
        let objects = match dataset {
            DatasetKind::Reverie => Some(Arc::new(ObjectIndex::load(&root.reverie_bboxes())?)),
            _ => None,
        };
        let episodes = datasets::load(root, dataset, split, objects.as_deref())?;
        let store = GraphStore::open(&root.connectivity_dir())?;
        Self::from_parts(dataset, split, episodes, &store, objects)
    }

    /// Build from already-loaded parts; graphs come from `store`.
    pub fn from_parts(
        dataset: DatasetKind,
        split: &str,
        episodes: Vec<Episode>,
        store: &GraphStore,
        objects: Option<Arc<ObjectIndex>>,
    ) -> Result<ScoringContext, ScoreError> {
        let mut scans: Vec<&str> = episodes.iter().map(|e| e.scan.as_str()).collect();
        scans.sort_unstable();
        scans.dedup();
        store.preload(Some(&scans), crate::env::store::default_threads())?;
        let mut graphs = HashMap::new();
        for scan in scans {
            graphs.insert(scan.to_string(), store.get(scan)?);
        }
        Ok(ScoringContext {
            dataset,
            split: split.to_string(),
            episodes,
            graphs,
            objects,
        })
    }

    pub fn graph(&self, scan: &str) -> &NavGraph {
        // Every episode's scan was loaded in `from_parts`.
        &self.graphs[scan]
    }
}

#[derive(Debug, Clone, Copy, Default)]
pub struct ScoreOptions {
    /// Fill gaps between non-neighbouring viewpoints with shortest paths.
    pub expand: bool,
    /// Score the entries present; report coverage instead of failing on missing ids.
    pub allow_missing: bool,
}

/// The result of scoring one submission.
#[derive(Debug, Clone, Serialize)]
pub struct ScoreReport {
    pub dataset: DatasetKind,
    pub split: String,
    /// Episodes scored.
    pub episodes: usize,
    /// Episodes in the split.
    pub total: usize,
    /// Ids of the split absent from the submission (only with `allow_missing`).
    pub missing: Vec<String>,
    pub summary: Summary,
    pub rows: Vec<EpisodeMetrics>,
    /// The scan of each row (`scans[i]` of `rows[i]`), for the scan bootstrap.
    pub scans: Vec<String>,
    /// Viewpoints inserted by `expand`.
    pub expanded_steps: usize,
    /// Things that do not invalidate the submission but that a user should know.
    pub warnings: Vec<String>,
    /// CVDN-target is rebuilt by flexvln: its results must say so.
    pub reconstructed: bool,
}

impl ScoreReport {
    /// The bootstrap intervals of every metric (see [`super::stats`]).
    pub fn intervals(&self, opts: &CiOptions) -> IntervalSet {
        IntervalSet::compute(&Sample::from_rows(&self.rows, &self.scans), opts)
    }

    /// The one-object JSON of `flexvln score --json` with the default intervals.
    pub fn to_json(&self) -> serde_json::Value {
        self.to_json_with(&CiOptions::default())
    }

    /// The one-object JSON of `flexvln score --json`: `episodes`, the metric keys and `ci`,
    /// each metric's interval made with `opts`.
    pub fn to_json_with(&self, opts: &CiOptions) -> serde_json::Value {
        let mut m = serde_json::Map::new();
        m.insert("dataset".into(), self.dataset.name().into());
        m.insert("split".into(), self.split.clone().into());
        m.insert("episodes".into(), self.episodes.into());
        for key in self.dataset.metric_keys() {
            if let Some(v) = self.summary.get(key) {
                m.insert((*key).into(), v.into());
            }
        }
        if self.total != self.episodes || !self.missing.is_empty() {
            m.insert("total".into(), self.total.into());
            m.insert(
                "coverage".into(),
                (self.episodes as f64 / self.total.max(1) as f64).into(),
            );
            m.insert("missing".into(), self.missing.len().into());
        }
        if self.expanded_steps > 0 {
            m.insert("expanded_steps".into(), self.expanded_steps.into());
        }
        if self.reconstructed {
            m.insert("reconstructed".into(), true.into());
        }
        if !self.warnings.is_empty() {
            m.insert("warnings".into(), self.warnings.clone().into());
        }
        if !self.rows.is_empty() {
            m.insert("ci".into(), self.intervals(opts).to_json(self.dataset.metric_keys()));
        }
        serde_json::Value::Object(m)
    }
}

/// Read `path` and score it.
pub fn score_file(ctx: &ScoringContext, path: &Path, opts: ScoreOptions) -> Result<ScoreReport, ScoreError> {
    let entries = submission::load(path, ctx.dataset)?;
    score_entries(ctx, &entries, opts, &path.display().to_string())
}

/// Validate and score parsed entries; `source` names them in errors.
pub fn score_entries(
    ctx: &ScoringContext,
    entries: &[Entry],
    opts: ScoreOptions,
    source: &str,
) -> Result<ScoreReport, ScoreError> {
    let by_id: HashMap<&str, usize> = ctx
        .episodes
        .iter()
        .enumerate()
        .map(|(i, e)| (e.instr_id.as_str(), i))
        .collect();
    let field = submission::id_field(ctx.dataset);
    let mut problems = Vec::new();
    let mut seen = HashSet::with_capacity(entries.len());
    // Per episode index: the validated node path.
    let mut paths: Vec<Option<(Vec<NodeIx>, &Entry)>> = vec![None; ctx.episodes.len()];
    let mut expanded_steps = 0;
    let with_pred = entries.iter().filter(|e| e.pred_obj_id.is_some()).count();
    if ctx.dataset == DatasetKind::Reverie && with_pred != 0 && with_pred != entries.len() {
        problems.push(format!(
            "`predObjId` is given in {with_pred} of {} entries: give it in all (navigation + grounding) or none (navigation only)",
            entries.len()
        ));
    }
    for (n, entry) in entries.iter().enumerate() {
        let Some(&i) = by_id.get(entry.id.as_str()) else {
            problems.push(format!(
                "entry {n}: {field} `{}` is not in {} {}",
                entry.id, ctx.dataset, ctx.split
            ));
            continue;
        };
        if !seen.insert(entry.id.as_str()) {
            problems.push(format!("entry {n}: {field} `{}` appears more than once", entry.id));
            continue;
        }
        let episode = &ctx.episodes[i];
        match node_path(ctx.graph(&episode.scan), episode, entry, opts.expand) {
            Ok((path, added)) => {
                expanded_steps += added;
                paths[i] = Some((path, entry));
            }
            Err(msg) => problems.push(format!("entry {n} ({field} `{}`): {msg}", entry.id)),
        }
    }
    let missing: Vec<String> = ctx
        .episodes
        .iter()
        .filter(|e| !seen.contains(e.instr_id.as_str()))
        .map(|e| e.instr_id.clone())
        .collect();
    if !missing.is_empty() && !opts.allow_missing {
        let first: Vec<&str> = missing.iter().take(5).map(String::as_str).collect();
        problems.push(format!(
            "{} of {} {field}s of {} {} are missing (first: {}); pass --allow-missing to score the rest and report coverage",
            missing.len(),
            ctx.episodes.len(),
            ctx.dataset,
            ctx.split,
            first.join(", ")
        ));
    }
    if !problems.is_empty() {
        let count = problems.len();
        problems.truncate(20);
        return Err(ScoreError::Rejected {
            path: source.to_string(),
            count,
            shown: problems,
        });
    }

    let mut rows = Vec::with_capacity(entries.len());
    let mut scans = Vec::with_capacity(entries.len());
    let mut not_annotated = 0usize;
    for (episode, slot) in ctx.episodes.iter().zip(&paths) {
        let Some((path, entry)) = slot else { continue };
        let graph = ctx.graph(&episode.scan);
        if let (Some(pred), Some(objects)) = (&entry.pred_obj_id, &ctx.objects) {
            let last = graph.id(*path.last().unwrap_or(&path[0]));
            if !objects
                .objects_at(&episode.scan, last)
                .iter()
                .any(|o| &o.obj_id == pred)
            {
                not_annotated += 1;
            }
        }
        let outcome = Outcome {
            path,
            pred_obj_id: entry.pred_obj_id.as_deref(),
            obj_heading: entry.obj_heading,
            obj_elevation: entry.obj_elevation,
        };
        rows.push(metrics::evaluate(graph, ctx.objects.as_deref(), episode, &outcome)?);
        scans.push(episode.scan.clone());
    }
    let mut warnings = Vec::new();
    if not_annotated > 0 {
        warnings.push(format!(
            "{not_annotated} predObjId value(s) are not among the objects annotated at the final viewpoint (scored as given, like the official evaluator)"
        ));
    }
    Ok(ScoreReport {
        dataset: ctx.dataset,
        split: ctx.split.clone(),
        episodes: rows.len(),
        total: ctx.episodes.len(),
        missing,
        summary: Summary::from_rows(&rows),
        rows,
        scans,
        expanded_steps,
        warnings,
        reconstructed: ctx.episodes.iter().any(|e| e.reconstructed),
    })
}

/// The entry's trajectory as graph nodes, repeats collapsed, checked (or expanded).
fn node_path(graph: &NavGraph, episode: &Episode, entry: &Entry, expand: bool) -> Result<(Vec<NodeIx>, usize), String> {
    let Some(first) = entry.trajectory.first().map(|s| &s.viewpoint) else {
        return Err("empty trajectory".to_string());
    };
    if first != &episode.start {
        return Err(format!(
            "trajectory starts at `{first}`, not at the episode's start viewpoint `{}`",
            episode.start
        ));
    }
    let mut path: Vec<NodeIx> = Vec::with_capacity(entry.trajectory.len());
    let mut added = 0;
    for (k, step) in entry.trajectory.iter().enumerate() {
        let ix = graph.ix(&step.viewpoint).ok_or_else(|| {
            format!(
                "trajectory[{k}]: `{}` is not a viewpoint of scan {}",
                step.viewpoint,
                graph.scan()
            )
        })?;
        match path.last() {
            Some(&prev) if prev == ix => continue,
            Some(&prev) if !graph.is_neighbour(prev, ix) => {
                if !expand {
                    return Err(format!(
                        "trajectory[{k}]: `{}` is not a graph neighbour of `{}` (pass --expand to fill shortest paths)",
                        step.viewpoint,
                        graph.id(prev)
                    ));
                }
                let fill = graph.shortest_path(prev, ix).ok_or_else(|| {
                    format!(
                        "trajectory[{k}]: `{}` cannot be reached from `{}`",
                        step.viewpoint,
                        graph.id(prev)
                    )
                })?;
                added += fill.len().saturating_sub(2);
                path.extend_from_slice(&fill[1..]);
            }
            _ => path.push(ix),
        }
    }
    Ok((path, added))
}
