//! Scene descriptions from the house regions (`perception.scenes = "regions"`, the default):
//! the `{Scene description}` of each view and the `facing toward {scene}` of the move
//! descriptions, from data that exists offline.
//!
//! The paper's MLLM describes each view's scene from its image. Offline there are no images,
//! but CVDN's `house_region_to_panorama.json` groups every scan's viewpoints into house regions
//! (unlabelled ids, all 90 scans), and REVERIE's `BBoxes.json` names the objects within 3 m
//! of each viewpoint. A region's *room* is named by a fixed rule over the objects annotated
//! at its viewpoints ([`room_of`]: the first of bathroom, bedroom, kitchen, stairs, dining
//! room, office, living room whose defining objects occur; else a hallway). A viewpoint no
//! region covers is its own region.
//!
//! A view's scene is the room the agent stands in, and the room ahead when the nearest
//! navigable viewpoint in that view lies in another region: `a hallway, a bedroom ahead`. The
//! phrase depends on the scan, the viewpoint and the heading only: never on which episodes
//! ran before (so the same episode always sends the same prompts).
//!
//! These are ground-truth annotations (regions and objects), like the objects themselves:
//! results made with them say so in `metrics.json` (`perception_scenes`). The rule agrees
//! with Matterport's per-panorama room labels on 61 % of the 7,482 labelled panoramas of 75
//! scans (the most frequent label alone: 21 %); see docs/paper-fidelity.md.

use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::sync::Arc;

use crate::agents::flexvln::followers::world::RegionIndex;
use crate::benchmark::objects::ObjectIndex;
use crate::env::geometry::Sector;
use crate::env::{NavGraph, NodeIx};

/// `perception.scenes`: where the scene descriptions come from.
#[derive(Debug, Clone, Copy, Deserialize, Serialize, PartialEq, Eq, Default)]
#[serde(rename_all = "lowercase")]
pub enum SceneSource {
    /// The house regions and their objects (ground truth; the default).
    #[default]
    Regions,
    /// No scene text in the `annotations` views; `facing toward` names the objects at the
    /// next viewpoint (`the area with the X and the Y`): the setting of the rows measured
    /// before scenes existed.
    None,
}

/// The rooms of the rule, in priority order, with the object names that define each.
const ROOMS: [(&str, &[&str]); 7] = [
    (
        "a bathroom",
        &[
            "toilet",
            "bathtub",
            "shower",
            "washbasin",
            "bath cabinet",
            "bathroom cabinet",
            "toilet paper",
            "shower curtain",
            "shower head",
        ],
    ),
    ("a bedroom", &["bed", "nightstand", "headboard", "bed frame"]),
    (
        "a kitchen",
        &[
            "oven",
            "stove",
            "kitchen cabinet",
            "kitchen counter",
            "kitchen island",
            "kitchen countertop object",
            "refrigerator",
            "fridge",
            "microwave",
            "dishwasher",
        ],
    ),
    (
        "a staircase",
        &["stair", "stairs", "staircase", "banister", "stair railing"],
    ),
    ("a dining room", &["dining table", "dining chair"]),
    (
        "an office",
        &[
            "office chair",
            "desk",
            "desk chair",
            "monitor",
            "keyboard",
            "printer",
            "computer",
        ],
    ),
    (
        "a living room",
        &[
            "sofa",
            "couch",
            "sofa chair",
            "armchair",
            "coffee table",
            "fireplace",
            "tv",
        ],
    ),
];

/// The room a region holding objects named `names` is: the first room of the rule whose
/// defining objects occur, else `a hallway` (the most frequent room without them).
pub fn room_of<'a>(names: impl IntoIterator<Item = &'a str>) -> &'static str {
    let names: Vec<&str> = names.into_iter().collect();
    ROOMS
        .iter()
        .find(|(_, defining)| names.iter().any(|n| defining.contains(n)))
        .map(|(room, _)| *room)
        .unwrap_or("a hallway")
}

/// Every viewpoint's region and room, per scan.
#[derive(Debug, Default)]
pub struct Scenes {
    scans: HashMap<String, ScanScenes>,
}

#[derive(Debug, Default)]
struct ScanScenes {
    /// Per node: its region (a viewpoint no region covers is a region of its own).
    region: Vec<Region>,
    room: Vec<&'static str>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
enum Region {
    House(u32),
    Alone(NodeIx),
}

impl Scenes {
    /// Name the room of every region of every graph.
    pub fn build(graphs: &HashMap<String, Arc<NavGraph>>, objects: &ObjectIndex, regions: &RegionIndex) -> Scenes {
        let mut scans = HashMap::new();
        for (scan, g) in graphs {
            let region: Vec<Region> = (0..g.len() as NodeIx)
                .map(|ix| match regions.region(scan, g.id(ix)) {
                    Some(r) => Region::House(r),
                    None => Region::Alone(ix),
                })
                .collect();
            let mut names: HashMap<Region, Vec<&str>> = HashMap::new();
            for ix in 0..g.len() as NodeIx {
                let list = names.entry(region[ix as usize]).or_default();
                for o in objects.objects_at(scan, g.id(ix)) {
                    if !o.visible_pos.is_empty() {
                        list.push(o.name.as_str());
                    }
                }
            }
            let room = region
                .iter()
                .map(|r| room_of(names.get(r).map(Vec::as_slice).unwrap_or(&[]).iter().copied()))
                .collect();
            scans.insert(scan.clone(), ScanScenes { region, room });
        }
        Scenes { scans }
    }

    /// The room `ix` of `graph` lies in (`a hallway` for a scan it does not know).
    pub fn room(&self, graph: &NavGraph, ix: NodeIx) -> &'static str {
        self.scans
            .get(graph.scan())
            .and_then(|s| s.room.get(ix as usize))
            .copied()
            .unwrap_or("a hallway")
    }

    /// The scene of the view towards `sector` at `ix` for an agent facing `heading`: the room
    /// here, and the room ahead when the nearest navigable viewpoint in that view lies in
    /// another region (`a hallway, a bedroom ahead`).
    pub fn view(&self, graph: &NavGraph, ix: NodeIx, heading: f64, sector: Sector) -> String {
        let here = self.room(graph, ix);
        let Some(s) = self.scans.get(graph.scan()) else {
            return here.to_string();
        };
        // Nearest first; equal distances by node index, so the phrase is a function of the
        // graph alone.
        let ahead = graph
            .neighbours(ix)
            .iter()
            .map(|&(n, _)| n)
            .filter(|&n| Sector::of(heading, graph.heading(ix, n)) == sector)
            .min_by(|&a, &b| graph.distance(ix, a).total_cmp(&graph.distance(ix, b)).then(a.cmp(&b)));
        match ahead {
            Some(n) if s.region.get(n as usize) != s.region.get(ix as usize) => {
                let there = self.room(graph, n);
                if there == here {
                    format!(
                        "{here}, another {} ahead",
                        &there[there.find(' ').map_or(0, |i| i + 1)..]
                    )
                } else {
                    format!("{here}, {there} ahead")
                }
            }
            _ => here.to_string(),
        }
    }
}
