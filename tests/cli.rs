//! The `flexvln` binary end to end: baselines, scoring and the official validation rules.

use serde_json::Value;
use std::path::Path;

use crate::support::{flexvln, shared_data, stderr, stdout, toy_scan};

fn score_json(data: &Path, dataset: &str, split: &str, file: &Path, extra: &[&str]) -> Result<Value, String> {
    let mut args = vec![
        "--data-dir",
        data.to_str().unwrap(),
        "score",
        "--dataset",
        dataset,
        "--split",
        split,
        "--json",
    ];
    args.extend_from_slice(extra);
    args.push(file.to_str().unwrap());
    let out = flexvln(&args);
    if out.status.success() {
        Ok(serde_json::from_str(&stdout(&out)).expect("score --json prints one JSON object"))
    } else {
        Err(stderr(&out))
    }
}

fn baseline(data: &Path, agent: &str, dataset: &str, split: &str, out: &Path, seed: &str) {
    let o = flexvln(&[
        "--data-dir",
        data.to_str().unwrap(),
        "baseline",
        "--agent",
        agent,
        "--dataset",
        dataset,
        "--split",
        split,
        "--out",
        out.to_str().unwrap(),
        "--seed",
        seed,
    ]);
    assert!(o.status.success(), "baseline failed: {}", stderr(&o));
}

#[ignore = "needs the shared data: run scripts/test.sh"]
#[test]
fn shortest_path_oracle_scores_100_on_reverie_and_r2r() {
    let data = shared_data();
    let dir = tempfile::tempdir().unwrap();
    for (dataset, n, keys) in [
        ("reverie", 3521, &["tl", "sr", "osr", "spl", "rgs", "rgspl"][..]),
        ("r2r", 2349, &["tl", "ne", "sr", "osr", "spl", "ndtw", "sdtw"][..]),
    ] {
        let sub = dir.path().join(format!("{dataset}.json"));
        baseline(&data, "shortest", dataset, "val_unseen", &sub, "0");
        let m = score_json(&data, dataset, "val_unseen", &sub, &[]).unwrap();
        assert_eq!(m["episodes"], n);
        assert_eq!(m["sr"], 100.0, "{dataset}: {m}");
        assert_eq!(m["spl"], 100.0, "{dataset}: {m}");
        for k in keys {
            assert!(m[k].is_number(), "{dataset}: key {k} missing in {m}");
        }
        if dataset == "reverie" {
            assert_eq!(m["rgs"], 100.0);
        }
    }
    // CVDN-target: the oracle's goal progress is its whole path; results are labelled.
    let sub = dir.path().join("cvdn.json");
    baseline(&data, "shortest", "cvdn", "val_unseen", &sub, "0");
    let m = score_json(&data, "cvdn", "val_unseen", &sub, &[]).unwrap();
    assert_eq!(m["episodes"], 907);
    assert_eq!(m["reconstructed"], true);
    assert!((m["gp"].as_f64().unwrap() - m["tl"].as_f64().unwrap()).abs() < 1e-9 && m["gp"].as_f64().unwrap() > 5.0);
    let table = flexvln(&[
        "--data-dir",
        data.to_str().unwrap(),
        "score",
        "--dataset",
        "cvdn",
        "--split",
        "val_unseen",
        sub.to_str().unwrap(),
    ]);
    assert!(stdout(&table).contains("reconstructed"), "{}", stdout(&table));
}

#[ignore = "needs the shared data: run scripts/test.sh"]
#[test]
fn random_walk_is_seeded_and_reproducible() {
    let data = shared_data();
    let dir = tempfile::tempdir().unwrap();
    let (a, b, c) = (
        dir.path().join("a.json"),
        dir.path().join("b.json"),
        dir.path().join("c.json"),
    );
    baseline(&data, "random", "r2r", "val_unseen", &a, "3");
    baseline(&data, "random", "r2r", "val_unseen", &b, "3");
    baseline(&data, "random", "r2r", "val_unseen", &c, "4");
    assert_eq!(std::fs::read(&a).unwrap(), std::fs::read(&b).unwrap());
    assert_ne!(std::fs::read(&a).unwrap(), std::fs::read(&c).unwrap());
    let m = score_json(&data, "r2r", "val_unseen", &a, &[]).unwrap();
    let sr = m["sr"].as_f64().unwrap();
    assert!(sr > 0.0 && sr < 50.0, "a random walk rarely succeeds: {m}");
}

/// Rewrite a submission with `f` and return the error of scoring it.
fn rejected(data: &Path, dir: &Path, base: &Value, name: &str, f: impl Fn(&mut Vec<Value>)) -> String {
    let mut v = base.as_array().unwrap().clone();
    f(&mut v);
    let p = dir.join(name);
    std::fs::write(&p, serde_json::to_vec(&v).unwrap()).unwrap();
    score_json(data, "r2r", "val_unseen", &p, &[]).expect_err("must be rejected")
}

#[ignore = "needs the shared data: run scripts/test.sh"]
#[test]
fn score_applies_the_official_validation_rules() {
    let data = shared_data();
    let dir = tempfile::tempdir().unwrap();
    let sub = dir.path().join("sp.json");
    baseline(&data, "shortest", "r2r", "val_unseen", &sub, "0");
    let base: Value = serde_json::from_slice(&std::fs::read(&sub).unwrap()).unwrap();
    let d = dir.path();

    let err = rejected(&data, d, &base, "unknown.json", |v| {
        v[0]["instr_id"] = "999999_0".into()
    });
    assert!(err.contains("`999999_0` is not in r2r val_unseen"), "{err}");
    let err = rejected(&data, d, &base, "dup.json", |v| {
        let first = v[0].clone();
        v.push(first)
    });
    assert!(err.contains("appears more than once"), "{err}");
    let err = rejected(&data, d, &base, "start.json", |v| {
        let t = v[0]["trajectory"].as_array_mut().unwrap();
        t.remove(0);
    });
    assert!(err.contains("not at the episode's start viewpoint"), "{err}");
    let err = rejected(&data, d, &base, "bad.json", |v| v[3]["trajectory"][0] = "oops".into());
    assert!(
        err.contains("bad.json") && err.contains("record 3") && err.contains("trajectory[0]"),
        "{err}"
    );

    // A gap between non-neighbours: rejected, or filled with --expand to the same scores.
    let mut gappy = base.as_array().unwrap().clone();
    let mut removed = 0;
    for e in &mut gappy {
        let t = e["trajectory"].as_array_mut().unwrap();
        if t.len() >= 3 {
            t.remove(1);
            removed += 1;
        }
    }
    let gp = d.join("gap.json");
    std::fs::write(&gp, serde_json::to_vec(&gappy).unwrap()).unwrap();
    let err = score_json(&data, "r2r", "val_unseen", &gp, &[]).unwrap_err();
    assert!(
        err.contains("not a graph neighbour") && err.contains("--expand"),
        "{err}"
    );
    let expanded = score_json(&data, "r2r", "val_unseen", &gp, &["--expand"]).unwrap();
    let original = score_json(&data, "r2r", "val_unseen", &sub, &[]).unwrap();
    assert_eq!(expanded["sr"], original["sr"]);
    assert!((expanded["tl"].as_f64().unwrap() - original["tl"].as_f64().unwrap()).abs() < 1e-9);
    assert_eq!(expanded["expanded_steps"].as_u64().unwrap() as usize, removed);

    // Missing ids: an error, or coverage with --allow-missing.
    let mut half = base.as_array().unwrap().clone();
    half.truncate(1000);
    let hp = d.join("half.json");
    std::fs::write(&hp, serde_json::to_vec(&half).unwrap()).unwrap();
    let err = score_json(&data, "r2r", "val_unseen", &hp, &[]).unwrap_err();
    assert!(err.contains("1349 of 2349") && err.contains("--allow-missing"), "{err}");
    let m = score_json(&data, "r2r", "val_unseen", &hp, &["--allow-missing"]).unwrap();
    assert_eq!(
        (m["episodes"].as_u64(), m["total"].as_u64(), m["missing"].as_u64()),
        (Some(1000), Some(2349), Some(1349))
    );
    assert!((m["coverage"].as_f64().unwrap() - 1000.0 / 2349.0).abs() < 1e-12);
    assert_eq!(m["sr"], 100.0);
}

#[test]
fn soon_scores_end_to_end_on_a_synthetic_scan() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    toy_scan(d);
    let target = r#"{"center": {"heading": 1.0, "elevation": 0.0}, "left_top": {"heading": 0.9, "elevation": 0.1},
      "right_top": {"heading": 1.1, "elevation": 0.1}, "right_bottom": {"heading": 1.1, "elevation": -0.1},
      "left_bottom": {"heading": 0.9, "elevation": -0.1}}"#
        .replace('\n', " ");
    std::fs::create_dir_all(d.join("soon")).unwrap();
    std::fs::write(
        d.join("soon/val_unseen.jsonl"),
        format!(
            "{{\"path_id\": 1, \"scan\": \"toy\", \"path\": [\"a\", \"b\", \"c\", \"d\"], \"instructions\": [\"find the vase\"], \"bboxes\": [{{\"image_id\": \"d\", \"target\": {target}}}]}}\n"
        ),
    )
    .unwrap();
    let sub = d.join("soon_sub.json");
    baseline(d, "shortest", "soon", "val_unseen", &sub, "0");
    let v: Value = serde_json::from_slice(&std::fs::read(&sub).unwrap()).unwrap();
    assert_eq!(v[0]["trajectory"]["path"].as_array().unwrap().len(), 3, "a-c-d");
    assert_eq!(v[0]["trajectory"]["obj_heading"][0], 1.0);
    let m = score_json(d, "soon", "val_unseen", &sub, &[]).unwrap();
    assert_eq!(
        (m["sr"].as_f64(), m["rgs"].as_f64(), m["episodes"].as_u64()),
        (Some(100.0), Some(100.0), Some(1))
    );
    assert!((m["gp"].as_f64().unwrap() - (5.0 + 2f64.sqrt())).abs() < 1e-9);
    // A random direction at the right place: navigation success, no grounding.
    let mut v2 = v.clone();
    v2[0]["trajectory"]["obj_heading"][0] = 3.0.into();
    std::fs::write(&sub, serde_json::to_vec(&v2).unwrap()).unwrap();
    let m = score_json(d, "soon", "val_unseen", &sub, &[]).unwrap();
    assert_eq!((m["sr"].as_f64(), m["rgs"].as_f64()), (Some(100.0), Some(0.0)));
}

#[test]
fn every_subcommand_has_help_and_bad_input_fails_cleanly() {
    for args in [
        &["--help"][..],
        &["score", "--help"],
        &["baseline", "--help"],
        &["episodes", "--help"],
        &["data", "--help"],
    ] {
        let o = flexvln(args);
        assert!(o.status.success(), "{args:?}: {}", stderr(&o));
        assert!(stdout(&o).contains("Usage"), "{args:?}");
    }
    let o = flexvln(&["score", "--dataset", "mars", "--split", "x", "f.json"]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("unknown dataset `mars`"), "{}", stderr(&o));
    let dir = tempfile::tempdir().unwrap();
    let o = flexvln(&[
        "--data-dir",
        dir.path().to_str().unwrap(),
        "score",
        "--dataset",
        "r2r",
        "--split",
        "val_unseen",
        "f.json",
    ]);
    assert!(!o.status.success());
    let e = stderr(&o);
    assert!(e.contains("R2R_val_unseen.json") && !e.contains("panicked"), "{e}");
}

#[ignore = "needs the shared data: run scripts/test.sh"]
#[test]
fn episodes_command_prints_the_loaded_episodes() {
    let data = shared_data();
    let o = flexvln(&[
        "--data-dir",
        data.to_str().unwrap(),
        "episodes",
        "--dataset",
        "cvdn",
        "--split",
        "val_unseen",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let lines: Vec<Value> = stdout(&o).lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    assert_eq!(lines.len(), 907);
    assert_eq!(lines[0]["reconstructed"], true);
    assert_eq!(lines[0]["goal"]["kind"], "end_panos");
}

/// `scripts/quickstart.sh`, the README's first command, with the test's binary and a loopback
/// mock instead of the release build and SmolLM2 (the engine path has its own tests in
/// engine.rs): the paths a newcomer types are taken from where they type them, a trailing
/// slash does not put the report inside the run, and a second call with the same run
/// directory fails without touching the first run or its report.
#[ignore = "needs the shared data and the models: run scripts/test.sh"]
#[test]
fn the_quickstart_script_writes_its_report_beside_the_run_and_never_over_it() {
    let data = shared_data();
    let server = flexvln::llm::mock::MockServer::spawn(flexvln::llm::mock::MockConfig {
        responder: flexvln::llm::mock::Responder::from_fn(crate::pipeline::polite),
        ..Default::default()
    })
    .unwrap();
    let caller = tempfile::tempdir().unwrap();
    std::fs::write(
        caller.path().join("exp.toml"),
        format!(
            "[llm.models.m]\nbase_url = \"{}\"\nmodel = \"mock-model\"\n\
             [llm.roles]\nplanner = \"m\"\nverifier = \"m\"\narbiter = \"m\"\nlocator = \"m\"\nperception = \"m\"\n\
             [llm.cache]\nmode = \"off\"\n[locator]\nranker = \"none\"\n\
             [run]\ndataset = \"reverie\"\nsplit = \"val_unseen\"\nconcurrency = 2\n",
            server.base_url()
        ),
    )
    .unwrap();
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("scripts/quickstart.sh");
    let quickstart = || {
        std::process::Command::new("bash")
            .arg(&script)
            .current_dir(caller.path())
            .env("FLEXVLN_BIN", env!("CARGO_BIN_EXE_flexvln"))
            .env("FLEXVLN_DATA", &data)
            .env("FLEXVLN_QUICKSTART_CONFIG", "exp.toml")
            .env("FLEXVLN_QUICKSTART_EPISODES", "2")
            .env("FLEXVLN_OUT", "runs/qs/")
            .output()
            .unwrap()
    };
    let o = quickstart();
    let (out, err) = (stdout(&o), stderr(&o));
    assert!(o.status.success(), "quickstart failed:\n{out}\n{err}");
    let run = caller.path().join("runs/qs");
    let metrics: Value = serde_json::from_slice(&std::fs::read(run.join("metrics.json")).unwrap()).unwrap();
    assert_eq!(metrics["episodes"], 2, "{metrics}");
    let page = caller.path().join("runs/qs-report.html");
    assert!(out.contains(&format!("report: {}", page.display())), "{out}");
    let html = std::fs::read(&page).unwrap();
    assert!(caller.path().join("runs/qs-report.md").is_file());
    assert!(!run.join("report.html").exists() && !run.join("report.md").exists());

    let before = std::fs::read(run.join("episodes.jsonl")).unwrap();
    let o = quickstart();
    assert!(
        !o.status.success(),
        "a second quickstart into runs/qs succeeded:\n{}",
        stdout(&o)
    );
    assert!(stderr(&o).contains("runs/qs"), "{}", stderr(&o));
    assert_eq!(std::fs::read(run.join("episodes.jsonl")).unwrap(), before);
    assert_eq!(std::fs::read(&page).unwrap(), html);
}
