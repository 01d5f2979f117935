//! Training data for the trained followers, and the sequential roll-out both training and
//! quick validation use.
//!
//! Imitation learning with a shortest-path teacher: for every instruction of a split, the
//! agent walks from the start; at every step the rows of the step are written together with
//! the teacher's choice — for xmodal/history the neighbour on the shortest path to the goal
//! (stop at the goal); for topo the frontier viewpoint nearest the goal, as DUET's teacher.
//! With probability `noise` the agent then takes a random move instead (so the data also
//! holds states off the path, and how to recover from them); with a `policy` it follows the
//! model being trained (DAgger).
//!
//! **Split guidance.** The pipeline gives the followers one guidance at a time, each after
//! the earlier ones (the paper's "map + multi"). So that the models learn that setting, a
//! share of the roll-outs ([`DatasetOptions::split_share`]) cuts the instruction into 2–3
//! sub-guidances at clause boundaries ([`segments`]), each ending at the ground-truth
//! viewpoint that its share of the words reaches along the path: the follower gets the
//! first, walks (the teacher heads for that sub-goal and stops there), then gets all so far
//! with the next one current, keeping its map, as `flexvln eval` does. Split roll-outs are
//! marked [`TextKind::Guidance`], whole ones [`TextKind::Instruction`] (a follower-only run's
//! setting), so a model learns both endings apart.
//!
//! Files written to `out/`:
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
    feature_names, to_logits, FeatureSpec, ModelKind, ParsedInstruction, RowTarget, StepRows, StepState, TextKind,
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
    /// Per guidance: whether the walk stopped at that guidance's goal (when known).
    pub reached: Vec<bool>,
}

/// A sub-guidance of an instruction cut at clause boundaries.
#[derive(Debug, Clone, PartialEq)]
pub struct Segment {
    /// Its text (a sentence of the original's clauses).
    pub text: String,
    /// The index in the ground-truth path where it ends.
    pub end: usize,
}

/// Cut `instruction` into `parts` sub-guidances (fewer when it has fewer clauses or the path
/// fewer moves; `None` below two) at the clause boundaries nearest equal shares of its
/// words, and align each with the path viewpoint reached by the same share of its
/// `path_len - 1` moves (at least one move each). The alignment is a proportional guess:
/// R2R has no sub-instruction annotations here.
pub fn segments(instruction: &str, path_len: usize, parts: usize) -> Option<Vec<Segment>> {
    let spans = super::text::clause_spans(instruction);
    let moves = path_len.checked_sub(1)?;
    let parts = parts.min(spans.len()).min(moves);
    if parts < 2 {
        return None;
    }
    let words: Vec<usize> = spans
        .iter()
        .map(|&(a, b)| super::text::tokens(&instruction[a..b]).len().max(1))
        .collect();
    let total: usize = words.iter().sum();
    let mut cum = vec![0.0f64];
    for w in &words {
        cum.push(cum.last().copied().unwrap_or(0.0) + *w as f64 / total as f64);
    }
    let c = spans.len();
    // Clause index where each part begins.
    let mut begins = vec![0usize];
    for j in 1..parts {
        let lo = begins[j - 1] + 1;
        let hi = c - (parts - j);
        let target = j as f64 / parts as f64;
        let best = (lo..=hi)
            .min_by(|&a, &b| (cum[a] - target).abs().total_cmp(&(cum[b] - target).abs()))
            .unwrap_or(lo);
        begins.push(best);
    }
    let mut out = Vec::with_capacity(parts);
    let mut prev_end = 0usize;
    for j in 0..parts {
        let first = begins[j];
        let last = begins.get(j + 1).map(|&b| b - 1).unwrap_or(c - 1);
        let mut text = instruction[spans[first].0..spans[last].1].trim().to_string();
        if !text.ends_with(['.', '!', '?']) {
            text.push('.');
        }
        if let Some(f) = text.get(..1) {
            let up = f.to_ascii_uppercase();
            text.replace_range(..1, &up);
        }
        let end = if j + 1 == parts {
            moves
        } else {
            ((cum[last + 1] * moves as f64).round() as usize).clamp(prev_end + 1, moves - (parts - 1 - j))
        };
        prev_end = end;
        out.push(Segment { text, end });
    }
    Some(out)
}

/// One guidance of a roll-out: the text the follower gets (every guidance so far, joined as
/// the pipeline joins them), where the current one begins, what it is (the whole
/// instruction, or a sub-guidance standing for a planner's), its goal and its move budget.
#[derive(Debug, Clone)]
pub struct Guidance {
    pub text: String,
    pub start: usize,
    pub kind: TextKind,
    pub goal: Option<NodeIx>,
    pub max_moves: usize,
}

/// The guidances of an episode: the whole instruction, or its segments concatenated.
pub fn guidances(
    g: &NavGraph,
    ep: &Episode,
    split: Option<&[Segment]>,
    max_moves: usize,
    guidance_moves: usize,
) -> Vec<Guidance> {
    let goal = ep.gt_path.last().and_then(|v| g.ix(v));
    match split {
        None => vec![Guidance {
            text: ep.instruction.clone(),
            start: 0,
            kind: TextKind::Instruction,
            goal,
            max_moves,
        }],
        Some(parts) => {
            let mut text = String::new();
            parts
                .iter()
                .map(|p| {
                    if !text.is_empty() {
                        text.push(' ');
                    }
                    let start = text.len();
                    text.push_str(&p.text);
                    Guidance {
                        text: text.clone(),
                        start,
                        kind: TextKind::Guidance,
                        goal: ep.gt_path.get(p.end).and_then(|v| g.ix(v)),
                        max_moves: guidance_moves,
                    }
                })
                .collect()
        }
    }
}

/// Walk one episode with `spec`'s features, one guidance after the other (the map kept);
/// each guidance's `goal` is needed for the teacher and labels.
#[allow(clippy::too_many_arguments)]
pub fn rollout(
    g: &NavGraph,
    world: &FollowerWorld,
    spec: &FeatureSpec,
    ep: &Episode,
    guidances: &[Guidance],
    driver: &mut Driver<'_>,
    record: bool,
    rng: &mut impl Rng,
) -> Result<Rollout, String> {
    let places = world
        .scan(&ep.scan)
        .ok_or_else(|| format!("no places for scan {}", ep.scan))?;
    let start = g
        .ix(&ep.start)
        .ok_or_else(|| format!("{}: start {} not in the graph", ep.instr_id, ep.start))?;
    let (mut cur, mut heading) = (start, ep.heading);
    let mut path = vec![start];
    let mut steps = Vec::new();
    let mut reached = Vec::new();
    for guidance in guidances {
        let ins = ParsedInstruction::parse_at(&guidance.text, guidance.start, guidance.kind);
        let (goal, max_moves) = (guidance.goal, guidance.max_moves);
        let (c, h) = walk_guidance(
            g, places, spec, &ins, goal, driver, max_moves, record, rng, cur, heading, &mut path, &mut steps,
        )?;
        (cur, heading) = (c, h);
        reached.push(goal == Some(cur));
    }
    Ok(Rollout { path, steps, reached })
}

/// One guidance of [`rollout`]: until a stop or `max_moves` moves; the position reached.
#[allow(clippy::too_many_arguments)]
fn walk_guidance(
    g: &NavGraph,
    places: &super::world::ScanPlaces,
    spec: &FeatureSpec,
    ins: &ParsedInstruction,
    goal: Option<NodeIx>,
    driver: &mut Driver<'_>,
    max_moves: usize,
    record: bool,
    rng: &mut impl Rng,
    mut cur: NodeIx,
    mut heading: f64,
    path: &mut Vec<NodeIx>,
    steps: &mut Vec<(StepRows, Option<usize>)>,
) -> Result<(NodeIx, f64), String> {
    for moves in 0..=max_moves {
        let state = StepState {
            graph: g,
            places,
            current: cur,
            heading,
            moves,
            visited: path,
        };
        let rows = spec.rows(ins, &state);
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
    Ok((cur, heading))
}

/// What [`write`] produced.
#[derive(Debug, Clone, serde::Serialize)]
pub struct DatasetSummary {
    pub episodes: usize,
    pub steps: usize,
    pub rows: usize,
    pub width: usize,
    pub skipped: usize,
    /// Episodes rolled out as split guidance.
    pub split: usize,
}

/// Options of [`write`].
pub struct DatasetOptions<'a> {
    /// One roll-out per instruction per value: e.g. `[0.0, 0.3]` walks each twice.
    pub noise: Vec<f64>,
    pub seed: u64,
    pub max_moves: usize,
    /// The share of instructions rolled out as split guidance ([`segments`], 2 or 3 parts
    /// at random) instead of whole.
    pub split_share: f64,
    /// The move budget of each sub-guidance (the pipeline's `follower.max_moves`).
    pub guidance_moves: usize,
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
        split: 0,
    };
    for (ei, ep) in episodes.iter().enumerate() {
        let Some(g) = graphs.get(&ep.scan) else {
            summary.skipped += 1;
            continue;
        };
        if ep.gt_path.last().and_then(|v| g.ix(v)).is_none() {
            summary.skipped += 1;
            continue;
        }
        let split = if rng.gen_bool(opts.split_share.clamp(0.0, 1.0)) {
            segments(&ep.instruction, ep.gt_path.len(), rng.gen_range(2..=3))
        } else {
            None
        };
        summary.split += split.is_some() as usize;
        let guidances = guidances(g, ep, split.as_deref(), opts.max_moves, opts.guidance_moves);
        for &noise in &opts.noise {
            let mut driver = match opts.policy.as_deref_mut() {
                Some(model) => Driver::Model { model, noise },
                None => Driver::Teacher { noise },
            };
            let r = rollout(g, world, spec, ep, &guidances, &mut driver, true, &mut rng)?;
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
        "split_share": opts.split_share,
        "guidance_moves": opts.guidance_moves,
    });
    std::fs::write(
        out.join("meta.json"),
        serde_json::to_vec_pretty(&meta).map_err(|e| e.to_string())?,
    )
    .map_err(|e| e.to_string())?;
    Ok(summary)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_instruction_is_cut_at_clause_boundaries_and_aligned_along_the_path() {
        let ins = "Walk out of the bedroom and turn left. Walk down the hallway past the stairs. \
                   Stop at the second door on the right.";
        let s = segments(ins, 7, 3).unwrap();
        let texts: Vec<&str> = s.iter().map(|x| x.text.as_str()).collect();
        assert_eq!(
            texts,
            [
                "Walk out of the bedroom and turn left.",
                "Walk down the hallway past the stairs.",
                "Stop at the second door on the right."
            ]
        );
        // 6 moves shared by words: strictly increasing, the last at the goal.
        let ends: Vec<usize> = s.iter().map(|x| x.end).collect();
        assert_eq!(ends, [2, 4, 6]);
        // Two parts; a clause boundary inside a sentence; a connective does not dangle.
        let s = segments("Go past the table and turn left, then stop", 4, 2).unwrap();
        assert_eq!(s[0].text, "Go past the table.");
        assert_eq!(s[1].text, "Turn left, then stop.");
        assert_eq!((s[0].end, s[1].end), (2, 3));
        // Too short to cut.
        assert_eq!(segments("Walk forward.", 6, 2), None);
        assert_eq!(segments("Turn left. Stop.", 2, 2), None);
        // Every part gets a move even when the words say otherwise.
        let s = segments("Go. Go. Walk all the way down the long hallway to the end.", 4, 3).unwrap();
        assert_eq!(s.iter().map(|x| x.end).collect::<Vec<_>>(), [1, 2, 3]);
    }
}
