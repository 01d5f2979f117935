//! Step 1, `annotations` source: the paper's observation text from REVERIE's object
//! annotations.
//!
//! `Height off ground is {h} meters. {Current position}. {Orientation}: {Scene description}.
//! Objects in 3m: {objects}.` for the four views Front, Right, Back, Left (90° sectors around
//! the agent's heading). The annotated objects of a viewpoint are those within 3 m; each
//! object goes to the sector where most of its visible view indices fall (level and tilted
//! views alike; ties go to Front, Right, Back, Left in that order). The height is the floor's
//! height above the scan's lowest floor, so it tells which storey the agent is on.
//!
//! These are ground-truth annotations: an oracle detector, stronger than the paper's
//! Faster R-CNN. Results made with this source must say so.

use serde::Serialize;

use crate::benchmark::objects::ObjectAnnotation;
use crate::env::geometry::Sector;
use crate::env::{NavGraph, NodeIx};

/// What the agent perceives in one of the four directions.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct View {
    pub sector: Sector,
    /// A scene description, when the perception source has one (images, precomputed).
    pub scene: Option<String>,
    pub objects: Vec<String>,
}

/// Step 1's output for one (viewpoint, heading).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Observation {
    pub viewpoint: String,
    /// Floor height above the scan's lowest floor, metres, one decimal.
    pub height_m: f64,
    pub current_position: Option<String>,
    /// Front, right, back, left.
    pub views: Vec<View>,
}

/// Floor height of `ix` above the lowest floor of the scan.
pub fn floor_height(graph: &NavGraph, ix: NodeIx) -> f64 {
    let floor = |i: NodeIx| graph.position(i).z - graph.height_above_floor(i);
    let lowest = (0..graph.len() as NodeIx).map(floor).fold(f64::INFINITY, f64::min);
    let h = floor(ix) - lowest;
    (h * 10.0).round() / 10.0
}

/// The sector in which most of an object's visible views fall, for an agent facing `heading`.
pub fn dominant_sector(heading: f64, visible_pos: &[u8]) -> Option<Sector> {
    let mut counts = [0usize; 4];
    for &ix in visible_pos {
        counts[Sector::of_view(heading, ix) as usize] += 1;
    }
    let best = *counts.iter().max()?;
    (best > 0).then(|| Sector::ALL[counts.iter().position(|&c| c == best).unwrap_or(0)])
}

/// Build the observation of `ix` for an agent facing `heading` from annotated `objects`.
pub fn from_annotations(
    graph: &NavGraph,
    ix: NodeIx,
    heading: f64,
    objects: &[ObjectAnnotation],
    current_position: Option<String>,
) -> Observation {
    let mut views: Vec<View> = Sector::ALL
        .iter()
        .map(|&sector| View {
            sector,
            scene: None,
            objects: Vec::new(),
        })
        .collect();
    for o in objects {
        if let Some(s) = dominant_sector(heading, &o.visible_pos) {
            let list = &mut views[s as usize].objects;
            if !list.contains(&o.name) {
                list.push(o.name.clone());
            }
        }
    }
    Observation {
        viewpoint: graph.id(ix).to_string(),
        height_m: floor_height(graph, ix),
        current_position,
        views,
    }
}

/// `s` with its first letter in upper case.
pub(crate) fn capitalise(s: &str) -> String {
    let mut c = s.chars();
    match c.next() {
        Some(f) => f.to_uppercase().collect::<String>() + c.as_str(),
        None => String::new(),
    }
}

impl View {
    /// `{Orientation}: {Scene description}. Objects in 3m: {objects}.`
    pub fn text(&self) -> String {
        let objects = if self.objects.is_empty() {
            "none".to_string()
        } else {
            self.objects.join(", ")
        };
        match &self.scene {
            Some(scene) => format!(
                "{}: {}. Objects in 3m: {objects}.",
                capitalise(self.sector.name()),
                scene.trim_end_matches('.')
            ),
            None => format!("{}: Objects in 3m: {objects}.", capitalise(self.sector.name())),
        }
    }
}

impl Observation {
    /// The paper's observation text.
    pub fn text(&self) -> String {
        let mut s = format!("Height off ground is {:.1} meters.", self.height_m);
        if let Some(p) = &self.current_position {
            s.push(' ');
            s.push_str(&capitalise(p.trim_end_matches('.')));
            s.push('.');
        }
        for v in &self.views {
            s.push(' ');
            s.push_str(&v.text());
        }
        s
    }

    /// The text of one direction (what the verifier sees in text mode).
    pub fn view_text(&self, sector: Sector) -> String {
        self.views
            .iter()
            .find(|v| v.sector == sector)
            .map(View::text)
            .unwrap_or_default()
    }

    /// The four views' objects, one line each (the position-inference prompt's input).
    pub fn views_for_position(&self) -> String {
        self.views.iter().map(View::text).collect::<Vec<_>>().join("\n")
    }
}
