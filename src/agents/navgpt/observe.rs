//! What NavGPT is shown of a viewpoint: the perception's four views (the same
//! [`Observation`] FlexVLN's planner reads: scene phrase, objects within 3 m, current
//! position), laid out as NavGPT lays out its directions, each with the navigable
//! viewpoints that lie in it, their relative heading and distance:
//!
//! ```text
//! Viewpoint 'c2f…'. Height off ground is 0.0 meters. A hallway.
//! Front (left 45 to right 45): a kitchen. Objects in 3m: sofa, lamp. Navigable viewpoints: 'a1…' (right 12 degrees, 2.3 m), 'b7…' (left 30 degrees, 4.1 m, upstairs).
//! Right (right 45 to right 135): Objects in 3m: none. Navigable viewpoints: none.
//! ...
//! ```
//!
//! NavGPT itself shows eight 45° directions with BLIP-2 captions summarised per heading and
//! Faster R-CNN objects with their own heading and distance; here the directions are the
//! perception's four 90° views, and an object is only known to be within 3 m (the
//! annotations give no distance). docs/paper-fidelity.md lists both differences.

use serde::Serialize;

use crate::agents::flexvln::perception::annotations::capitalise;
use crate::agents::flexvln::perception::Observation;
use crate::env::geometry::{self, Sector};
use crate::env::{describe_move, MoveDirection, NavGraph, NodeIx};

/// One navigable viewpoint from the current one.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Candidate {
    pub id: String,
    #[serde(skip)]
    pub ix: NodeIx,
    /// Relative heading in degrees, positive to the right, in (-180, 180].
    pub turn_deg: f64,
    pub distance_m: f64,
    #[serde(skip)]
    pub sector: Sector,
    /// `upstairs` / `downstairs` when the move changes floor (the paper's rule).
    pub stairs: Option<&'static str>,
}

/// The navigable viewpoints of `ix` for an agent facing `heading`, nearest turn first.
pub fn candidates(graph: &NavGraph, ix: NodeIx, heading: f64) -> Vec<Candidate> {
    let mut out: Vec<Candidate> = graph
        .neighbours(ix)
        .iter()
        .map(|&(n, d)| {
            let target = graph.heading(ix, n);
            let turn = geometry::relative_heading(heading, target);
            let stairs = match describe_move(turn, graph.height_change(ix, n)) {
                MoveDirection::GoUpstairs => Some("upstairs"),
                MoveDirection::GoDownstairs => Some("downstairs"),
                _ => None,
            };
            Candidate {
                id: graph.id(n).to_string(),
                ix: n,
                turn_deg: turn.to_degrees(),
                distance_m: d,
                sector: Sector::of(heading, target),
                stairs,
            }
        })
        .collect();
    // A stable order: by turn magnitude, then id (never by hash order).
    out.sort_by(|a, b| {
        a.turn_deg
            .abs()
            .total_cmp(&b.turn_deg.abs())
            .then_with(|| a.id.cmp(&b.id))
    });
    out
}

/// `right 12` / `left 30` / `ahead` for a relative heading in degrees.
pub fn angle(deg: f64) -> String {
    let r = deg.round();
    if r == 0.0 {
        "ahead".into()
    } else if r > 0.0 {
        format!("right {r:.0} degrees")
    } else {
        format!("left {:.0} degrees", -r)
    }
}

fn range(sector: Sector) -> &'static str {
    match sector {
        Sector::Front => "left 45 to right 45",
        Sector::Right => "right 45 to right 135",
        Sector::Back => "right 135 to left 135",
        Sector::Left => "left 135 to left 45",
    }
}

/// One candidate as NavGPT lists it: `'id' (right 12 degrees, 2.3 m)`.
pub fn candidate_text(c: &Candidate) -> String {
    let stairs = c.stairs.map(|s| format!(", {s}")).unwrap_or_default();
    format!("'{}' ({}, {:.1} m{stairs})", c.id, angle(c.turn_deg), c.distance_m)
}

/// The observation text of the current viewpoint (see the module docs).
pub fn text(obs: &Observation, candidates: &[Candidate]) -> String {
    layout(obs, Some(candidates))
}

/// The same without the navigable viewpoints (what the history summariser reads: the
/// scene, not the ids).
pub fn scene_text(obs: &Observation) -> String {
    layout(obs, None)
}

fn layout(obs: &Observation, candidates: Option<&[Candidate]>) -> String {
    let mut s = format!(
        "Viewpoint '{}'. Height off ground is {:.1} meters.",
        obs.viewpoint, obs.height_m
    );
    if let Some(p) = &obs.current_position {
        s.push(' ');
        s.push_str(&capitalise(p.trim().trim_end_matches('.')));
        s.push('.');
    }
    for sector in Sector::ALL {
        let view = obs.views.iter().find(|v| v.sector == sector);
        s.push('\n');
        s.push_str(&capitalise(sector.name()));
        s.push_str(&format!(" ({}): ", range(sector)));
        if let Some(scene) = view.and_then(|v| v.scene.as_deref()).filter(|t| !t.trim().is_empty()) {
            s.push_str(scene.trim().trim_end_matches('.'));
            s.push_str(". ");
        }
        let objects = view.map(|v| v.objects.join(", ")).filter(|o| !o.is_empty());
        s.push_str(&format!("Objects in 3m: {}.", objects.as_deref().unwrap_or("none")));
        let Some(candidates) = candidates else {
            continue;
        };
        let here: Vec<String> = candidates
            .iter()
            .filter(|c| c.sector == sector)
            .map(candidate_text)
            .collect();
        if here.is_empty() {
            s.push_str(" Navigable viewpoints: none.");
        } else {
            s.push_str(&format!(" Navigable viewpoints: {}.", here.join(", ")));
        }
    }
    s
}

/// The move to `c`, as the history records it.
pub fn action_text(c: &Candidate) -> String {
    let turn = match angle(c.turn_deg).as_str() {
        "ahead" => "Kept the heading".to_string(),
        a => format!("Turned {a}"),
    };
    let stairs = c.stairs.map(|s| format!(" ({s})")).unwrap_or_default();
    format!(
        "{turn} and moved {:.1} m to viewpoint '{}'{stairs}.",
        c.distance_m, c.id
    )
}

/// What the scratchpad shows of the start once the agent has moved (NavGPT's first history
/// entry): where it started and, when perception knows it, what kind of place that is.
pub fn start_text(obs: &Observation) -> String {
    let mut s = format!(
        "Navigation started at viewpoint '{}'; no action taken yet.",
        obs.viewpoint
    );
    if let Some(p) = obs.current_position.as_deref().filter(|p| !p.trim().is_empty()) {
        s.push_str(&format!(" It is {}.", p.trim().trim_end_matches('.')));
    }
    s
}
