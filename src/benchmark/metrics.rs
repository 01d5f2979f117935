//! The official metrics, per episode, and their aggregation.
//!
//! Each function below follows one official evaluator line by line (see docs/metrics.md for the
//! formulas and their sources). They take the agent's path with consecutive repeats already
//! collapsed ([`collapse_repeats`]); repeats change no distance, only DTW, and the reference
//! notes define the path with them collapsed.
//!
//! Aggregation ([`Summary::from_rows`]) sums each per-episode value and divides by the
//! number of episodes, once, at the end; success-type values are reported ×100.

use serde::Serialize;
use std::collections::BTreeMap;
use std::f64::consts::{PI, TAU};

use super::episode::{DatasetKind, Episode, Goal, SoonTarget};
use super::objects::ObjectIndex;
use crate::env::{NavGraph, NodeIx};

/// Success radius of R2R, SOON and the oracle variants (metres).
pub const ERROR_MARGIN: f64 = 3.0;

/// What an agent did in one episode, as the metrics need it.
#[derive(Debug, Clone, PartialEq)]
pub struct Outcome<'a> {
    /// Visited viewpoints in order, consecutive repeats collapsed; `path[0]` is the start.
    pub path: &'a [NodeIx],
    /// REVERIE: the predicted object id.
    pub pred_obj_id: Option<&'a str>,
    /// SOON: predicted object direction (radians).
    pub obj_heading: Option<f64>,
    pub obj_elevation: Option<f64>,
}

#[derive(Debug, thiserror::Error)]
pub enum MetricError {
    #[error("episode {instr_id}: viewpoint `{from}` cannot reach `{to}` in scan {scan}: distance undefined")]
    Unreachable {
        instr_id: String,
        scan: String,
        from: String,
        to: String,
    },
    #[error("episode {instr_id}: {message}")]
    Invalid { instr_id: String, message: String },
}

/// One episode's metric values. `None` where a metric does not apply to the dataset.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct EpisodeMetrics {
    pub instr_id: String,
    pub tl: f64,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub ne: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub sr: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub osr: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub spl: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub ndtw: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub sdtw: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub rgs: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub rgspl: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub gp: Option<f64>,
}

impl EpisodeMetrics {
    /// `(key, value)` of the metrics present, in the canonical key order.
    pub fn values(&self) -> impl Iterator<Item = (&'static str, f64)> + '_ {
        [
            ("tl", Some(self.tl)),
            ("ne", self.ne),
            ("sr", self.sr),
            ("osr", self.osr),
            ("spl", self.spl),
            ("ndtw", self.ndtw),
            ("sdtw", self.sdtw),
            ("rgs", self.rgs),
            ("rgspl", self.rgspl),
            ("gp", self.gp),
        ]
        .into_iter()
        .filter_map(|(k, v)| v.map(|v| (k, v)))
    }
}

/// Keys reported ×100 (rates); the others are metres.
pub fn is_percentage(key: &str) -> bool {
    matches!(key, "sr" | "osr" | "spl" | "ndtw" | "sdtw" | "rgs" | "rgspl")
}

/// Aggregated metrics over episodes.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Summary {
    pub episodes: usize,
    /// Metric key → mean (×100 for rates).
    pub values: BTreeMap<&'static str, f64>,
}

impl Summary {
    /// Sum every value over the rows, then divide by the row count (×100 for rates).
    pub fn from_rows(rows: &[EpisodeMetrics]) -> Summary {
        let mut sums: BTreeMap<&'static str, (f64, usize)> = BTreeMap::new();
        for row in rows {
            for (k, v) in row.values() {
                let e = sums.entry(k).or_insert((0.0, 0));
                e.0 += v;
                e.1 += 1;
            }
        }
        let values = sums
            .into_iter()
            .map(|(k, (sum, n))| {
                let mean = sum / n as f64;
                (k, if is_percentage(k) { mean * 100.0 } else { mean })
            })
            .collect();
        Summary {
            episodes: rows.len(),
            values,
        }
    }

    pub fn get(&self, key: &str) -> Option<f64> {
        self.values.get(key).copied()
    }
}

/// Drop consecutive repeats of a viewpoint.
pub fn collapse_repeats(path: &mut Vec<NodeIx>) {
    path.dedup();
}

/// Score one episode according to its dataset's official evaluator.
pub fn evaluate(
    graph: &NavGraph,
    objects: Option<&ObjectIndex>,
    episode: &Episode,
    outcome: &Outcome<'_>,
) -> Result<EpisodeMetrics, MetricError> {
    let ctx = Ctx { graph, episode };
    if outcome.path.is_empty() {
        return Err(ctx.invalid("empty trajectory"));
    }
    match (&episode.goal, episode.dataset) {
        (Goal::Hidden, _) => Err(ctx.invalid("this split has no public ground truth; it cannot be scored here")),
        (Goal::Viewpoint { viewpoint }, DatasetKind::R2r) => r2r(&ctx, viewpoint, outcome),
        (Goal::Object { obj_id, .. }, DatasetKind::Reverie) => {
            let objects = objects.ok_or_else(|| ctx.invalid("REVERIE scoring needs BBoxes.json"))?;
            reverie(&ctx, objects, obj_id, outcome)
        }
        (Goal::SoonTargets { targets }, DatasetKind::Soon) => soon(&ctx, targets, outcome),
        (Goal::EndPanos { panos }, DatasetKind::Cvdn) => cvdn(&ctx, panos, outcome),
        (goal, kind) => Err(ctx.invalid(&format!("goal {goal:?} does not belong to dataset {kind}"))),
    }
}

struct Ctx<'a> {
    graph: &'a NavGraph,
    episode: &'a Episode,
}

impl Ctx<'_> {
    fn invalid(&self, message: &str) -> MetricError {
        MetricError::Invalid {
            instr_id: self.episode.instr_id.clone(),
            message: message.to_string(),
        }
    }

    fn node(&self, vp: &str) -> Result<NodeIx, MetricError> {
        self.graph.ix(vp).ok_or_else(|| {
            self.invalid(&format!(
                "viewpoint `{vp}` is not an included node of scan {}",
                self.graph.scan()
            ))
        })
    }

    /// A finite shortest distance, or an error naming both ends.
    fn d(&self, a: NodeIx, b: NodeIx) -> Result<f64, MetricError> {
        let d = self.graph.distance(a, b);
        if d.is_finite() {
            Ok(d)
        } else {
            Err(MetricError::Unreachable {
                instr_id: self.episode.instr_id.clone(),
                scan: self.graph.scan().to_string(),
                from: self.graph.id(a).to_string(),
                to: self.graph.id(b).to_string(),
            })
        }
    }

    fn trajectory_length(&self, path: &[NodeIx]) -> Result<f64, MetricError> {
        path.windows(2).map(|w| self.d(w[0], w[1])).sum()
    }

    fn gt_nodes(&self) -> Result<Vec<NodeIx>, MetricError> {
        self.episode.gt_path.iter().map(|vp| self.node(vp)).collect()
    }
}

fn bool01(b: bool) -> f64 {
    if b {
        1.0
    } else {
        0.0
    }
}

/// `ℓ / max(TL, ℓ, floor)`; when everything is zero (start = goal), a successful episode
/// gets SPL 1.
fn path_efficiency(gt_len: f64, tl: f64, floor: f64) -> f64 {
    let den = tl.max(gt_len).max(floor);
    if den > 0.0 {
        gt_len / den
    } else {
        1.0
    }
}

/// R2R (DUET `r2r/env.py`, Anderson et al.).
fn r2r(ctx: &Ctx<'_>, goal_vp: &str, out: &Outcome<'_>) -> Result<EpisodeMetrics, MetricError> {
    let path = out.path;
    let goal = ctx.node(goal_vp)?;
    let gt = ctx.gt_nodes()?;
    let tl = ctx.trajectory_length(path)?;
    let gt_len = ctx.trajectory_length(&gt)?;
    let ne = ctx.d(*path.last().unwrap_or(&path[0]), goal)?;
    let mut oracle = f64::INFINITY;
    for &p in path {
        oracle = oracle.min(ctx.d(p, goal)?);
    }
    let success = bool01(ne < ERROR_MARGIN);
    let ndtw = ndtw(ctx, path, &gt)?;
    Ok(EpisodeMetrics {
        instr_id: ctx.episode.instr_id.clone(),
        tl,
        ne: Some(ne),
        sr: Some(success),
        osr: Some(bool01(oracle < ERROR_MARGIN)),
        spl: Some(success * path_efficiency(gt_len, tl, 0.01)),
        ndtw: Some(ndtw),
        sdtw: Some(success * ndtw),
        ..Default::default()
    })
}

/// nDTW = exp(−DTW(path, gt) / (3 · |gt|)) with the usual recursion over shortest distances.
fn ndtw(ctx: &Ctx<'_>, path: &[NodeIx], gt: &[NodeIx]) -> Result<f64, MetricError> {
    let (n, m) = (path.len(), gt.len());
    let w = m + 1;
    let mut dtw = vec![f64::INFINITY; (n + 1) * w];
    dtw[0] = 0.0;
    for i in 1..=n {
        for j in 1..=m {
            let best = dtw[(i - 1) * w + j]
                .min(dtw[i * w + j - 1])
                .min(dtw[(i - 1) * w + j - 1]);
            dtw[i * w + j] = ctx.d(path[i - 1], gt[j - 1])? + best;
        }
    }
    Ok((-dtw[n * w + m] / (ERROR_MARGIN * m as f64)).exp())
}

/// REVERIE (official `tasks/REVERIE/eval_release.py`).
fn reverie(
    ctx: &Ctx<'_>,
    objects: &ObjectIndex,
    obj_id: &str,
    out: &Outcome<'_>,
) -> Result<EpisodeMetrics, MetricError> {
    let path = out.path;
    let scan = &ctx.episode.scan;
    let visible = |ix: NodeIx| objects.is_visible(scan, ctx.graph.id(ix), obj_id);
    let last = *path.last().unwrap_or(&path[0]);
    let success = bool01(visible(last));
    let oracle = bool01(path.iter().any(|&p| visible(p)));
    let tl = ctx.trajectory_length(path)?;
    let gt = ctx.gt_nodes()?;
    // ℓ is the shortest start → gt[-1] distance (not the GT path length as in DUET).
    let sp = ctx.d(gt[0], *gt.last().unwrap_or(&gt[0]))?;
    let eff = path_efficiency(sp, tl, 0.0);
    let (rgs, rgspl) = match out.pred_obj_id {
        Some(pred) => {
            let rgs = bool01(pred == obj_id);
            (Some(rgs), Some(rgs * eff))
        }
        None => (None, None),
    };
    Ok(EpisodeMetrics {
        instr_id: ctx.episode.instr_id.clone(),
        tl,
        sr: Some(success),
        osr: Some(oracle),
        spl: Some(success * eff),
        rgs,
        rgspl,
        ..Default::default()
    })
}

/// SOON (DUET `soon/env.py`, following the original SOON evaluation).
fn soon(
    ctx: &Ctx<'_>,
    targets: &BTreeMap<String, SoonTarget>,
    out: &Outcome<'_>,
) -> Result<EpisodeMetrics, MetricError> {
    let path = out.path;
    let gt = ctx.gt_nodes()?;
    let start = gt[0];
    let original_goal = *gt.last().unwrap_or(&start);
    let last = *path.last().unwrap_or(&path[0]);
    // The path viewpoint nearest the *original* goal (first one on ties).
    let mut nearest = path[0];
    let mut near_d = ctx.d(nearest, original_goal)?;
    for &p in path {
        let d = ctx.d(p, original_goal)?;
        if d < near_d {
            nearest = p;
            near_d = d;
        }
    }
    // Stopping at any annotated target viewpoint makes it the goal.
    let stop_target = targets.get(ctx.graph.id(last));
    let goal = if stop_target.is_some() { last } else { original_goal };
    let det = match (stop_target, out.obj_heading, out.obj_elevation) {
        (Some(t), Some(h), Some(e)) => bool01(soon_point_in_target(t, h, e)),
        _ => 0.0,
    };
    let tl = ctx.trajectory_length(path)?;
    let ne = ctx.d(last, goal)?;
    let oracle_error = ctx.d(nearest, goal)?;
    let gt_len = ctx.d(start, goal)?;
    let success = bool01(ne < ERROR_MARGIN);
    let eff = path_efficiency(gt_len, tl, 0.01);
    Ok(EpisodeMetrics {
        instr_id: ctx.episode.instr_id.clone(),
        tl,
        ne: Some(ne),
        sr: Some(success),
        osr: Some(bool01(oracle_error < ERROR_MARGIN)),
        spl: Some(success * eff),
        rgs: Some(det),
        rgspl: Some(det * eff),
        gp: Some(ctx.d(start, goal)? - ne),
        ..Default::default()
    })
}

/// Normalise (heading, elevation) the way SOON compares boxes: `(h / 2π, (e + π) / 2π)`.
pub fn soon_normalise(heading: f64, elevation: f64) -> (f64, f64) {
    (heading / TAU, (elevation + PI) / TAU)
}

/// Whether the predicted direction lies strictly inside the target polygon (corners in
/// left_top, right_top, right_bottom, left_bottom order), all normalised; a point on the
/// boundary is outside, as with shapely's `Polygon.contains`.
pub fn soon_point_in_target(target: &SoonTarget, obj_heading: f64, obj_elevation: f64) -> bool {
    let p = soon_normalise(obj_heading, obj_elevation);
    let poly: Vec<(f64, f64)> = target.corners.iter().map(|&(h, e)| soon_normalise(h, e)).collect();
    point_in_polygon(p, &poly)
}

/// Strict point-in-polygon (even-odd rule), boundary excluded.
pub fn point_in_polygon(p: (f64, f64), poly: &[(f64, f64)]) -> bool {
    let n = poly.len();
    if n < 3 {
        return false;
    }
    let mut inside = false;
    for i in 0..n {
        let a = poly[i];
        let b = poly[(i + 1) % n];
        // On the segment a-b: collinear and within its bounding box.
        let cross = (b.0 - a.0) * (p.1 - a.1) - (b.1 - a.1) * (p.0 - a.0);
        if cross == 0.0 && p.0 >= a.0.min(b.0) && p.0 <= a.0.max(b.0) && p.1 >= a.1.min(b.1) && p.1 <= a.1.max(b.1) {
            return false;
        }
        if (a.1 > p.1) != (b.1 > p.1) {
            let x = a.0 + (p.1 - a.1) * (b.0 - a.0) / (b.1 - a.1);
            if p.0 < x {
                inside = !inside;
            }
        }
    }
    inside
}

/// CVDN / NDH goal progress (mmurray/cvdn `tasks/NDH/eval.py`).
fn cvdn(ctx: &Ctx<'_>, panos: &[String], out: &Outcome<'_>) -> Result<EpisodeMetrics, MetricError> {
    let path = out.path;
    let start = ctx.node(&ctx.episode.start)?;
    let last = *path.last().unwrap_or(&path[0]);
    let mut d_start = f64::INFINITY;
    let mut d_end = f64::INFINITY;
    for vp in panos {
        let e = ctx.node(vp)?;
        d_start = d_start.min(ctx.d(start, e)?);
        d_end = d_end.min(ctx.d(last, e)?);
    }
    Ok(EpisodeMetrics {
        instr_id: ctx.episode.instr_id.clone(),
        tl: ctx.trajectory_length(path)?,
        gp: Some(d_start - d_end),
        ..Default::default()
    })
}
