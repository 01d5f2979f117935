//! SOON annotations: where to get them, and a structural validator for files a user
//! placed under `<root>/soon/`.

use std::path::Path;

use serde_json::Value;

use super::DataError;

/// The instructions `data fetch` prints for SOON (not downloadable from GitHub).
pub fn soon_instructions(root: &Path) -> String {
    let soon = root.join("soon");
    format!(
        "SOON annotations are not on GitHub and are not fetched automatically.\n\
         \x20 official release: the Google Drive links on the SOON project page https://github.com/ZhuFengdaaa/SOON\n\
         \x20   (train.json, val_unseen_instrs.json, val_unseen_house.json, test_minival.json)\n\
         \x20   -> place them as {}/<split>.json\n\
         \x20 or DUET's processed files from the VLN-DUET data release (datasets/SOON/annotations/bert_enc/<split>_enc*.jsonl)\n\
         \x20   -> place them as {}/<split>.jsonl\n\
         \x20 then run `flexvln data check --only soon` to validate them.",
        soon.display(),
        soon.display()
    )
}

/// Validate one SOON annotation file: `.json` is a list of items (official layout),
/// `.jsonl` one item per line (DUET). Each item needs `scan` (string), `path` (list of
/// viewpoint strings) and `bboxes`: a list of objects, each with `image_id` (string) and
/// `target` holding `center`, `left_top`, `right_top`, `right_bottom`, `left_bottom`, each
/// `{heading: number, elevation: number}`. Returns the number of items.
pub fn validate_soon_file(path: &Path) -> Result<usize, DataError> {
    let text = std::fs::read_to_string(path).map_err(|e| DataError::io(path, e))?;
    let fmt_err = |msg: String| DataError::Format { path: path.to_path_buf(), msg };
    let is_jsonl = path.extension().is_some_and(|e| e == "jsonl");
    if is_jsonl {
        let mut n = 0;
        for (i, line) in text.lines().enumerate() {
            if line.trim().is_empty() {
                continue;
            }
            let v: Value = serde_json::from_str(line).map_err(|e| DataError::Json {
                path: path.to_path_buf(),
                msg: format!("line {}: {e}", i + 1),
            })?;
            validate_item(&v).map_err(|m| fmt_err(format!("line {} (record {n}): {m}", i + 1)))?;
            n += 1;
        }
        if n == 0 {
            return Err(fmt_err("no records (expected one JSON object per line)".into()));
        }
        Ok(n)
    } else {
        let v: Value = serde_json::from_str(&text)
            .map_err(|e| DataError::Json { path: path.to_path_buf(), msg: e.to_string() })?;
        let Value::Array(items) = v else {
            return Err(fmt_err("expected a JSON list of items".into()));
        };
        for (i, item) in items.iter().enumerate() {
            validate_item(item).map_err(|m| fmt_err(format!("record {i}: {m}")))?;
        }
        Ok(items.len())
    }
}

fn validate_item(v: &Value) -> Result<(), String> {
    let Value::Object(o) = v else { return Err("expected a JSON object".into()) };
    match o.get("scan") {
        Some(Value::String(_)) => {}
        Some(_) => return Err("field 'scan': expected a string".into()),
        None => return Err("missing field 'scan'".into()),
    }
    match o.get("path") {
        Some(Value::Array(p)) => {
            if let Some(j) = p.iter().position(|x| !x.is_string()) {
                return Err(format!("field 'path[{j}]': expected a viewpoint id string"));
            }
        }
        Some(_) => return Err("field 'path': expected a list of viewpoint ids".into()),
        None => return Err("missing field 'path'".into()),
    }
    let bboxes = match o.get("bboxes") {
        Some(Value::Array(b)) => b,
        Some(_) => return Err("field 'bboxes': expected a list".into()),
        None => return Err("missing field 'bboxes'".into()),
    };
    for (j, b) in bboxes.iter().enumerate() {
        let Value::Object(b) = b else { return Err(format!("field 'bboxes[{j}]': expected an object")) };
        if !b.get("image_id").is_some_and(Value::is_string) {
            return Err(format!("field 'bboxes[{j}].image_id': expected a viewpoint id string"));
        }
        let Some(Value::Object(t)) = b.get("target") else {
            return Err(format!("field 'bboxes[{j}].target': expected an object"));
        };
        for corner in ["center", "left_top", "right_top", "right_bottom", "left_bottom"] {
            let Some(Value::Object(c)) = t.get(corner) else {
                return Err(format!("field 'bboxes[{j}].target.{corner}': expected {{heading, elevation}}"));
            };
            for k in ["heading", "elevation"] {
                if !c.get(k).is_some_and(Value::is_number) {
                    return Err(format!("field 'bboxes[{j}].target.{corner}.{k}': expected a number"));
                }
            }
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn item() -> Value {
        let c = serde_json::json!({"heading": 1.0, "elevation": -0.5});
        serde_json::json!({
            "scan": "s", "path": ["a", "b"],
            "bboxes": [{"image_id": "b", "obj_name": "chair",
                        "target": {"center": c, "left_top": c, "right_top": c, "right_bottom": c, "left_bottom": c}}]
        })
    }

    #[test]
    fn validates_json_and_jsonl() {
        let dir = tempfile::tempdir().unwrap();
        let good = dir.path().join("val.jsonl");
        let line = item().to_string();
        std::fs::write(&good, format!("{line}\n{line}\n")).unwrap();
        assert_eq!(validate_soon_file(&good).unwrap(), 2);

        let mut bad = item();
        bad["bboxes"][0]["target"]["left_top"]
            .as_object_mut()
            .unwrap()
            .remove("elevation");
        let badf = dir.path().join("test.json");
        std::fs::write(&badf, serde_json::to_string(&vec![item(), bad]).unwrap()).unwrap();
        let msg = validate_soon_file(&badf).unwrap_err().to_string();
        assert!(msg.contains("test.json") && msg.contains("record 1") && msg.contains("left_top.elevation"), "{msg}");

        let mut nopath = item();
        nopath.as_object_mut().unwrap().remove("path");
        let f = dir.path().join("x.jsonl");
        std::fs::write(&f, format!("{}\n{}\n", item(), nopath)).unwrap();
        let msg = validate_soon_file(&f).unwrap_err().to_string();
        assert!(msg.contains("line 2") && msg.contains("'path'"), "{msg}");
    }
}
