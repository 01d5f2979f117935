//! SOON: the official JSON list, or DUET's JSON-lines (`*.jsonl`, one item per line).
//!
//! No SOON annotations are public on GitHub, so this loader accepts the schema both
//! distributions share (see docs/data.md):
//!
//! ```text
//! { "path_id": "123" | 123,        optional, default: the record index
//!   "scan": "<scan>",
//!   "path": [vp, ...],             ground truth; path[0] is the start
//!   "heading": 1.52,               optional, radians, default 0
//!   "instr_id": "123_0",           together with "instruction": one episode
//!   "instruction": "..." | {"full": "..."},
//!   "instructions": ["...", {"full": "..."}, ...],   else: one episode per entry, <path_id>_<k>
//!   "bboxes": [ {"image_id": vp, "obj_name": "...",   or an object keyed by viewpoint
//!                "target": {"center": {"heading", "elevation"}, "left_top": {...},
//!                           "right_top": {...}, "right_bottom": {...}, "left_bottom": {...}}} ] }
//! ```
//!
//! Angles are radians. A record without `bboxes` (test) has a hidden goal.

use std::collections::BTreeMap;
use std::path::Path;

use crate::benchmark::episode::{DatasetKind, Episode, Goal, SoonTarget};
use crate::benchmark::record::{read_records, DatasetError, Record};

pub fn load(path: &Path, split: &str) -> Result<Vec<Episode>, DatasetError> {
    let jsonl = path.extension().is_some_and(|e| e == "jsonl");
    let items = read_records(path, jsonl)?;
    let mut out = Vec::with_capacity(items.len());
    for (index, item) in items.iter().enumerate() {
        let r = Record::new(path, index, item)?;
        let path_id = if r.has("path_id") {
            r.id("path_id")?
        } else {
            index.to_string()
        };
        let scan = r.str("scan")?.to_string();
        let gt_path = r.str_list("path", true)?;
        let heading = r.opt_f64("heading")?.unwrap_or(0.0);
        let goal = if r.has("bboxes") {
            Goal::SoonTargets { targets: targets(&r)? }
        } else {
            Goal::Hidden
        };
        let mut instructions = Vec::new();
        if r.has("instr_id") && r.has("instruction") {
            instructions.push((r.id("instr_id")?, text(&r, "instruction", r.req("instruction")?)?));
        } else if r.has("instructions") {
            for (k, v) in r.list("instructions")?.iter().enumerate() {
                instructions.push((format!("{path_id}_{k}"), text(&r, &format!("instructions[{k}]"), v)?));
            }
        } else {
            return Err(r.err(
                "instructions",
                "`instructions` (a list) or `instr_id` + `instruction`",
                None,
            ));
        }
        for (instr_id, instruction) in instructions {
            out.push(Episode {
                dataset: DatasetKind::Soon,
                split: split.to_string(),
                instr_id,
                scan: scan.clone(),
                start: gt_path[0].clone(),
                heading,
                elevation: 0.0,
                instruction,
                fine_instructions: Vec::new(),
                gt_path: gt_path.clone(),
                goal: goal.clone(),
                reconstructed: false,
            });
        }
    }
    super::check_unique(path, &out)?;
    Ok(out)
}

/// An instruction: a string, or an object whose `full` is the string.
fn text(r: &Record<'_>, field: &str, v: &serde_json::Value) -> Result<String, DatasetError> {
    if let Some(s) = v.as_str() {
        return Ok(s.to_string());
    }
    if let Some(s) = v.get("full").and_then(|f| f.as_str()) {
        return Ok(s.to_string());
    }
    Err(r.err(field, "a string or an object with a string `full`", Some(v)))
}

fn targets(r: &Record<'_>) -> Result<BTreeMap<String, SoonTarget>, DatasetError> {
    let v = r.req("bboxes")?;
    let mut out = BTreeMap::new();
    let entries: Vec<(String, Option<String>, &serde_json::Value)> = match v {
        serde_json::Value::Array(list) => list
            .iter()
            .enumerate()
            .map(|(i, b)| (format!("bboxes[{i}]"), None, b))
            .collect(),
        serde_json::Value::Object(map) => map
            .iter()
            .map(|(vp, b)| (format!("bboxes.{vp}"), Some(vp.clone()), b))
            .collect(),
        _ => return Err(r.err("bboxes", "a list of boxes or an object keyed by viewpoint", Some(v))),
    };
    if entries.is_empty() {
        return Err(r.err("bboxes", "at least one target box", Some(v)));
    }
    for (name, vp, b) in entries {
        let bx = r.nested_value(&name, b)?;
        let vp = match vp {
            Some(vp) => vp,
            None => bx.str("image_id")?.to_string(),
        };
        let t = bx.nested("target")?;
        let angle = |corner: &str| -> Result<(f64, f64), DatasetError> {
            let c = t.nested(corner)?;
            Ok((c.f64("heading")?, c.f64("elevation")?))
        };
        let target = SoonTarget {
            center: angle("center")?,
            corners: [
                angle("left_top")?,
                angle("right_top")?,
                angle("right_bottom")?,
                angle("left_bottom")?,
            ],
            obj_name: bx.get("obj_name").and_then(|n| n.as_str()).map(str::to_string),
        };
        out.insert(vp, target);
    }
    Ok(out)
}
