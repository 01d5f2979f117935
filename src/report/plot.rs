//! Per-episode trajectory plots: an inline SVG top-down view of the scan's navigation graph.
//!
//! World x goes right and world y up (Matterport3D's z is up, so dropping z is the view from
//! above). Only the storeys the episode touches are drawn (a multi-storey scan would
//! otherwise overlay unrelated floors). Drawn, bottom to top:
//!
//! - the graph: edges as thin grey lines, viewpoints as grey dots;
//! - the ground-truth path (thick green), the agent's path (blue, a dot per viewpoint);
//! - goal viewpoints (red rings), the start (a black square), the agent's end (a blue disc);
//! - the guidances, numbered in issue order (orange discs, grey when the verifier found
//!   them infeasible), at the viewpoint where the planner issued each: the start for the
//!   first, then wherever the moves of the previous ones left the agent;
//! - a scale bar.
//!
//! Every element carries a `class` (`edges`, `node`, `gt`, `agent`, `goal`, `start`, `end`,
//! `guidance`, `scale`) and hover text (`<title>`); the page's self-test finds them by class.

use std::collections::BTreeSet;
use std::fmt::Write;

use super::tables::escape_html;
use crate::agents::{EpisodeRecord, PlanRecord};
use crate::benchmark::Episode;
use crate::env::{NavGraph, NodeIx};

pub const GT_COLOUR: &str = "#2ca02c";
pub const AGENT_COLOUR: &str = "#1f5fd1";
pub const GOAL_COLOUR: &str = "#d62728";
pub const GUIDANCE_COLOUR: &str = "#ff7f0e";
pub const INFEASIBLE_COLOUR: &str = "#8c8c8c";

const MAX_W: f64 = 560.0;
const MAX_H: f64 = 440.0;
const PAD: f64 = 22.0;
/// The smallest extent drawn, so that a tiny graph is not blown up.
const MIN_EXTENT_M: f64 = 4.0;

/// Where each guidance of `plans` was issued: `(plan index, viewpoint)`. The first at
/// `start`; each later one where the moves of those before it ended. A move to a viewpoint
/// the graph does not know is skipped.
pub fn guidance_marks(graph: &NavGraph, start: NodeIx, plans: &[PlanRecord]) -> Vec<(usize, NodeIx)> {
    let mut at = start;
    let mut out = Vec::with_capacity(plans.len());
    for (i, p) in plans.iter().enumerate() {
        out.push((i, at));
        for m in &p.moves {
            if let Some(ix) = graph.ix(&m.to) {
                at = ix;
            }
        }
    }
    out
}

/// The plot's pixel frame: world (x, y) → SVG (px, py).
struct Frame {
    min_x: f64,
    max_y: f64,
    scale: f64,
    width: f64,
    height: f64,
}

impl Frame {
    fn fit(points: impl Iterator<Item = (f64, f64)>) -> Frame {
        let (mut min_x, mut max_x, mut min_y, mut max_y) =
            (f64::INFINITY, f64::NEG_INFINITY, f64::INFINITY, f64::NEG_INFINITY);
        for (x, y) in points {
            min_x = min_x.min(x);
            max_x = max_x.max(x);
            min_y = min_y.min(y);
            max_y = max_y.max(y);
        }
        if !min_x.is_finite() {
            (min_x, max_x, min_y, max_y) = (0.0, 0.0, 0.0, 0.0);
        }
        // Centre a graph smaller than the minimum extent.
        let grow = |lo: &mut f64, hi: &mut f64| {
            let d = MIN_EXTENT_M - (*hi - *lo);
            if d > 0.0 {
                *lo -= d / 2.0;
                *hi += d / 2.0;
            }
        };
        grow(&mut min_x, &mut max_x);
        grow(&mut min_y, &mut max_y);
        let scale = ((MAX_W - 2.0 * PAD) / (max_x - min_x)).min((MAX_H - 2.0 * PAD) / (max_y - min_y));
        Frame {
            min_x,
            max_y,
            scale,
            width: ((max_x - min_x) * scale + 2.0 * PAD).ceil(),
            height: ((max_y - min_y) * scale + 2.0 * PAD).ceil(),
        }
    }

    fn px(&self, g: &NavGraph, ix: NodeIx) -> (f64, f64) {
        let p = g.position(ix);
        (
            PAD + (p.x - self.min_x) * self.scale,
            PAD + (self.max_y - p.y) * self.scale,
        )
    }
}

fn points(frame: &Frame, g: &NavGraph, path: &[NodeIx]) -> String {
    path.iter()
        .map(|&ix| {
            let (x, y) = frame.px(g, ix);
            format!("{x:.1},{y:.1}")
        })
        .collect::<Vec<_>>()
        .join(" ")
}

fn resolve(g: &NavGraph, ids: impl IntoIterator<Item = impl AsRef<str>>) -> Vec<NodeIx> {
    let mut v: Vec<NodeIx> = ids.into_iter().filter_map(|id| g.ix(id.as_ref())).collect();
    v.dedup();
    v
}

/// The SVG of one episode (see the module docs); `id` is its element id.
pub fn trajectory_svg(graph: &NavGraph, episode: &Episode, record: &EpisodeRecord, id: &str) -> String {
    let agent = resolve(graph, record.trajectory.iter().map(|s| s.viewpoint.as_str()));
    let gt = resolve(graph, &episode.gt_path);
    let goals = resolve(graph, episode.goal_viewpoints());
    let start = graph.ix(&episode.start).or_else(|| agent.first().copied());
    let marks = start
        .map(|s| guidance_marks(graph, s, &record.plans))
        .unwrap_or_default();
    let floors: BTreeSet<u8> = agent
        .iter()
        .chain(&gt)
        .chain(&goals)
        .chain(start.iter())
        .map(|&ix| graph.floor(ix))
        .collect();
    let shown: Vec<NodeIx> = (0..graph.len() as NodeIx)
        .filter(|&ix| floors.contains(&graph.floor(ix)))
        .collect();
    let frame = Frame::fit(shown.iter().map(|&ix| {
        let p = graph.position(ix);
        (p.x, p.y)
    }));
    let (w, h) = (frame.width, frame.height);
    let floor_text = match floors.len() {
        0 | 1 => String::new(),
        _ => format!(
            ", storeys {} overlaid",
            floors.iter().map(u8::to_string).collect::<Vec<_>>().join(" and ")
        ),
    };
    let mut s = String::with_capacity(16 * 1024);
    let _ = write!(
        s,
        "<svg class=\"plot\" id=\"{id}\" xmlns=\"http://www.w3.org/2000/svg\" viewBox=\"0 0 {w} {h}\" width=\"{w}\" height=\"{h}\" font-family=\"sans-serif\" role=\"img\"><title>{}</title>",
        escape_html(&format!("{}: scan {}, top-down{floor_text}", episode.instr_id, episode.scan))
    );
    // The graph.
    let mut d = String::new();
    for &a in &shown {
        for &(b, _) in graph.neighbours(a) {
            if a < b && floors.contains(&graph.floor(b)) {
                let ((x1, y1), (x2, y2)) = (frame.px(graph, a), frame.px(graph, b));
                let _ = write!(d, "M{x1:.1} {y1:.1}L{x2:.1} {y2:.1}");
            }
        }
    }
    if !d.is_empty() {
        let _ = write!(
            s,
            "<path class=\"edges\" d=\"{d}\" stroke=\"#d4d4d4\" stroke-width=\"1\" fill=\"none\"/>"
        );
    }
    s.push_str("<g fill=\"#b3b3b3\">");
    for &ix in &shown {
        let (x, y) = frame.px(graph, ix);
        let _ = write!(s, "<circle class=\"node\" cx=\"{x:.1}\" cy=\"{y:.1}\" r=\"2.2\"/>");
    }
    s.push_str("</g>");
    // Paths.
    if !gt.is_empty() {
        let _ = write!(
            s,
            "<polyline class=\"gt\" points=\"{}\" fill=\"none\" stroke=\"{GT_COLOUR}\" stroke-width=\"8\" stroke-linecap=\"round\" stroke-linejoin=\"round\"><title>ground-truth path ({} viewpoints)</title></polyline>",
            points(&frame, graph, &gt),
            gt.len()
        );
    }
    let _ = write!(
        s,
        "<polyline class=\"agent\" points=\"{}\" fill=\"none\" stroke=\"{AGENT_COLOUR}\" stroke-width=\"3\" stroke-linecap=\"round\" stroke-linejoin=\"round\"><title>agent path ({} viewpoints)</title></polyline>",
        points(&frame, graph, &agent),
        agent.len()
    );
    let _ = write!(s, "<g fill=\"{AGENT_COLOUR}\">");
    for &ix in &agent {
        let (x, y) = frame.px(graph, ix);
        let _ = write!(s, "<circle class=\"visited\" cx=\"{x:.1}\" cy=\"{y:.1}\" r=\"3.2\"/>");
    }
    s.push_str("</g>");
    for &ix in &goals {
        let (x, y) = frame.px(graph, ix);
        let _ = write!(
            s,
            "<circle class=\"goal\" cx=\"{x:.1}\" cy=\"{y:.1}\" r=\"8\" fill=\"none\" stroke=\"{GOAL_COLOUR}\" stroke-width=\"2.5\"><title>goal viewpoint {}</title></circle>",
            escape_html(graph.id(ix))
        );
    }
    if let Some(st) = start {
        let (x, y) = frame.px(graph, st);
        let _ = write!(s, "<rect class=\"start\" x=\"{:.1}\" y=\"{:.1}\" width=\"12\" height=\"12\" fill=\"#fff\" stroke=\"#111\" stroke-width=\"2.5\"><title>start {}</title></rect>", x - 6.0, y - 6.0, escape_html(graph.id(st)));
    }
    if let Some(&end) = agent.last() {
        let (x, y) = frame.px(graph, end);
        let _ = write!(s, "<circle class=\"end\" cx=\"{x:.1}\" cy=\"{y:.1}\" r=\"5.5\" fill=\"{AGENT_COLOUR}\" stroke=\"#fff\" stroke-width=\"2\"><title>agent stopped at {}</title></circle>", escape_html(graph.id(end)));
    }
    // Guidances: numbered discs up and to the right of their viewpoint, side by side when
    // several were issued at the same one.
    let mut seen: Vec<(NodeIx, usize)> = Vec::new();
    for (i, at) in &marks {
        let k = match seen.iter_mut().find(|(n, _)| n == at) {
            Some((_, c)) => {
                *c += 1;
                *c - 1
            }
            None => {
                seen.push((*at, 1));
                0
            }
        };
        let plan = &record.plans[*i];
        let (x, y) = frame.px(graph, *at);
        let cx = (x + 10.0 + 17.0 * k as f64).clamp(9.0, w - 9.0);
        let cy = (y - 10.0).clamp(9.0, h - 9.0);
        let feasible = plan.feasible != Some(false);
        let colour = if feasible { GUIDANCE_COLOUR } else { INFEASIBLE_COLOUR };
        let verdict = match plan.feasible {
            Some(false) => format!(" (infeasible: {})", plan.verdict_reason.as_deref().unwrap_or("")),
            _ => String::new(),
        };
        let _ = write!(
            s,
            "<g class=\"guidance\"><line x1=\"{x:.1}\" y1=\"{y:.1}\" x2=\"{cx:.1}\" y2=\"{cy:.1}\" stroke=\"{colour}\" stroke-width=\"1.5\"/><circle cx=\"{cx:.1}\" cy=\"{cy:.1}\" r=\"8\" fill=\"{colour}\" stroke=\"#fff\" stroke-width=\"1.5\"/><text x=\"{cx:.1}\" y=\"{:.1}\" text-anchor=\"middle\" font-size=\"10\" font-weight=\"bold\" fill=\"#fff\">{}</text><title>{}</title></g>",
            cy + 3.5,
            i + 1,
            escape_html(&format!("{}. [{}] {}{verdict}", i + 1, plan.direction, plan.guidance))
        );
    }
    // Scale bar: the largest of 1, 2, 5, 10, 20 m under a third of the width.
    let bar_m = [20.0, 10.0, 5.0, 2.0, 1.0]
        .into_iter()
        .find(|m| m * frame.scale <= w / 3.0)
        .unwrap_or(1.0);
    let (bx, by) = (8.0, h - 7.0);
    let _ = write!(
        s,
        "<g class=\"scale\" stroke=\"#555\" stroke-width=\"1.5\"><path d=\"M{bx} {:.1}V{by:.1}H{:.1}V{:.1}\" fill=\"none\"/><text x=\"{:.1}\" y=\"{:.1}\" font-size=\"10\" fill=\"#555\" stroke=\"none\">{bar_m} m</text></g>",
        by - 4.0,
        bx + bar_m * frame.scale,
        by - 4.0,
        bx + bar_m * frame.scale + 4.0,
        by + 1.0
    );
    s.push_str("</svg>");
    s
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::agents::MoveRecord;
    use crate::benchmark::submission::Step;
    use crate::benchmark::{DatasetKind, Goal};

    /// a(0,0) - b(3,0) - c(3,4), d(3,5) one storey up from c, e(0,10) isolated.
    fn graph() -> NavGraph {
        let node = |id: &str, x: f64, y: f64, z: f64, unob: [bool; 5]| serde_json::json!({"image_id": id, "pose": [1,0,0,x, 0,1,0,y, 0,0,1,z, 0,0,0,1], "included": true, "unobstructed": unob, "height": 1.5});
        let recs = serde_json::json!([
            node("a", 0.0, 0.0, 0.0, [false, true, false, false, false]),
            node("b", 3.0, 0.0, 0.0, [true, false, true, false, false]),
            node("c", 3.0, 4.0, 0.0, [false, true, false, true, false]),
            node("d", 3.0, 5.0, 3.0, [false, false, true, false, false]),
            node("e", 0.0, 10.0, 0.0, [false; 5]),
        ]);
        NavGraph::from_json_bytes(
            "toy",
            std::path::Path::new("toy.json"),
            &serde_json::to_vec(&recs).unwrap(),
        )
        .unwrap()
    }

    fn plan(guidance: &str, feasible: bool, moves: &[&str]) -> PlanRecord {
        PlanRecord {
            thought: String::new(),
            direction: "front".into(),
            guidance: guidance.into(),
            feasible: Some(feasible),
            verdict_reason: (!feasible).then(|| "a wall".into()),
            moves: moves
                .iter()
                .map(|m| MoveRecord {
                    to: m.to_string(),
                    text: String::new(),
                    decided_by: "agreement".into(),
                })
                .collect(),
            stopped: true,
        }
    }

    fn episode() -> Episode {
        Episode {
            dataset: DatasetKind::Reverie,
            split: "toy".into(),
            instr_id: "1_7_0".into(),
            scan: "toy".into(),
            start: "a".into(),
            heading: 0.0,
            elevation: 0.0,
            instruction: "Find the sofa".into(),
            fine_instructions: Vec::new(),
            gt_path: vec!["a".into(), "b".into(), "c".into()],
            goal: Goal::Object {
                obj_id: "7".into(),
                viewpoints: vec!["c".into()],
            },
            reconstructed: false,
        }
    }

    fn record(plans: Vec<PlanRecord>, path: &[&str]) -> EpisodeRecord {
        let mut r = EpisodeRecord::new(&episode());
        r.trajectory = path
            .iter()
            .map(|v| Step {
                viewpoint: v.to_string(),
                heading: 0.0,
                elevation: 0.0,
            })
            .collect();
        r.plans = plans;
        r
    }

    #[test]
    fn guidances_are_placed_where_they_were_issued() {
        let g = graph();
        let plans = vec![
            plan("Go forward.", true, &["b"]),
            plan("Go upstairs.", false, &[]),
            plan("Turn left.", true, &["c", "unknown"]),
            plan("Stop.", true, &[]),
        ];
        let ix = |v: &str| g.ix(v).unwrap();
        assert_eq!(
            guidance_marks(&g, ix("a"), &plans),
            vec![(0, ix("a")), (1, ix("b")), (2, ix("b")), (3, ix("c"))]
        );
    }

    #[test]
    fn the_svg_draws_graph_paths_goals_and_numbered_guidances_in_frame() {
        let g = graph();
        let r = record(
            vec![
                plan("Go forward.", true, &["b"]),
                plan("Go through the door.", false, &[]),
                plan("Turn left.", true, &["c"]),
            ],
            &["a", "b", "c"],
        );
        let svg = trajectory_svg(&g, &episode(), &r, "p1");
        // d is a storey up and e is on the same storey as the episode: d is left out.
        assert_eq!(svg.matches("class=\"node\"").count(), 4, "{svg}");
        assert_eq!(svg.matches("class=\"visited\"").count(), 3);
        assert_eq!(svg.matches("class=\"goal\"").count(), 1);
        assert_eq!(svg.matches("class=\"guidance\"").count(), 3);
        assert!(
            svg.contains(&format!("fill=\"{INFEASIBLE_COLOUR}\"")),
            "the infeasible guidance is grey"
        );
        assert!(svg.contains("<title>2. [front] Go through the door. (infeasible: a wall)</title>"));
        // World y up becomes SVG y down: a (y = 0) is below c (y = 4) and e (y = 10) on top.
        let viewbox: Vec<f64> = svg
            .split("viewBox=\"")
            .nth(1)
            .unwrap()
            .split('"')
            .next()
            .unwrap()
            .split(' ')
            .map(|v| v.parse().unwrap())
            .collect();
        let agent = svg
            .split("class=\"agent\" points=\"")
            .nth(1)
            .unwrap()
            .split('"')
            .next()
            .unwrap();
        let pts: Vec<(f64, f64)> = agent
            .split(' ')
            .map(|p| {
                let (x, y) = p.split_once(',').unwrap();
                (x.parse().unwrap(), y.parse().unwrap())
            })
            .collect();
        assert_eq!(pts.len(), 3);
        assert!(
            pts[0].0 < pts[1].0 && (pts[0].1 - pts[1].1).abs() < 0.01,
            "a is left of b at the same height: {pts:?}"
        );
        assert!(pts[2].1 < pts[1].1, "c is above b: {pts:?}");
        for (x, y) in pts {
            assert!(
                x > 0.0 && x < viewbox[2] && y > 0.0 && y < viewbox[3],
                "in frame: {x},{y} vs {viewbox:?}"
            );
        }
        // The same metres per pixel both ways: 10 m tall (a to e), 3 m wide grown to 4 m.
        assert!((viewbox[3] - 2.0 * PAD) / (viewbox[2] - 2.0 * PAD) > 2.4, "{viewbox:?}");
    }

    #[test]
    fn a_multi_storey_episode_overlays_its_storeys_and_text_is_escaped() {
        let g = graph();
        let mut ep = episode();
        ep.gt_path = vec!["a".into(), "b".into(), "c".into(), "d".into()];
        ep.instr_id = "<x>".into();
        let r = record(Vec::new(), &["a"]);
        let svg = trajectory_svg(&g, &ep, &r, "p2");
        assert_eq!(svg.matches("class=\"node\"").count(), 5);
        assert!(svg.contains("storeys 0 and 1 overlaid"));
        assert!(svg.contains("&lt;x&gt;") && !svg.contains("<x>"));
        assert_eq!(svg.matches("class=\"guidance\"").count(), 0);
    }
}
