//! Moves as text.
//!
//! - Trajectory description #2 (FlexVLN's default, also the arbiter's options):
//!   `{directional phrase} to {object}, facing toward {scene}`; the phrase follows the paper's
//!   rule ([`crate::env::describe_move`]); `go upstairs` / `go downstairs` moves are written
//!   without object and scene, as in the paper. The object is one annotated within 3 m of the
//!   next viewpoint, chosen by a seeded draw (the paper picks at random); the scene is the next
//!   viewpoint's scene facing the way the move arrives ([`super::perception::scenes`], from the
//!   house regions), or with `perception.scenes = "none"` the objects there (`the area with the
//!   X and the Y`). Either is a function of the scan, the move and the episode's seed: never
//!   of what other episodes of the run perceived.
//! - Trajectory description #1: `Turn {angle} degrees. Move {distance} meters.`

use rand::Rng;
use serde::Serialize;

use crate::env::{describe_move, geometry, MoveDirection, NavGraph, NodeIx};

/// One possible move from the current viewpoint, described.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct MoveText {
    pub to: String,
    #[serde(skip)]
    pub direction: MoveDirection,
    /// Relative turn in degrees, positive to the right.
    pub turn_deg: f64,
    pub distance_m: f64,
    /// Trajectory description #2.
    pub text: String,
}

/// What the describer knows about a viewpoint: its annotated objects and, with scenes, its
/// scene facing the way the move arrives.
pub struct Surroundings<'a> {
    pub objects: &'a [String],
    pub scene: Option<&'a str>,
}

/// Describe the move `from → to` for an agent facing `heading`.
pub fn describe(
    graph: &NavGraph,
    from: NodeIx,
    to: NodeIx,
    heading: f64,
    at_to: &Surroundings<'_>,
    rng: &mut impl Rng,
) -> MoveText {
    let target = graph.heading(from, to);
    let turn = geometry::relative_heading(heading, target);
    let direction = describe_move(turn, graph.height_change(from, to));
    let text = match direction {
        MoveDirection::GoUpstairs | MoveDirection::GoDownstairs => direction.phrase().to_string(),
        _ => {
            let object = if at_to.objects.is_empty() {
                "the next spot".to_string()
            } else {
                format!("the {}", at_to.objects[rng.gen_range(0..at_to.objects.len())])
            };
            let scene = match at_to.scene {
                Some(p) => p.to_string(),
                None if at_to.objects.len() > 1 => format!(
                    "the area with the {}",
                    at_to
                        .objects
                        .iter()
                        .take(2)
                        .cloned()
                        .collect::<Vec<_>>()
                        .join(" and the ")
                ),
                None => "the open area".to_string(),
            };
            direction.action_text(&object, &scene)
        }
    };
    MoveText {
        to: graph.id(to).to_string(),
        direction,
        turn_deg: turn.to_degrees(),
        distance_m: graph.distance(from, to),
        text: super::perception::annotations::capitalise(&text),
    }
}

/// Trajectory description #1 of a move.
pub fn symbolic(m: &MoveText) -> String {
    format!("Turn {:.0} degrees. Move {:.1} meters.", m.turn_deg, m.distance_m)
}

/// Option letters of a multiple-choice question.
pub fn letter(i: usize) -> char {
    (b'A' + (i % 26) as u8) as char
}

/// The arbiter's option of stopping at `here`.
pub fn stop_here(graph: &NavGraph, here: NodeIx) -> MoveText {
    MoveText {
        to: graph.id(here).to_string(),
        direction: MoveDirection::GoForward,
        turn_deg: 0.0,
        distance_m: 0.0,
        text: "Stop here".into(),
    }
}
