//! Training data for the trained followers, and the sequential roll-out both training and
//! quick validation use.
//!
//! Imitation learning with a shortest-path teacher: for every instruction of a split, the
//! agent walks from the start; at every step the rows of the step are written together with
//! the teacher's choice — for xmodal/history the neighbour on the shortest path to the goal
//! (stop at the goal); for topo the frontier viewpoint nearest the goal, as DUET's teacher.
//! With probability `noise` the agent then takes a random move instead (so the data also
//! holds states off the path, and how to recover from them); with a `policy` it follows the
//! model being trained (DAgger). Files written to `out/`:
//!
//! | file          | content                                                    |
//! |---------------|------------------------------------------------------------|
//! | `rows.f32`    | all rows, little-endian f32, `width` per row               |
//! | `groups.u32`  | rows per step                                              |
//! | `labels.u32`  | the teacher's row within each step                         |
//! | `episodes.u32`| the episode index of each step                             |
//! | `vocab.txt`   | the vocabulary used (built from the split when not given)  |
//! | `meta.json`   | kind, width, feature names, counts                         |

use rand::{Rng, SeedableRng};
use std::collections::HashMap;
use std::io::Write;
use std::path::Path;
use std::sync::Arc;

use super::features::{
    feature_names, to_logits, FeatureSpec, ModelKind, ParsedInstruction, RowTarget, StepRows, StepState,
    FEATURE_VERSION,
};
use super::model::FollowerModel;
use super::world::FollowerWorld;
use crate::benchmark::Episode;
use crate::env::{NavGraph, NodeIx};

/// The teacher's row for a step, or `None` when the goal is unreachable.
pub fn teacher(g: &NavGraph, rows: &StepRows, current: NodeIx, goal: NodeIx, kind: ModelKind) -> Option<usize> {
    if current == goal {
        return rows.targets.iter().position(|t| *t == RowTarget::Stop);
    }
    match kind {
        ModelKind::Xmodal | ModelKind::History => {
            let path = g.shortest_path(current, goal)?;
            let next = *path.get(1)?;
            rows.targets.iter().position(|t| *t == RowTarget::Node(next))
        }
        ModelKind::Topo => {
            let mut best: Option<(usize, f64)> = None;
            for (i, t) in rows.targets.iter().enumerate() {
                if let RowTarget::Node(n) = *t {
                    let d = g.distance(n, goal);
                    if d.is_finite() && best.is_none_or(|(_, b)| d < b - 1e-9) {
                        best = Some((i, d));
                    }
                }
            }
            best.map(|(i, _)| i)
        }
    }
}

/// How a roll-out picks its moves.
pub enum Driver<'a> {
    /// The teacher, with a random move instead with probability `noise`.
    Teacher { noise: f64 },
    /// The model (argmax), for validation or DAgger; `noise` as above.
    Model { model: &'a mut FollowerModel, noise: f64 },
}

/// One roll-out: the trajectory, and (when `record`) each step's rows and teacher label.
pub struct Rollout {
    pub path: Vec<NodeIx>,
    pub steps: Vec<(StepRows, Option<usize>)>,
}

/// Walk one episode with `spec`'s features. `goal` is needed for the teacher and labels.
#[allow(clippy::too_many_arguments)]
pub fn rollout(
    g: &NavGraph,
    world: &FollowerWorld,
    spec: &FeatureSpec,
    ep: &Episode,
    goal: Option<NodeIx>,
    driver: &mut Driver<'_>,
    max_moves: usize,
    record: bool,
    rng: &mut impl Rng,
) -> Result<Rollout, String> {
    let places = world
        .scan(&ep.scan)
        .ok_or_else(|| format!("no places for scan {}", ep.scan))?;
    let start = g
        .ix(&ep.start)
        .ok_or_else(|| format!("{}: start {} not in the graph", ep.instr_id, ep.start))?;
    let ins = ParsedInstruction::parse(&ep.instruction);
    let (mut cur, mut heading) = (start, ep.heading);
    let mut path = vec![start];
    let mut steps = Vec::new();
    for moves in 0..=max_moves {
        let state = StepState {
            graph: g,
            places,
            current: cur,
            heading,
            moves,
            visited: &path,
        };
        let rows = spec.rows(&ins, &state);
        let label = goal.and_then(|goal| teacher(g, &rows, cur, goal, spec.kind));
        let choice: RowTarget = {
            let random = match driver {
                Driver::Teacher { noise } | Driver::Model { noise, .. } => rng.gen_bool(noise.clamp(0.0, 1.0)),
            };
            if random && moves < max_moves {
                let nb = g.neighbours(cur);
                RowTarget::Node(nb[rng.gen_range(0..nb.len())].0)
            } else {
                match driver {
                    Driver::Teacher { .. } => label.map(|i| rows.targets[i]).unwrap_or(RowTarget::Stop),
                    Driver::Model { model, .. } => {
                        let scores = model.score(&rows).map_err(|e| e.to_string())?;
                        let (cands, logits, stop) = to_logits(g, cur, &rows, &scores);
                        let mut best = (RowTarget::Stop, stop);
                        for (c, l) in cands.iter().zip(logits) {
                            if l > best.1 {
                                best = (RowTarget::Node(*c), l);
                            }
                        }
                        best.0
                    }
                }
            }
        };
        if record {
            steps.push((rows, label));
        }
        let next = match choice {
            RowTarget::Stop => break,
            // A topo target is reached by its first hop; neighbours directly.
            RowTarget::Node(n) if g.is_neighbour(cur, n) => n,
            RowTarget::Node(n) => match g.shortest_path(cur, n).and_then(|p| p.get(1).copied()) {
                Some(h) => h,
                None => break,
            },
        };
        if moves == max_moves {
            break;
        }
        heading = g.heading(cur, next);
        cur = next;
        path.push(next);
    }
    Ok(Rollout { path, steps })
}

/// What [`write`] produced.
#[derive(Debug, Clone, serde::Serialize)]
pub struct DatasetSummary {
    pub episodes: usize,
    pub steps: usize,
    pub rows: usize,
    pub width: usize,
    pub skipped: usize,
}

/// Options of [`write`].
pub struct DatasetOptions<'a> {
    /// One roll-out per instruction per value: e.g. `[0.0, 0.3]` walks each twice.
    pub noise: Vec<f64>,
    pub seed: u64,
    pub max_moves: usize,
    /// DAgger: roll out with this model instead of the teacher (labels stay the teacher's).
    pub policy: Option<&'a mut FollowerModel>,
}

/// Roll out every episode and write the training files to `out`.
pub fn write(
    graphs: &HashMap<String, Arc<NavGraph>>,
    world: &FollowerWorld,
    spec: &FeatureSpec,
    episodes: &[Episode],
    out: &Path,
    mut opts: DatasetOptions<'_>,
) -> Result<DatasetSummary, String> {
    std::fs::create_dir_all(out).map_err(|e| format!("{}: {e}", out.display()))?;
    let open = |name: &str| -> Result<std::io::BufWriter<std::fs::File>, String> {
        let p = out.join(name);
        std::fs::File::create(&p)
            .map(std::io::BufWriter::new)
            .map_err(|e| format!("{}: {e}", p.display()))
    };
    let (mut rows_f, mut groups_f, mut labels_f, mut eps_f) = (
        open("rows.f32")?,
        open("groups.u32")?,
        open("labels.u32")?,
        open("episodes.u32")?,
    );
    let wr = |w: &mut std::io::BufWriter<std::fs::File>, b: &[u8]| w.write_all(b).map_err(|e| e.to_string());
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(opts.seed);
    let mut summary = DatasetSummary {
        episodes: 0,
        steps: 0,
        rows: 0,
        width: spec.width(),
        skipped: 0,
    };
    for (ei, ep) in episodes.iter().enumerate() {
        let Some(g) = graphs.get(&ep.scan) else {
            summary.skipped += 1;
            continue;
        };
        let Some(goal) = ep.gt_path.last().and_then(|v| g.ix(v)) else {
            summary.skipped += 1;
            continue;
        };
        for &noise in &opts.noise {
            let mut driver = match opts.policy.as_deref_mut() {
                Some(model) => Driver::Model { model, noise },
                None => Driver::Teacher { noise },
            };
            let r = rollout(
                g,
                world,
                spec,
                ep,
                Some(goal),
                &mut driver,
                opts.max_moves,
                true,
                &mut rng,
            )?;
            for (rows, label) in r.steps {
                let Some(label) = label else { continue };
                for v in &rows.data {
                    wr(&mut rows_f, &v.to_le_bytes())?;
                }
                wr(&mut groups_f, &(rows.targets.len() as u32).to_le_bytes())?;
                wr(&mut labels_f, &(label as u32).to_le_bytes())?;
                wr(&mut eps_f, &(ei as u32).to_le_bytes())?;
                summary.steps += 1;
                summary.rows += rows.targets.len();
            }
        }
        summary.episodes += 1;
    }
    for w in [&mut rows_f, &mut groups_f, &mut labels_f, &mut eps_f] {
        w.flush().map_err(|e| e.to_string())?;
    }
    std::fs::write(out.join("vocab.txt"), spec.vocab.words.join("\n") + "\n").map_err(|e| e.to_string())?;
    let meta = serde_json::json!({
        "kind": spec.kind,
        "feature_version": FEATURE_VERSION,
        "width": spec.width(),
        "vocab_size": spec.vocab.len(),
        "feature_names": feature_names(spec),
        "summary": summary,
        "noise": opts.noise,
        "seed": opts.seed,
        "dagger": opts.policy.is_some(),
    });
    std::fs::write(
        out.join("meta.json"),
        serde_json::to_vec_pretty(&meta).map_err(|e| e.to_string())?,
    )
    .map_err(|e| e.to_string())?;
    Ok(summary)
}
