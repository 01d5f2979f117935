//! Sanity baselines.
//!
//! - **shortest**: the oracle. It walks the shortest path from the start to the nearest goal
//!   viewpoint (REVERIE: a viewpoint the target is visible from; R2R: the path's end; CVDN:
//!   the nearest end panorama; SOON: the nearest target viewpoint) and predicts the true
//!   object. It must score SR = 100 on REVERIE and R2R val splits.
//! - **random**: a seeded random walk. Each episode's generator is seeded from the run seed
//!   and the episode id alone, so a run is reproducible and one episode's walk does not
//!   depend on which other episodes are in the file. It takes 3–7 steps (uniform), never
//!   steps straight back unless at a dead end, and predicts a uniformly chosen object
//!   annotated at its final viewpoint (REVERIE; `-1` when none is) or a uniform direction
//!   (SOON).

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use sha2::{Digest, Sha256};
use std::f64::consts::{PI, TAU};

use crate::benchmark::episode::{Episode, Goal};
use crate::benchmark::objects::ObjectIndex;
use crate::benchmark::score::ScoringContext;
use crate::benchmark::submission::{Entry, Step};
use crate::env::{NavGraph, NodeIx};

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BaselineAgent {
    Shortest,
    Random,
}

#[derive(Debug, thiserror::Error)]
pub enum BaselineError {
    #[error("episode {instr_id}: {message}")]
    Episode { instr_id: String, message: String },
}

/// Run a baseline over every episode of the context.
pub fn run(ctx: &ScoringContext, agent: BaselineAgent, seed: u64) -> Result<Vec<Entry>, BaselineError> {
    ctx.episodes
        .iter()
        .map(|ep| {
            let graph = ctx.graph(&ep.scan);
            match agent {
                BaselineAgent::Shortest => shortest(graph, ep),
                BaselineAgent::Random => Ok(random(graph, ctx.objects.as_deref(), ep, seed)),
            }
        })
        .collect()
}

fn fail(ep: &Episode, message: impl Into<String>) -> BaselineError {
    BaselineError::Episode {
        instr_id: ep.instr_id.clone(),
        message: message.into(),
    }
}

/// Turn a node path into trajectory steps whose heading faces the direction of travel.
pub fn steps(graph: &NavGraph, path: &[NodeIx], start_heading: f64) -> Vec<Step> {
    let mut heading = start_heading;
    path.iter()
        .enumerate()
        .map(|(k, &ix)| {
            if k > 0 {
                heading = graph.heading(path[k - 1], ix);
            }
            Step {
                viewpoint: graph.id(ix).to_string(),
                heading,
                elevation: 0.0,
            }
        })
        .collect()
}

/// The oracle: shortest path to the nearest goal viewpoint.
pub fn shortest(graph: &NavGraph, ep: &Episode) -> Result<Entry, BaselineError> {
    let start = graph
        .ix(&ep.start)
        .ok_or_else(|| fail(ep, format!("start `{}` is not in the graph", ep.start)))?;
    let goals = ep.goal_viewpoints();
    if goals.is_empty() {
        return Err(fail(
            ep,
            "the split has no ground truth: the shortest-path oracle needs it",
        ));
    }
    let best = goals
        .iter()
        .filter_map(|vp| graph.ix(vp))
        .filter(|&g| graph.distance(start, g).is_finite())
        .min_by(|&a, &b| graph.distance(start, a).total_cmp(&graph.distance(start, b)))
        .ok_or_else(|| fail(ep, "no goal viewpoint is reachable from the start"))?;
    let path = graph.shortest_path(start, best).unwrap_or_else(|| vec![start]);
    let mut entry = Entry::new(ep.instr_id.clone(), steps(graph, &path, ep.heading));
    match &ep.goal {
        Goal::Object { obj_id, .. } => entry.pred_obj_id = Some(obj_id.clone()),
        Goal::SoonTargets { targets } => {
            if let Some(t) = targets.get(graph.id(best)) {
                entry.obj_heading = Some(t.center.0);
                entry.obj_elevation = Some(t.center.1);
            }
        }
        _ => {}
    }
    Ok(entry)
}

/// The per-episode generator: seeded from the run seed and the episode id.
pub fn episode_rng(seed: u64, instr_id: &str) -> ChaCha8Rng {
    let mut h = Sha256::new();
    h.update(seed.to_le_bytes());
    h.update(instr_id.as_bytes());
    let digest: [u8; 32] = h.finalize().into();
    ChaCha8Rng::from_seed(digest)
}

/// A seeded random walk.
pub fn random(graph: &NavGraph, objects: Option<&ObjectIndex>, ep: &Episode, seed: u64) -> Entry {
    let mut rng = episode_rng(seed, &ep.instr_id);
    let mut path = Vec::new();
    if let Some(start) = graph.ix(&ep.start) {
        path.push(start);
        let n_steps = rng.gen_range(3..=7);
        for _ in 0..n_steps {
            let cur = *path.last().unwrap_or(&start);
            let prev = path.len().checked_sub(2).map(|i| path[i]);
            let options: Vec<NodeIx> = graph
                .neighbours(cur)
                .iter()
                .map(|&(v, _)| v)
                .filter(|&v| Some(v) != prev)
                .collect();
            let options = if options.is_empty() {
                graph.neighbours(cur).iter().map(|&(v, _)| v).collect()
            } else {
                options
            };
            if options.is_empty() {
                break;
            }
            path.push(options[rng.gen_range(0..options.len())]);
        }
    }
    let mut entry = if path.is_empty() {
        // The start is not in the graph: submit it as is and let scoring say so.
        Entry::new(
            ep.instr_id.clone(),
            vec![Step {
                viewpoint: ep.start.clone(),
                heading: ep.heading,
                elevation: 0.0,
            }],
        )
    } else {
        Entry::new(ep.instr_id.clone(), steps(graph, &path, ep.heading))
    };
    match (&ep.goal, objects) {
        (Goal::Object { .. } | Goal::Hidden, Some(objects)) => {
            let last = entry
                .trajectory
                .last()
                .map(|s| s.viewpoint.as_str())
                .unwrap_or(&ep.start);
            let here = objects.objects_at(&ep.scan, last);
            entry.pred_obj_id = Some(if here.is_empty() {
                "-1".to_string()
            } else {
                here[rng.gen_range(0..here.len())].obj_id.clone()
            });
        }
        (Goal::SoonTargets { .. }, _) => {
            entry.obj_heading = Some(rng.gen_range(0.0..TAU));
            entry.obj_elevation = Some(rng.gen_range(-PI / 6.0..PI / 6.0));
        }
        _ => {}
    }
    entry
}
