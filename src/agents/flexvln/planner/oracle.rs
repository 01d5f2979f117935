//! The oracle planner (`planner.source = "oracle"`): an offline ceiling, no LLM.
//!
//! It plays the LLM planner's part with the ground truth: at each of its calls it takes the
//! rest of the route to the goal ([`route`]: the ground-truth path from the current viewpoint
//! on when the agent is on it, else the shortest path to the nearest goal viewpoint), and
//! writes the next at most `max_moves` moves of it as one guidance with the paper's own
//! action-description rule ("Guidance Execution": the directional phrase by heading change
//! and height difference, `{phrase} to {object}, facing toward {scene}`, the same text the
//! #2 history and the arbiter's options use, [`super::describe`]). A guidance that reaches
//! the goal ends with `stop`. At a goal viewpoint it answers `Finished!`. Its Direction is the
//! view the first move of the guidance lies in, so the guidance's first phrase is written for
//! the heading the agent has after facing that view.
//!
//! What the followers, their agreement (or the summed logits) and the locator make of ideal
//! guidance is then measured: the gap between this ceiling and the shortest-path baseline
//! is theirs alone. The episodes' results are labelled in `metrics.json` (`planner_source`).

use crate::agents::flexvln::describe::MoveText;
use crate::benchmark::Episode;
use crate::env::geometry::{self, Sector};
use crate::env::{NavGraph, NodeIx};

/// What `metrics.json` says about results made with the oracle planner.
pub const ORACLE_PLANNER_NOTE: &str = "oracle planner: each guidance written from the ground-truth path with the paper's action-description rule, no LLM (an offline ceiling, not a FlexVLN result)";

/// One call of the oracle planner.
#[derive(Debug, Clone, PartialEq)]
pub enum OraclePlan {
    /// The agent stands at a goal viewpoint.
    Finished,
    /// The next guidance.
    Step {
        direction: Sector,
        guidance: String,
        /// The viewpoints the guidance describes, the current one first.
        route: Vec<NodeIx>,
    },
}

/// Why the oracle cannot plan an episode (the split has no ground truth, or none is
/// reachable): an episode error, never a navigation outcome.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum OracleError {
    #[error("the oracle planner needs ground truth: episode {0} has no goal viewpoints (a test split?)")]
    NoGroundTruth(String),
    #[error("the oracle planner found no goal viewpoint of episode {0} reachable from {1}")]
    Unreachable(String, String),
}

/// The rest of the route from `cur` to the goal: the ground-truth path from `cur`'s last
/// occurrence in it on when `cur` lies on it (and the path ends at a goal), else the
/// shortest path to the nearest goal viewpoint (ties: the goal listed first).
pub fn route(graph: &NavGraph, ep: &Episode, cur: NodeIx) -> Result<Vec<NodeIx>, OracleError> {
    let goals: Vec<NodeIx> = ep.goal_viewpoints().iter().filter_map(|g| graph.ix(g)).collect();
    if goals.is_empty() {
        return Err(OracleError::NoGroundTruth(ep.instr_id.clone()));
    }
    let gt: Vec<NodeIx> = ep.gt_path.iter().filter_map(|v| graph.ix(v)).collect();
    let whole = gt.len() == ep.gt_path.len() && gt.last().is_some_and(|l| goals.contains(l));
    if whole {
        if let Some(i) = gt.iter().rposition(|&n| n == cur) {
            let rest = gt[i..].to_vec();
            if rest.windows(2).all(|w| graph.is_neighbour(w[0], w[1])) {
                return Ok(rest);
            }
        }
    }
    let mut best: Option<(NodeIx, f64)> = None;
    for &g in &goals {
        let d = graph.distance(cur, g);
        if d.is_finite() && best.is_none_or(|(_, b)| d < b) {
            best = Some((g, d));
        }
    }
    best.and_then(|(g, _)| graph.shortest_path(cur, g))
        .ok_or_else(|| OracleError::Unreachable(ep.instr_id.clone(), graph.id(cur).to_string()))
}

/// One call of the oracle planner for an agent at `cur` facing `heading`. `describe(from,
/// to, heading)` writes a move as the #2 trajectory description (the episode's describer,
/// so the objects drawn are the episode's seeded draws).
pub fn plan(
    graph: &NavGraph,
    ep: &Episode,
    cur: NodeIx,
    heading: f64,
    max_moves: usize,
    mut describe: impl FnMut(NodeIx, NodeIx, f64) -> MoveText,
) -> Result<OraclePlan, OracleError> {
    let goals: Vec<&str> = ep.goal_viewpoints();
    if goals.is_empty() {
        return Err(OracleError::NoGroundTruth(ep.instr_id.clone()));
    }
    if goals.contains(&graph.id(cur)) {
        return Ok(OraclePlan::Finished);
    }
    let mut full = route(graph, ep, cur)?;
    // The guidance says stop at the first goal viewpoint the route reaches.
    if let Some(k) = full.iter().position(|&n| goals.contains(&graph.id(n))) {
        full.truncate(k + 1);
    }
    let n = full.len().saturating_sub(1).min(max_moves.max(1));
    if n == 0 {
        return Ok(OraclePlan::Finished);
    }
    let chunk = full[..=n].to_vec();
    let direction = Sector::of(heading, graph.heading(chunk[0], chunk[1]));
    let mut facing = geometry::wrap_tau(heading + std::f64::consts::FRAC_PI_2 * (direction as u8) as f64);
    let mut clauses: Vec<String> = Vec::with_capacity(n + 1);
    for w in chunk.windows(2) {
        let m = describe(w[0], w[1], facing);
        clauses.push(m.text.trim_end_matches('.').to_string());
        facing = graph.heading(w[0], w[1]);
    }
    if chunk.len() == full.len() {
        clauses.push("Stop".into());
    }
    Ok(OraclePlan::Step {
        direction,
        guidance: format!("{}.", clauses.join(". ")),
        route: chunk,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::agents::flexvln::describe::{self, Surroundings};
    use crate::agents::flexvln::planner::reply::check_action_space;
    use crate::benchmark::{DatasetKind, Goal};
    use rand::SeedableRng;

    /// n0 … n7 two metres apart along +y (heading 0), each linked to the next; s beside n1.
    fn line() -> NavGraph {
        let mut recs = Vec::new();
        for i in 0..8 {
            let mut unob = vec![false; 9];
            if i > 0 {
                unob[i - 1] = true;
            }
            if i < 7 {
                unob[i + 1] = true;
            }
            unob[8] = i == 1;
            let y = 2.0 * i as f64;
            recs.push(serde_json::json!({"image_id": format!("n{i}"), "pose": [1,0,0,0.0, 0,1,0,y, 0,0,1,0.0, 0,0,0,1], "included": true, "unobstructed": unob, "height": 1.5}));
        }
        let mut unob = vec![false; 9];
        unob[1] = true;
        recs.push(serde_json::json!({"image_id": "s", "pose": [1,0,0,2.0, 0,1,0,2.0, 0,0,1,0.0, 0,0,0,1], "included": true, "unobstructed": unob, "height": 1.5}));
        NavGraph::from_json_bytes(
            "line",
            std::path::Path::new("line.json"),
            &serde_json::to_vec(&recs).unwrap(),
        )
        .unwrap()
    }

    fn episode(goal: Goal) -> Episode {
        Episode {
            dataset: DatasetKind::Reverie,
            split: "val_unseen".into(),
            instr_id: "e_0".into(),
            scan: "line".into(),
            start: "n0".into(),
            heading: 0.0,
            elevation: 0.0,
            instruction: "Find the lamp".into(),
            fine_instructions: Vec::new(),
            gt_path: (0..8).map(|i| format!("n{i}")).collect(),
            goal,
            reconstructed: false,
        }
    }

    fn goal() -> Goal {
        Goal::Object {
            obj_id: "1".into(),
            viewpoints: vec!["n7".into()],
        }
    }

    fn call(g: &NavGraph, ep: &Episode, at: &str, heading: f64) -> Result<OraclePlan, OracleError> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
        let objects = vec!["lamp".to_string()];
        plan(g, ep, g.ix(at).unwrap(), heading, 5, |f, t, h| {
            let at_to = Surroundings {
                objects: &objects,
                scene: None,
            };
            describe::describe(g, f, t, h, &at_to, &mut rng)
        })
    }

    fn step(p: OraclePlan) -> (Sector, String, Vec<String>, NavGraph) {
        let g = line();
        match p {
            OraclePlan::Step {
                direction,
                guidance,
                route,
            } => {
                let ids = route.iter().map(|&n| g.id(n).to_string()).collect();
                (direction, guidance, ids, g)
            }
            OraclePlan::Finished => panic!("expected a guidance, got Finished!"),
        }
    }

    #[test]
    fn a_guidance_describes_at_most_five_moves_of_the_ground_truth_path_in_the_action_space() {
        let g = line();
        let ep = episode(goal());
        let (direction, guidance, route, _) = step(call(&g, &ep, "n0", 0.0).unwrap());
        assert_eq!(direction, Sector::Front);
        assert_eq!(route, ["n0", "n1", "n2", "n3", "n4", "n5"]);
        assert_eq!(guidance.matches("Go forward to the lamp").count(), 5, "{guidance}");
        assert!(!guidance.contains("Stop"), "the goal is not reached yet: {guidance}");
        check_action_space(&guidance).unwrap();
        // The last guidance reaches the goal and says stop.
        let (_, guidance, route, _) = step(call(&g, &ep, "n5", 0.0).unwrap());
        assert_eq!(route, ["n5", "n6", "n7"]);
        assert!(guidance.ends_with(". Stop."), "{guidance}");
        check_action_space(&guidance).unwrap();
    }

    #[test]
    fn at_the_goal_the_oracle_answers_finished() {
        let g = line();
        assert_eq!(call(&g, &episode(goal()), "n7", 1.0).unwrap(), OraclePlan::Finished);
    }

    #[test]
    fn the_direction_is_the_view_of_the_first_move_and_the_phrase_is_written_after_facing_it() {
        let g = line();
        // Facing away from the path: the first move lies behind; after facing the back
        // view the agent goes forward.
        let (direction, guidance, _, _) = step(call(&g, &episode(goal()), "n0", std::f64::consts::PI).unwrap());
        assert_eq!(direction, Sector::Back);
        assert!(guidance.starts_with("Go forward to the lamp"), "{guidance}");
        // Facing left of it (heading −90°): the path is to the right.
        let (direction, _, _, _) = step(call(&g, &episode(goal()), "n0", -std::f64::consts::FRAC_PI_2).unwrap());
        assert_eq!(direction, Sector::Right);
    }

    #[test]
    fn off_the_ground_truth_path_the_oracle_takes_the_shortest_path_to_the_nearest_goal() {
        let g = line();
        let mut ep = episode(Goal::Object {
            obj_id: "1".into(),
            viewpoints: vec!["n7".into(), "n3".into()],
        });
        ep.gt_path = (0..8).map(|i| format!("n{i}")).collect();
        let (_, guidance, route, _) = step(call(&g, &ep, "s", 0.0).unwrap());
        assert_eq!(route, ["s", "n1", "n2", "n3"], "n3 is the nearer goal");
        assert!(guidance.ends_with("Stop."), "{guidance}");
    }

    #[test]
    fn an_episode_without_ground_truth_is_an_error_not_an_outcome() {
        let g = line();
        let e = call(&g, &episode(Goal::Hidden), "n0", 0.0).unwrap_err();
        assert_eq!(e, OracleError::NoGroundTruth("e_0".into()));
        assert!(e.to_string().contains("needs ground truth"), "{e}");
    }
}
