//! Dataset loaders: the real splits, and malformed files written by the tests.

use flexvln::benchmark::datasets::{self, cvdn};
use flexvln::benchmark::{DatasetKind, Goal};
use flexvln::datadir::DataRoot;
use std::path::Path;

use crate::support::shared_data;

fn load(root: &Path, kind: DatasetKind, split: &str) -> Result<Vec<flexvln::benchmark::Episode>, String> {
    datasets::load(&DataRoot::at(root), kind, split, None).map_err(|e| e.to_string())
}

#[ignore = "needs the shared data: run scripts/test.sh"]
#[test]
fn reverie_v1_and_v2_load_with_goal_viewpoints() {
    let data = shared_data();
    let eps = load(&data, DatasetKind::Reverie, "val_unseen").unwrap();
    assert_eq!(eps.len(), 3521);
    let e = &eps[0];
    assert_eq!(e.instr_id, "4634_215_0");
    assert_eq!(
        e.fine_instructions.len(),
        3,
        "instructions_l are kept for follower-only evaluation"
    );
    match &e.goal {
        Goal::Object { obj_id, viewpoints } => {
            assert_eq!(obj_id, "215");
            assert!(
                viewpoints.contains(e.gt_path.last().unwrap()),
                "the GT end sees the object"
            );
        }
        g => panic!("unexpected goal {g:?}"),
    }
    // Every val_unseen ground-truth path ends at a goal viewpoint.
    assert!(eps
        .iter()
        .all(|e| e.goal_viewpoints().contains(&e.gt_path.last().unwrap().as_str())));
    let v2 = load(&data, DatasetKind::Reverie, "data_v2/val_unseen").unwrap();
    assert!(!v2.is_empty() && v2.len() != eps.len());
    assert!(v2.iter().all(|e| e.fine_instructions.is_empty()));
    let test = load(&data, DatasetKind::Reverie, "test").unwrap();
    assert!(test.iter().all(|e| matches!(e.goal, Goal::Hidden)));
}

#[ignore = "needs the shared data: run scripts/test.sh"]
#[test]
fn r2r_and_cvdn_target_load() {
    let data = shared_data();
    let r2r = load(&data, DatasetKind::R2r, "val_unseen").unwrap();
    assert_eq!(r2r.len(), 2349);
    assert!(r2r.iter().all(|e| e.instr_id.rsplit_once('_').is_some()));
    assert!(load(&data, DatasetKind::R2r, "test")
        .unwrap()
        .iter()
        .all(|e| !e.has_ground_truth()));
    let c = load(&data, DatasetKind::Cvdn, "val_unseen").unwrap();
    assert_eq!(c.len(), 907);
    assert!(c.iter().all(|e| e.reconstructed));
    let first = &c[0];
    assert_eq!(first.instr_id, "5");
    assert_eq!(first.instruction, "The goal room contains a fireplace.");
    assert!(matches!(&first.goal, Goal::EndPanos { panos } if panos.len() == 4));
    assert_eq!(
        cvdn::target_instruction("airconditioner"),
        "The goal room contains an air conditioner."
    );
    assert_eq!(
        cvdn::target_instruction("chestofdrawer"),
        "The goal room contains a chest of drawers."
    );
}

fn write(dir: &Path, rel: &str, text: &str) {
    let p = dir.join(rel);
    std::fs::create_dir_all(p.parent().unwrap()).unwrap();
    std::fs::write(p, text).unwrap();
}

#[test]
fn malformed_dataset_files_name_file_record_and_field() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let good = r#"{"path_id": 1, "scan": "s", "path": ["a", "b"], "heading": 0.5, "instructions": ["go"]}"#;
    write(
        d,
        "r2r/R2R_x.json",
        &format!(
            r#"[{good}, {good}, {{"path_id": 3, "scan": "s", "path": "a", "heading": 0, "instructions": ["x"]}}]"#
        ),
    );
    let err = load(d, DatasetKind::R2r, "x").unwrap_err();
    assert!(
        err.contains("R2R_x.json") && err.contains("record 2") && err.contains("`path`") && err.contains("a list"),
        "{err}"
    );

    write(d, "r2r/R2R_y.json", &format!("[{good}, {good}]"));
    let err = load(d, DatasetKind::R2r, "y").unwrap_err();
    assert!(
        err.contains("R2R_y.json") && err.contains("`1_0` appears twice"),
        "{err}"
    );

    write(
        d,
        "r2r/R2R_z.json",
        r#"[{"path_id": 1, "scan": "s", "path": ["a"], "instructions": ["go"]}]"#,
    );
    let err = load(d, DatasetKind::R2r, "z").unwrap_err();
    assert!(
        err.contains("record 0") && err.contains("`heading`") && err.contains("missing"),
        "{err}"
    );

    write(
        d,
        "reverie/BBoxes.json",
        r#"{"s_a": {"3": {"name": "cup", "visible_pos": [1], "bbox2d": [[0,0,1,1]]}}}"#,
    );
    write(
        d,
        "reverie/REVERIE_v.json",
        r#"[{"id": "1_9", "scan": "s", "path": ["a"], "heading": 0, "objId": 9, "instructions": ["find"]}]"#,
    );
    let err = load(d, DatasetKind::Reverie, "v").unwrap_err();
    assert!(
        err.contains("REVERIE_v.json") && err.contains("`objId`") && err.contains("object 9 is not"),
        "{err}"
    );

    write(
        d,
        "reverie/BBoxes.json",
        r#"{"s_a": {"3": {"name": "cup", "visible_pos": "oops"}}}"#,
    );
    let err = load(d, DatasetKind::Reverie, "v").unwrap_err();
    assert!(
        err.contains("BBoxes.json") && err.contains("object 3") && err.contains("`visible_pos`"),
        "{err}"
    );

    write(
        d,
        "cvdn/NDH_w.json",
        r#"[{"inst_idx": 4, "scan": "s", "target": "lamp", "start_pano": {"heading": 1.0}, "end_panos": ["b"]}]"#,
    );
    let err = load(d, DatasetKind::Cvdn, "w").unwrap_err();
    assert!(err.contains("record 0") && err.contains("`start_pano.pano`"), "{err}");

    let err = load(d, DatasetKind::R2r, "absent").unwrap_err();
    assert!(err.contains("R2R_absent.json") && err.contains("flexvln data"), "{err}");
}

const TARGET: &str = r#"{"center": {"heading": 1.0, "elevation": 0.0}, "left_top": {"heading": 0.9, "elevation": 0.1},
  "right_top": {"heading": 1.1, "elevation": 0.1}, "right_bottom": {"heading": 1.1, "elevation": -0.1},
  "left_bottom": {"heading": 0.9, "elevation": -0.1}}"#;

#[test]
fn soon_loader_reads_both_documented_schemas() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    // DUET jsonl: bboxes as a list, one item per line, several instructions.
    let line1 = format!(
        r#"{{"path_id": 12, "scan": "s", "path": ["a", "b", "c"], "heading": 1.52, "instructions": [{{"full": "find the vase in the hall"}}, "the vase"], "bboxes": [{{"image_id": "c", "obj_name": "vase", "target": {TARGET}}}]}}"#
    )
    .replace('\n', " ");
    let line2 = format!(r#"{{"path_id": "13", "scan": "s", "path": ["b", "c"], "instr_id": "13_0", "instruction": "x", "bboxes": {{"c": {{"target": {TARGET}}}}}}}"#).replace('\n', " ");
    write(d, "soon/val_unseen.jsonl", &format!("{line1}\n\n{line2}\n"));
    let eps = load(d, DatasetKind::Soon, "val_unseen").unwrap();
    let ids: Vec<&str> = eps.iter().map(|e| e.instr_id.as_str()).collect();
    assert_eq!(ids, ["12_0", "12_1", "13_0"]);
    assert_eq!(eps[0].instruction, "find the vase in the hall");
    assert_eq!(eps[0].heading, 1.52);
    match &eps[0].goal {
        Goal::SoonTargets { targets } => {
            let t = &targets["c"];
            assert_eq!(t.center, (1.0, 0.0));
            assert_eq!(t.corners[1], (1.1, 0.1));
            assert_eq!(t.obj_name.as_deref(), Some("vase"));
        }
        g => panic!("unexpected goal {g:?}"),
    }
    assert!(matches!(&eps[2].goal, Goal::SoonTargets { targets } if targets.contains_key("c")));
    // The official JSON list form; a test record without bboxes has a hidden goal.
    write(
        d,
        "soon/test.json",
        r#"[{"scan": "s", "path": ["a"], "instructions": ["go"]}]"#,
    );
    let eps = load(d, DatasetKind::Soon, "test").unwrap();
    assert_eq!(eps[0].instr_id, "0_0");
    assert!(!eps[0].has_ground_truth());
    // A broken corner is reported with its full field path.
    let broken = TARGET.replace(
        r#""right_top": {"heading": 1.1, "elevation": 0.1}"#,
        r#""right_top": {"heading": "east", "elevation": 0.1}"#,
    );
    write(
        d,
        "soon/bad.json",
        &format!(
            r#"[{{"scan": "s", "path": ["a"], "instructions": ["go"], "bboxes": [{{"image_id": "a", "target": {broken}}}]}}]"#
        ),
    );
    let err = load(d, DatasetKind::Soon, "bad").unwrap_err();
    assert!(
        err.contains("bad.json") && err.contains("record 0") && err.contains("`bboxes[0].target.right_top.heading`"),
        "{err}"
    );
    write(
        d,
        "soon/bad2.jsonl",
        "{\"scan\": \"s\", \"path\": [\"a\"], \"instructions\": [\"go\"]}\n{not json\n",
    );
    let err = load(d, DatasetKind::Soon, "bad2").unwrap_err();
    assert!(err.contains("bad2.jsonl") && err.contains("line 2"), "{err}");
}

#[test]
fn an_objects_direction_is_the_centre_of_its_most_central_box() {
    use flexvln::benchmark::objects::ObjectIndex;
    use flexvln::env::geometry::pixel_direction;
    use std::f64::consts::{FRAC_PI_6, PI};
    // The centre pixel is the view's own direction; the top edge of a level view is 30° up;
    // the right edge is half the horizontal field of view (atan(4/3 · tan 30°)) to the right.
    let (h, e) = pixel_direction(13, 320.0, 240.0);
    assert!((h - FRAC_PI_6).abs() < 1e-12 && e.abs() < 1e-12, "{h} {e}");
    let (_, e) = pixel_direction(12, 320.0, 0.0);
    assert!((e - FRAC_PI_6).abs() < 1e-12, "{e}");
    let (h, _) = pixel_direction(12, 640.0, 240.0);
    assert!((h - (4.0 / 3.0 * FRAC_PI_6.tan()).atan()).abs() < 1e-12, "{h}");
    // Left of heading 0 wraps to just under 2π; a view 30° down looks down.
    let (h, e) = pixel_direction(0, 0.0, 240.0);
    assert!(h > 1.5 * PI && h < 2.0 * PI && e < 0.0, "{h} {e}");

    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("BBoxes.json");
    // The vase is seen in views 12 (at the edge) and 13 (centred): its direction is view 13's.
    std::fs::write(
        &p,
        r#"{"s_v": {"5": {"name": "vase", "visible_pos": [12, 13], "bbox2d": [[600, 100, 40, 80], [300, 200, 40, 80]]},
                  "6": {"name": "rug", "visible_pos": []}}}"#,
    )
    .unwrap();
    let idx = ObjectIndex::load(&p).unwrap();
    let (h, e) = idx.direction("s", "v", "5").unwrap();
    assert!((h - FRAC_PI_6).abs() < 1e-12 && e.abs() < 1e-12, "{h} {e}");
    assert_eq!(idx.direction("s", "v", "6"), None, "no box, no direction");
    assert_eq!(idx.direction("s", "w", "5"), None);
}
