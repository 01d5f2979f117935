//! REVERIE's object annotations: `reverie/BBoxes.json`.
//!
//! The file maps `"<scan>_<viewpoint>"` to the objects annotated there,
//! `{objId: {name, visible_pos: [view index 0–35], bbox2d: [[x, y, w, h], ...]}}`. The
//! annotated objects of a viewpoint are those within 3 m; an object counts as *visible* at a
//! viewpoint when its `visible_pos` is non-empty (the official evaluator's rule).

use serde::Deserialize;
use std::collections::HashMap;
use std::path::Path;

use super::record::DatasetError;

/// One object annotated at one viewpoint.
#[derive(Debug, Clone, PartialEq)]
pub struct ObjectAnnotation {
    pub obj_id: String,
    /// The annotation's name with `#` turned into spaces (`bath#cabinet` → `bath cabinet`).
    pub name: String,
    /// Discrete view indices (0–35) the object is visible in.
    pub visible_pos: Vec<u8>,
}

#[derive(Deserialize)]
struct RawObject {
    name: String,
    visible_pos: Vec<i64>,
    /// `[x, y, w, h]` in each view of `visible_pos`, in its order.
    #[serde(default)]
    bbox2d: Vec<Vec<f64>>,
}

/// Objects by viewpoint and viewpoints by object, for every scan.
#[derive(Debug, Default)]
pub struct ObjectIndex {
    by_viewpoint: HashMap<String, Vec<ObjectAnnotation>>,
    /// `"<scan>_<objId>"` → viewpoints where it is visible (file order).
    viewpoints_of: HashMap<String, Vec<String>>,
    /// `("<scan>_<viewpoint>", objId)` → the direction of its box's centre there
    /// ([`ObjectIndex::direction`]).
    directions: HashMap<(String, String), (f64, f64)>,
}

impl ObjectIndex {
    /// Load `BBoxes.json`.
    pub fn load(path: &Path) -> Result<ObjectIndex, DatasetError> {
        let bytes =
            std::fs::read(path).map_err(|e| DatasetError::io(path, format!("{e}{}", super::record::DATA_HINT)))?;
        let raw: indexmap_like::Ordered<indexmap_like::Ordered<RawObject>> = match serde_json::from_slice(&bytes) {
            Ok(r) => r,
            Err(e) => return Err(diagnose(path, &bytes, e)),
        };
        let mut index = ObjectIndex::default();
        for (key, objects) in raw.0 {
            let Some((scan, _vp)) = key.split_once('_') else {
                return Err(DatasetError::invalid(
                    path,
                    format!("key `{key}`: expected `<scan>_<viewpoint>`"),
                ));
            };
            let vp = key[scan.len() + 1..].to_string();
            let mut list = Vec::with_capacity(objects.0.len());
            for (obj_id, o) in objects.0 {
                let mut visible_pos = Vec::with_capacity(o.visible_pos.len());
                for &ix in &o.visible_pos {
                    if !(0..36).contains(&ix) {
                        return Err(DatasetError::invalid(
                            path,
                            format!(
                                "`{key}`: object {obj_id}: field `visible_pos`: expected view indices 0-35, found {ix}"
                            ),
                        ));
                    }
                    visible_pos.push(ix as u8);
                }
                if !visible_pos.is_empty() {
                    index
                        .viewpoints_of
                        .entry(format!("{scan}_{obj_id}"))
                        .or_default()
                        .push(vp.clone());
                }
                if let Some(d) = box_direction(&visible_pos, &o.bbox2d) {
                    index.directions.insert((key.clone(), obj_id.clone()), d);
                }
                list.push(ObjectAnnotation {
                    obj_id,
                    name: o.name.replace('#', " "),
                    visible_pos,
                });
            }
            index.by_viewpoint.insert(key, list);
        }
        Ok(index)
    }

    /// All objects annotated at a viewpoint (empty if none).
    pub fn objects_at(&self, scan: &str, viewpoint: &str) -> &[ObjectAnnotation] {
        self.by_viewpoint
            .get(&format!("{scan}_{viewpoint}"))
            .map(Vec::as_slice)
            .unwrap_or(&[])
    }

    /// Distinct names of the objects visible (non-empty `visible_pos`) from a viewpoint, in
    /// file order.
    pub fn visible_names(&self, scan: &str, viewpoint: &str) -> Vec<String> {
        let mut names: Vec<String> = Vec::new();
        for o in self.objects_at(scan, viewpoint) {
            if !o.visible_pos.is_empty() && !names.contains(&o.name) {
                names.push(o.name.clone());
            }
        }
        names
    }

    /// Whether `obj_id` is visible (non-empty `visible_pos`) from `viewpoint`.
    pub fn is_visible(&self, scan: &str, viewpoint: &str, obj_id: &str) -> bool {
        self.objects_at(scan, viewpoint)
            .iter()
            .any(|o| o.obj_id == obj_id && !o.visible_pos.is_empty())
    }

    /// The viewpoints from which `obj_id` is visible: REVERIE's goal viewpoints.
    pub fn goal_viewpoints(&self, scan: &str, obj_id: &str) -> &[String] {
        self.viewpoints_of
            .get(&format!("{scan}_{obj_id}"))
            .map(Vec::as_slice)
            .unwrap_or(&[])
    }

    /// The direction (heading in `[0, 2π)`, elevation; radians) of `obj_id` seen from
    /// `viewpoint`: the centre of its `bbox2d` box in the view where that centre lies nearest
    /// the image's centre (ties: the first in the file). `None` without boxes.
    pub fn direction(&self, scan: &str, viewpoint: &str, obj_id: &str) -> Option<(f64, f64)> {
        self.directions
            .get(&(format!("{scan}_{viewpoint}"), obj_id.to_string()))
            .copied()
    }

    /// Number of annotated viewpoints.
    pub fn len(&self) -> usize {
        self.by_viewpoint.len()
    }

    pub fn is_empty(&self) -> bool {
        self.by_viewpoint.is_empty()
    }
}

/// The direction of an object's box centre, from the view that shows it most centrally.
fn box_direction(views: &[u8], boxes: &[Vec<f64>]) -> Option<(f64, f64)> {
    use crate::env::geometry::{pixel_direction, VIEW_HEIGHT_PX, VIEW_WIDTH_PX};
    let mut best: Option<(f64, u8, f64, f64)> = None;
    for (&ix, b) in views.iter().zip(boxes) {
        let [x, y, w, h] = b[..] else { continue };
        let (cx, cy) = (x + w / 2.0, y + h / 2.0);
        let off = (cx - VIEW_WIDTH_PX / 2.0).hypot(cy - VIEW_HEIGHT_PX / 2.0);
        if best.is_none_or(|(o, ..)| off < o) {
            best = Some((off, ix, cx, cy));
        }
    }
    best.map(|(_, ix, cx, cy)| pixel_direction(ix, cx, cy))
}

/// Deserialise JSON objects as ordered `(key, value)` lists without an extra crate.
mod indexmap_like {
    use serde::de::{Deserialize, Deserializer, MapAccess, Visitor};
    use std::fmt;
    use std::marker::PhantomData;

    pub struct Ordered<V>(pub Vec<(String, V)>);

    impl<'de, V: Deserialize<'de>> Deserialize<'de> for Ordered<V> {
        fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
            struct V2<V>(PhantomData<V>);
            impl<'de, V: Deserialize<'de>> Visitor<'de> for V2<V> {
                type Value = Ordered<V>;
                fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
                    f.write_str("an object")
                }
                fn visit_map<A: MapAccess<'de>>(self, mut m: A) -> Result<Self::Value, A::Error> {
                    let mut out = Vec::with_capacity(m.size_hint().unwrap_or(0));
                    while let Some((k, v)) = m.next_entry()? {
                        out.push((k, v));
                    }
                    Ok(Ordered(out))
                }
            }
            d.deserialize_map(V2(PhantomData))
        }
    }
}

/// Name the viewpoint key, object and field that a typed parse of BBoxes.json choked on.
fn diagnose(path: &Path, bytes: &[u8], typed: serde_json::Error) -> DatasetError {
    let value: serde_json::Value = match serde_json::from_slice(bytes) {
        Ok(v) => v,
        Err(e) => return DatasetError::json(path, &e),
    };
    let Some(top) = value.as_object() else {
        return DatasetError::invalid(path, "expected an object keyed by `<scan>_<viewpoint>`");
    };
    for (key, objs) in top {
        let Some(objs) = objs.as_object() else {
            return DatasetError::invalid(path, format!("`{key}`: expected an object of objects keyed by objId"));
        };
        for (obj_id, o) in objs {
            let name_ok = o.get("name").is_some_and(|v| v.is_string());
            let vis_ok = o
                .get("visible_pos")
                .and_then(|v| v.as_array())
                .is_some_and(|a| a.iter().all(|x| x.is_i64()));
            if !name_ok {
                return DatasetError::invalid(
                    path,
                    format!("`{key}`: object {obj_id}: field `name`: expected a string"),
                );
            }
            if !vis_ok {
                return DatasetError::invalid(
                    path,
                    format!("`{key}`: object {obj_id}: field `visible_pos`: expected a list of view indices"),
                );
            }
        }
    }
    DatasetError::json(path, &typed)
}
