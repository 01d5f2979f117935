//! Step 1, `precomputed` source: observations a user produced offline (e.g. with an MLLM over
//! the real MP3D images), read from a JSON-lines file, one record per viewpoint and heading
//! bucket:
//!
//! ```text
//! {"scan": "...", "viewpoint": "...", "heading_deg": 0,     // 0, 90, 180 or 270: where Front faces
//!  "current_position": "a kitchen",                          // optional
//!  "views": [{"sector": "front", "scene": "...", "objects": ["sink", "oven"]},
//!            {"sector": "right", ...}, {"sector": "back", ...}, {"sector": "left", ...}]}
//! ```
//!
//! An agent heading is rounded to the nearest bucket. A missing record is an error naming the
//! scan, viewpoint and bucket: an episode never runs on an observation it does not have.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use super::annotations::{floor_height, Observation, View};
use crate::benchmark::record::{read_records, DatasetError, Record};
use crate::env::geometry::{self, Sector};
use crate::env::{NavGraph, NodeIx};

#[derive(Debug, Clone)]
struct Entry {
    current_position: Option<String>,
    views: Vec<View>,
}

/// Observations by (scan, viewpoint, heading bucket in degrees).
#[derive(Debug, Default)]
pub struct PrecomputedObservations {
    path: PathBuf,
    entries: HashMap<(String, String, u16), Entry>,
}

/// The bucket (0, 90, 180, 270) nearest to a heading.
pub fn bucket(heading: f64) -> u16 {
    ((geometry::wrap_tau(heading).to_degrees() / 90.0).round() as u16 % 4) * 90
}

impl PrecomputedObservations {
    pub fn load(path: &Path) -> Result<PrecomputedObservations, DatasetError> {
        let items = read_records(path, true)?;
        let mut entries = HashMap::with_capacity(items.len());
        for (index, item) in items.iter().enumerate() {
            let r = Record::new(path, index, item)?;
            let scan = r.str("scan")?.to_string();
            let vp = r.str("viewpoint")?.to_string();
            let h = r.f64("heading_deg")?;
            if ![0.0, 90.0, 180.0, 270.0].contains(&h) {
                return Err(r.err("heading_deg", "one of 0, 90, 180, 270", r.get("heading_deg")));
            }
            let current_position = match r.get("current_position") {
                None => None,
                Some(_) => Some(r.str("current_position")?.to_string()),
            };
            let list = r.list("views")?;
            let mut views: Vec<Option<View>> = vec![None; 4];
            for (i, v) in list.iter().enumerate() {
                let name = format!("views[{i}]");
                let vr = r.nested_value(&name, v)?;
                let sector = match vr.str("sector")? {
                    "front" => Sector::Front,
                    "right" => Sector::Right,
                    "back" => Sector::Back,
                    "left" => Sector::Left,
                    _ => return Err(vr.err("sector", "front, right, back or left", vr.get("sector"))),
                };
                let scene = match vr.get("scene") {
                    None => None,
                    Some(_) => Some(vr.str("scene")?.to_string()),
                };
                let objects = if vr.has("objects") {
                    vr.str_list("objects", false)?
                } else {
                    Vec::new()
                };
                if views[sector as usize]
                    .replace(View { sector, scene, objects })
                    .is_some()
                {
                    return Err(vr.err("sector", "each of the four sectors once", vr.get("sector")));
                }
            }
            let views: Option<Vec<View>> = views.into_iter().collect();
            let views =
                views.ok_or_else(|| r.err("views", "four views: front, right, back and left", r.get("views")))?;
            if entries
                .insert(
                    (scan.clone(), vp.clone(), h as u16),
                    Entry {
                        current_position,
                        views,
                    },
                )
                .is_some()
            {
                return Err(DatasetError::invalid(
                    path,
                    format!("record {index}: ({scan}, {vp}, {h}) appears twice"),
                ));
            }
        }
        Ok(PrecomputedObservations {
            path: path.to_path_buf(),
            entries,
        })
    }

    pub fn len(&self) -> usize {
        self.entries.len()
    }

    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }

    /// The observation at `ix` for an agent facing `heading`.
    pub fn get(&self, graph: &NavGraph, ix: NodeIx, heading: f64) -> Result<Observation, String> {
        let b = bucket(heading);
        let vp = graph.id(ix);
        let e = self
            .entries
            .get(&(graph.scan().to_string(), vp.to_string(), b))
            .ok_or_else(|| {
                format!(
                    "{}: no precomputed observation for scan {} viewpoint {vp} heading {b}",
                    self.path.display(),
                    graph.scan()
                )
            })?;
        Ok(Observation {
            viewpoint: vp.to_string(),
            height_m: floor_height(graph, ix),
            current_position: e.current_position.clone(),
            views: e.views.clone(),
        })
    }
}
