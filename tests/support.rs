//! Helpers shared by the test modules.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

/// The read-only reference data (`FLEXVLN_TEST_SHARED`, else `../shared/data`). The tests
/// that need it are `#[ignore]`d (plain `cargo test` is hermetic); run with
/// `--include-ignored` (scripts/test.sh) they fail, saying where to put it, when it is absent.
pub fn shared_data() -> PathBuf {
    let p = std::env::var_os("FLEXVLN_TEST_SHARED")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data"));
    assert!(
        p.join("connectivity").is_dir(),
        "no shared data at {}: run `flexvln data fetch --dest {}` (or set FLEXVLN_TEST_SHARED to a data root)",
        p.display(),
        p.display()
    );
    p
}

/// ONNX Runtime, for the tests of the trained followers and the embedder: fails saying how
/// to install it when it is absent.
pub fn ort_ready() {
    let lib = std::env::var_os("ORT_DYLIB_PATH")
        .map(PathBuf::from)
        .unwrap_or_else(flexvln::models::embedding::default_ort_lib);
    assert!(
        lib.is_file(),
        "ONNX Runtime missing at {}: run `bash scripts/setup_models.sh` (or set ORT_DYLIB_PATH / FLEXVLN_MODELS)",
        lib.display()
    );
}

/// The Python interpreter the tests run (`FLEXVLN_PYTHON`, default `python3`; scripts/test.sh
/// points it at its virtualenv), checked to import `modules`: when it cannot, the test fails
/// saying how to install them (never a silent pass).
pub fn python(modules: &[&str]) -> String {
    let py = std::env::var("FLEXVLN_PYTHON")
        .ok()
        .filter(|p| !p.is_empty())
        .unwrap_or_else(|| "python3".into());
    let import = format!("import {}", modules.join(", "));
    match Command::new(&py).args(["-c", &import]).output() {
        Ok(o) if o.status.success() => py,
        outcome => {
            let why = match outcome {
                Ok(o) => String::from_utf8_lossy(&o.stderr).trim().to_string(),
                Err(e) => e.to_string(),
            };
            panic!(
                "this test needs Python with {} and `{py} -c '{import}'` failed ({why}): run scripts/test.sh \
                 (it installs them into the virtualenv ${{FLEXVLN_CACHE:-~/.cache/flexvln}}/venv and exports \
                 FLEXVLN_PYTHON), or set FLEXVLN_PYTHON to a python that has them",
                modules.join(", ")
            )
        }
    }
}

/// Run the real `flexvln` binary.
pub fn flexvln(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_flexvln"))
        .args(args)
        .env_remove("FLEXVLN_DATA")
        .env("RUST_LOG", "warn")
        .output()
        .expect("spawn flexvln")
}

pub fn stdout(o: &Output) -> String {
    String::from_utf8_lossy(&o.stdout).into_owned()
}

pub fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// One viewpoint of a synthetic connectivity file.
pub struct Vp {
    pub id: &'static str,
    pub xyz: [f64; 3],
    pub included: bool,
    pub height: f64,
}

pub fn vp(id: &'static str, x: f64, y: f64, z: f64) -> Vp {
    Vp {
        id,
        xyz: [x, y, z],
        included: true,
        height: 1.5,
    }
}

/// Write `<dir>/connectivity/<scan>_connectivity.json` with the given undirected edges
/// (only `a`'s `unobstructed` entry is set, so the loader must symmetrise).
pub fn write_graph(dir: &Path, scan: &str, vps: &[Vp], edges: &[(&str, &str)]) -> PathBuf {
    let idx = |id: &str| vps.iter().position(|v| v.id == id).expect("known vp");
    let mut recs = Vec::new();
    for v in vps {
        let mut unob = vec![false; vps.len()];
        for (a, b) in edges {
            if *a == v.id {
                unob[idx(b)] = true;
            }
        }
        let [x, y, z] = v.xyz;
        recs.push(serde_json::json!({
            "image_id": v.id,
            "pose": [1, 0, 0, x, 0, 1, 0, y, 0, 0, 1, z, 0, 0, 0, 1],
            "included": v.included,
            "visible": unob.clone(),
            "unobstructed": unob,
            "height": v.height,
        }));
    }
    let conn = dir.join("connectivity");
    std::fs::create_dir_all(&conn).unwrap();
    let path = conn.join(format!("{scan}_connectivity.json"));
    std::fs::write(&path, serde_json::to_vec(&recs).unwrap()).unwrap();
    path
}

/// A small scan used across modules:
///
/// ```text
///   a(0,0) --3-- b(3,0) --4-- c(3,4)        e(0,10) isolated
///     \_____________5_______/               x excluded (edges to a, c ignored)
///                    c --1-- d(3,5,+1.0 z: upstairs)
/// ```
pub fn toy_scan(dir: &Path) -> PathBuf {
    let mut x = vp("x", 1.0, 1.0, 0.0);
    x.included = false;
    write_graph(
        dir,
        "toy",
        &[
            vp("a", 0.0, 0.0, 0.0),
            vp("b", 3.0, 0.0, 0.0),
            vp("c", 3.0, 4.0, 0.0),
            vp("d", 3.0, 5.0, 1.0),
            vp("e", 0.0, 10.0, 0.0),
            x,
        ],
        &[("a", "b"), ("b", "c"), ("c", "a"), ("c", "d"), ("x", "a"), ("c", "x")],
    )
}

/// CVDN's house-region files for the toy scan under `<data>/mp3d_meta/cvdn_resources/`:
/// region 0 holds a and b, region 1 holds c; d and e are in no region.
pub fn toy_regions(data: &Path) {
    let dir = data.join("mp3d_meta/cvdn_resources");
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::write(
        dir.join("house_region_to_panorama.json"),
        r#"{"toy": {"0": ["a", "b"], "1": ["c"]}}"#,
    )
    .unwrap();
    std::fs::write(dir.join("house_obj_regions.json"), r#"{"toy": {"sofa": ["1"]}}"#).unwrap();
}
