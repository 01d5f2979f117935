//! Error bars: `score`'s bootstrap intervals, `compare`'s paired tests, the report's and the
//! sweep summary's use of them.
//!
//! Hermetic tests run the real binary on a synthetic two-scan R2R split and on run
//! directories written in the run format (the degenerate cases: all successes, one episode,
//! one scan, no common episodes, identical runs). The ignored test makes real runs (a
//! follower-only sweep over the shared data) and checks every interval and p-value against
//! independent implementations: numpy's bootstrap (same resampling scheme, its own RNG, many
//! resamples) and scipy's exact binomial and permutation tests.

use serde_json::{json, Value};
use std::path::{Path, PathBuf};

use crate::support::{flexvln, ort_ready, python, shared_data, stderr, stdout, vp, write_graph};

/// Two scans of the same little graph (a-b 3 m, b-c 4 m, a-c 5 m, c-d) and an R2R
/// val_unseen of `per_scan` episodes in each, every one from `a` to `c` along a-b-c.
fn toy_split(dir: &Path, scans: &[&'static str], per_scan: usize) -> Vec<(String, &'static str)> {
    let mut items = Vec::new();
    let mut ids = Vec::new();
    for (j, scan) in scans.iter().enumerate() {
        write_graph(
            dir,
            scan,
            &[
                vp("a", 0.0, 0.0, 0.0),
                vp("b", 3.0, 0.0, 0.0),
                vp("c", 3.0, 4.0, 0.0),
                vp("d", 3.0, 5.0, 1.0),
            ],
            &[("a", "b"), ("b", "c"), ("c", "a"), ("c", "d")],
        );
        for i in 0..per_scan {
            let path_id = 100 * j + i;
            items.push(
                json!({"path_id": path_id, "scan": scan, "path": ["a", "b", "c"], "heading": 0.0,
                "distance": 7.0, "instructions": ["walk to the kitchen"]}),
            );
            ids.push((format!("{path_id}_0"), *scan));
        }
    }
    std::fs::create_dir_all(dir.join("r2r")).unwrap();
    std::fs::write(dir.join("r2r/R2R_val_unseen.json"), serde_json::to_vec(&items).unwrap()).unwrap();
    ids
}

/// The trajectory of a success (a → c, stops at the goal) or a failure (stays at a, 5 m away).
fn walk(success: bool) -> Vec<&'static str> {
    if success {
        vec!["a", "c"]
    } else {
        vec!["a"]
    }
}

fn submission(path: &Path, episodes: &[(String, bool)]) {
    let v: Vec<Value> = episodes
        .iter()
        .map(|(id, ok)| {
            json!({"instr_id": id, "trajectory": walk(*ok).iter().map(|v| json!([v, 0.0, 0.0])).collect::<Vec<_>>()})
        })
        .collect();
    std::fs::write(path, serde_json::to_vec(&v).unwrap()).unwrap();
}

fn score(data: &Path, sub: &Path, extra: &[&str]) -> Result<Value, String> {
    let mut args = vec![
        "--data-dir",
        data.to_str().unwrap(),
        "score",
        "--dataset",
        "r2r",
        "--split",
        "val_unseen",
        "--json",
        "--allow-missing",
    ];
    args.extend_from_slice(extra);
    args.push(sub.to_str().unwrap());
    let o = flexvln(&args);
    if o.status.success() {
        Ok(serde_json::from_str(&stdout(&o)).unwrap_or_else(|e| panic!("{e}: {}", stdout(&o))))
    } else {
        assert!(!stderr(&o).contains("panicked"), "{}", stderr(&o));
        Err(stderr(&o))
    }
}

/// A run directory in the format `eval` writes (manifest, episodes, ledger; no metrics.json,
/// so it reads as a run in progress), over the toy split.
fn write_run(dir: &Path, episodes: &[(&str, &str, bool)]) -> PathBuf {
    std::fs::create_dir_all(dir).unwrap();
    let ids: Vec<&str> = episodes.iter().map(|e| e.0).collect();
    std::fs::write(
        dir.join("manifest.json"),
        serde_json::to_vec(&json!({"dataset": "r2r", "split": "val_unseen", "episodes": ids,
            "config_file": "toy.toml", "config": {"perception": {"source": "annotations"}}}))
        .unwrap(),
    )
    .unwrap();
    let mut lines = String::new();
    for (id, scan, ok) in episodes {
        let traj: Vec<Value> = walk(*ok)
            .iter()
            .map(|v| json!({"viewpoint": v, "heading": 0.0, "elevation": 0.0}))
            .collect();
        lines.push_str(
            &json!({"instr_id": id, "scan": scan, "instruction": "walk to the kitchen", "trajectory": traj,
                "plans": [], "planner_calls": 0, "arbitrations": 0, "end_reason": "finished", "error": null,
                "target_phrase": null, "pred_obj_id": null})
            .to_string(),
        );
        lines.push('\n');
    }
    std::fs::write(dir.join("episodes.jsonl"), lines).unwrap();
    std::fs::write(dir.join("ledger.jsonl"), "").unwrap();
    dir.to_path_buf()
}

fn compare(data: &Path, a: &Path, b: &Path, extra: &[&str]) -> Result<Value, String> {
    let mut args = vec![
        "--data-dir",
        data.to_str().unwrap(),
        "compare",
        a.to_str().unwrap(),
        b.to_str().unwrap(),
        "--json",
    ];
    args.extend_from_slice(extra);
    let o = flexvln(&args);
    if o.status.success() {
        Ok(serde_json::from_str(&stdout(&o)).unwrap_or_else(|e| panic!("{e}: {}", stdout(&o))))
    } else {
        assert!(!stderr(&o).contains("panicked"), "{}", stderr(&o));
        Err(stderr(&o))
    }
}

fn metric<'a>(c: &'a Value, key: &str) -> &'a Value {
    c["metrics"]
        .as_array()
        .unwrap()
        .iter()
        .find(|m| m["key"] == key)
        .unwrap_or_else(|| panic!("no {key} in {c}"))
}

#[test]
fn score_gives_every_metric_an_interval_and_the_degenerate_cases_stay_finite() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let ids = toy_split(d, &["toy", "toy2"], 10);
    let sub = d.join("sub.json");

    // All successes over 2 scans × 10 episodes: a point at 100, scans resampled (with a warning).
    submission(&sub, &ids.iter().map(|(i, _)| (i.clone(), true)).collect::<Vec<_>>());
    let m = score(d, &sub, &[]).unwrap();
    assert_eq!(m["sr"], 100.0);
    for key in ["tl", "ne", "sr", "osr", "spl", "ndtw", "sdtw"] {
        let ci = &m["ci"][key];
        assert!(
            ci["lo"].is_number() && ci["hi"].is_number() && ci["se"].is_number(),
            "{key}: {m}"
        );
        assert_eq!(ci["lo"], ci["hi"], "{key}: every episode alike");
        assert_eq!(
            (ci["method"].as_str(), ci["clusters"].as_u64(), ci["episodes"].as_u64()),
            (Some("scans"), Some(2), Some(20))
        );
        assert_eq!(
            (ci["resamples"].as_u64(), ci["seed"].as_u64(), ci["level"].as_f64()),
            (Some(10_000), Some(0), Some(0.95))
        );
    }
    assert_eq!(
        (m["ci"]["sr"]["lo"].as_f64(), m["ci"]["sr"]["se"].as_f64()),
        (Some(100.0), Some(0.0))
    );
    assert!(m["ci"]["sr"]["note"].as_str().unwrap().contains("only 2 scans"), "{m}");
    // The existing fields are unchanged.
    assert_eq!(m["episodes"], 20);
    assert!(m.get("total").is_none(), "every episode scored: no coverage fields");

    // One episode: no spread to estimate.
    submission(&sub, &[(ids[0].0.clone(), true)]);
    let m = score(d, &sub, &[]).unwrap();
    assert_eq!(
        (m["ci"]["sr"]["lo"].as_f64(), m["ci"]["sr"]["hi"].as_f64()),
        (Some(100.0), Some(100.0))
    );
    assert_eq!(m["ci"]["sr"]["method"], "episodes");
    assert!(m["ci"]["sr"]["note"].as_str().unwrap().contains("one episode"), "{m}");

    // One scan, mixed outcomes: episodes are resampled, and the output says why.
    let one: Vec<(String, bool)> = ids[..10]
        .iter()
        .enumerate()
        .map(|(k, (i, _))| (i.clone(), k % 3 == 0))
        .collect();
    submission(&sub, &one);
    let m = score(d, &sub, &[]).unwrap();
    let ci = &m["ci"]["sr"];
    assert_eq!(
        (ci["method"].as_str(), ci["clusters"].as_u64()),
        (Some("episodes"), Some(1))
    );
    assert!(ci["note"].as_str().unwrap().contains("one scan"), "{m}");
    assert!(
        ci["lo"].as_f64().unwrap() < 40.0 && ci["hi"].as_f64().unwrap() > 40.0,
        "{ci}"
    );
    let forced = score(d, &sub, &["--ci", "scans"]).unwrap();
    assert_eq!(forced["ci"]["sr"]["method"], "episodes");
    assert!(forced["ci"]["sr"]["note"]
        .as_str()
        .unwrap()
        .contains("at least 2 scans"));

    // Seeded: the same seed gives the same bytes, another seed other resamples.
    let mixed: Vec<(String, bool)> = ids
        .iter()
        .enumerate()
        .map(|(k, (i, _))| (i.clone(), k % 4 != 1 && k < 15))
        .collect();
    submission(&sub, &mixed);
    let run = |extra: &[&str]| {
        let mut args = vec![
            "--data-dir",
            d.to_str().unwrap(),
            "score",
            "--dataset",
            "r2r",
            "--split",
            "val_unseen",
            "--json",
        ];
        args.extend_from_slice(extra);
        args.push(sub.to_str().unwrap());
        stdout(&flexvln(&args))
    };
    assert_eq!(run(&[]), run(&[]));
    assert_eq!(run(&["--ci-seed", "3"]), run(&["--ci-seed", "3"]));
    let (a, b): (Value, Value) = (
        serde_json::from_str(&run(&["--ci", "episodes"])).unwrap(),
        serde_json::from_str(&run(&["--ci", "episodes", "--ci-seed", "3"])).unwrap(),
    );
    assert_ne!(a["ci"]["sr"]["se"], b["ci"]["sr"]["se"]);
    assert_eq!(b["ci"]["sr"]["seed"], 3);
    assert!(a["ci"]["sr"]["note"].as_str().unwrap().contains("ignores"), "{a}");

    // The table prints them, one line per metric.
    let o = flexvln(&[
        "--data-dir",
        d.to_str().unwrap(),
        "score",
        "--dataset",
        "r2r",
        "--split",
        "val_unseen",
        sub.to_str().unwrap(),
    ]);
    let text = stdout(&o);
    assert!(
        text.contains("95 % intervals (95 % bootstrap over 2 scans (20 episodes), 10000 resamples, seed 0):"),
        "{text}"
    );
    let m: Value = serde_json::from_str(&run(&[])).unwrap();
    let sr_line = text.lines().find(|l| l.trim_start().starts_with("SR ")).unwrap();
    let expected = format!(
        "{:.2}  [{:.2}, {:.2}]",
        m["sr"].as_f64().unwrap(),
        m["ci"]["sr"]["lo"].as_f64().unwrap(),
        m["ci"]["sr"]["hi"].as_f64().unwrap()
    );
    assert!(sr_line.ends_with(&expected), "{sr_line} vs {expected}");
    assert!(text.contains("note: only 2 scans"), "{text}");

    // Bad options are errors, not panics.
    for bad in [&["--resamples", "5"][..], &["--resamples", "x"], &["--ci", "clusters"]] {
        let e = score(d, &sub, bad).unwrap_err();
        assert!(e.contains("resamples") || e.contains("--ci"), "{bad:?}: {e}");
    }
}

#[test]
fn compare_pairs_common_episodes_refuses_disjoint_runs_and_finds_no_difference_between_identical_ones() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let ids = toy_split(d, &["toy", "toy2"], 10);
    let eps = |f: &dyn Fn(usize) -> bool, range: std::ops::Range<usize>| -> Vec<(&str, &str, bool)> {
        range.map(|k| (ids[k].0.as_str(), ids[k].1, f(k))).collect()
    };
    let a = write_run(&d.join("runs/a"), &eps(&|_| false, 0..20));
    let b = write_run(&d.join("runs/b"), &eps(&|_| true, 0..20));

    // Identical runs: nothing differs, nothing is significant.
    let c = compare(d, &a, &a, &[]).unwrap();
    assert_eq!(
        (c["common"].as_u64(), c["only_a"].as_u64(), c["only_b"].as_u64()),
        (Some(20), Some(0), Some(0))
    );
    for m in c["metrics"].as_array().unwrap() {
        assert_eq!(
            (m["diff"].as_f64(), m["lo"].as_f64(), m["hi"].as_f64()),
            (Some(0.0), Some(0.0), Some(0.0)),
            "{m}"
        );
        assert_eq!(m["p"], 1.0, "{m}");
        assert_eq!(m["p_scans"], 1.0, "{m}");
        assert_eq!(m["significant"], false);
    }
    assert_eq!(metric(&c, "sr")["discordant"], json!({"a_only": 0, "b_only": 0}));
    assert!(
        c["notes"]
            .as_array()
            .unwrap()
            .iter()
            .any(|n| n.as_str().unwrap().contains("partial run")),
        "{c}"
    );

    // Every episode flips: McNemar's p is 2/2^20; but two scans cannot show a difference
    // (the scan-level test's smallest p is 2/4), so it is not marked significant.
    let c = compare(d, &a, &b, &[]).unwrap();
    let sr = metric(&c, "sr");
    assert_eq!(
        (sr["a"].as_f64(), sr["b"].as_f64(), sr["diff"].as_f64()),
        (Some(0.0), Some(100.0), Some(100.0))
    );
    assert_eq!(sr["discordant"], json!({"a_only": 0, "b_only": 20}));
    assert_eq!(sr["test"], "mcnemar_exact");
    assert!((sr["p"].as_f64().unwrap() - 2.0 / 1_048_576.0).abs() < 1e-18, "{sr}");
    assert_eq!((sr["lo"].as_f64(), sr["hi"].as_f64()), (Some(100.0), Some(100.0)));
    assert_eq!(sr["p_scans"], 0.5);
    assert_eq!(sr["significant"], false);
    assert_eq!(metric(&c, "ndtw")["test"], "sign_flip");
    assert_eq!(c["method"], "scans");
    // Resampling episodes (as if independent) it is.
    let e = compare(d, &a, &b, &["--ci", "episodes"]).unwrap();
    assert_eq!(metric(&e, "sr")["significant"], true);
    assert!(metric(&e, "sr").get("p_scans").is_none());

    // Partly overlapping runs: the common episodes only, with the counts.
    let part = write_run(&d.join("runs/part"), &eps(&|k| k % 2 == 0, 5..13));
    let c = compare(d, &a, &part, &[]).unwrap();
    assert_eq!(
        (c["common"].as_u64(), c["only_a"].as_u64(), c["only_b"].as_u64()),
        (Some(8), Some(12), Some(0))
    );
    assert_eq!(metric(&c, "sr")["discordant"], json!({"a_only": 0, "b_only": 4}));
    let text = stdout(&flexvln(&[
        "--data-dir",
        d.to_str().unwrap(),
        "compare",
        a.to_str().unwrap(),
        part.to_str().unwrap(),
    ]));
    assert!(
        text.contains("8 common episodes from 2 scans (12 only in A, 0 only in B)"),
        "{text}"
    );
    assert!(text.contains("McNemar (exact) 4:0"), "{text}");

    // No common episodes: refused, with the counts.
    let left = write_run(&d.join("runs/left"), &eps(&|_| true, 0..3));
    let right = write_run(&d.join("runs/right"), &eps(&|_| true, 10..12));
    let e = compare(d, &left, &right, &[]).unwrap_err();
    assert!(e.contains("share no scored episodes (3 only in"), "{e}");
    assert!(e.contains("2 only in"), "{e}");
    // Another split: refused.
    let other = write_run(&d.join("runs/other"), &eps(&|_| true, 0..3));
    let mut m: Value = serde_json::from_slice(&std::fs::read(other.join("manifest.json")).unwrap()).unwrap();
    m["split"] = "val_seen".into();
    std::fs::write(other.join("manifest.json"), m.to_string()).unwrap();
    std::fs::write(d.join("r2r/R2R_val_seen.json"), "[]").unwrap();
    let e = compare(d, &left, &other, &[]).unwrap_err();
    assert!(e.contains("one dataset and split"), "{e}");
    // Not a run directory: an error naming it.
    let e = compare(d, &left, &d.join("nowhere"), &[]).unwrap_err();
    assert!(e.contains("nowhere"), "{e}");
}

#[test]
fn the_report_shows_intervals_under_each_run_and_a_paired_section_for_runs_sharing_episodes() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let ids = toy_split(d, &["toy", "toy2", "toy3"], 6);
    let eps = |f: &dyn Fn(usize) -> bool, range: std::ops::Range<usize>| -> Vec<(&str, &str, bool)> {
        range.map(|k| (ids[k].0.as_str(), ids[k].1, f(k))).collect()
    };
    let a = write_run(&d.join("a"), &eps(&|k| k % 3 == 0, 0..18));
    let b = write_run(&d.join("b"), &eps(&|k| k % 2 == 0, 0..18));
    let page = d.join("out/report.html");
    let o = flexvln(&[
        "--data-dir",
        d.to_str().unwrap(),
        "report",
        a.to_str().unwrap(),
        b.to_str().unwrap(),
        "--out",
        page.to_str().unwrap(),
        "--plots",
        "0",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let md = std::fs::read_to_string(page.with_extension("md")).unwrap();
    let html = std::fs::read_to_string(&page).unwrap();
    // Under each run's row, its intervals, as `score` computes them.
    let table = md.split("### R2R val_unseen\n").nth(1).unwrap();
    let ci_rows: Vec<&str> = table
        .lines()
        .filter(|l| l.starts_with("| ↳ 95 % CI | bootstrap over 3 scans |"))
        .collect();
    assert_eq!(ci_rows.len(), 2, "{table}");
    let sub = d.join("a_sub.json");
    submission(
        &sub,
        &eps(&|k| k % 3 == 0, 0..18)
            .iter()
            .map(|(i, _, ok)| (i.to_string(), *ok))
            .collect::<Vec<_>>(),
    );
    let m = score(d, &sub, &[]).unwrap();
    let sr = &m["ci"]["sr"];
    let cell = format!("[{:.2}, {:.2}]", sr["lo"].as_f64().unwrap(), sr["hi"].as_f64().unwrap());
    // The SR interval sits under the header's SR column (whatever lead columns come first).
    let split_row = |l: &str| {
        l.trim_matches('|')
            .split(" | ")
            .map(str::trim)
            .map(String::from)
            .collect::<Vec<_>>()
    };
    let header = split_row(table.lines().find(|l| l.starts_with("| Run |")).unwrap());
    let cells = split_row(ci_rows[0]);
    assert_eq!(cells.len(), header.len(), "{}", ci_rows[0]);
    let sr_col = header.iter().position(|h| h == "SR↑").unwrap();
    assert_eq!(cells[sr_col], cell, "{}", ci_rows[0]);
    assert!(table.contains("↳ 95 % CI: percentile bootstrap"), "{table}");
    // The paired section: b against a (the first run given), one row per metric.
    let pairs = md
        .split("## Paired comparisons")
        .nth(1)
        .unwrap_or_else(|| panic!("{md}"));
    let c = compare(d, &a, &b, &[]).unwrap();
    let sr = metric(&c, "sr");
    let row = pairs
        .lines()
        .find(|l| l.starts_with("| b | 18 / 0 / 0 | SR |"))
        .unwrap_or_else(|| panic!("{pairs}"));
    assert!(row.contains(&format!("{:+.2}", sr["diff"].as_f64().unwrap())), "{row}");
    assert!(
        row.contains(&format!(
            "[{:+.2}, {:+.2}]",
            sr["lo"].as_f64().unwrap(),
            sr["hi"].as_f64().unwrap()
        )),
        "{row}"
    );
    assert!(html.contains("id=\"compare-r2r-val_unseen\""));

    // A report of one run has no paired section.
    let o = flexvln(&[
        "--data-dir",
        d.to_str().unwrap(),
        "report",
        a.to_str().unwrap(),
        "--out",
        page.to_str().unwrap(),
        "--plots",
        "0",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let md = std::fs::read_to_string(page.with_extension("md")).unwrap();
    assert!(!md.contains("Paired comparisons"), "{md}");
    assert!(md.contains("| ↳ 95 % CI |"));
    // Runs that share no episodes are named in a note, not compared.
    let far = write_run(&d.join("far"), &[(ids[17].0.as_str(), ids[17].1, true)]);
    let near = write_run(&d.join("near"), &[(ids[0].0.as_str(), ids[0].1, true)]);
    let o = flexvln(&[
        "--data-dir",
        d.to_str().unwrap(),
        "report",
        near.to_str().unwrap(),
        far.to_str().unwrap(),
        "--out",
        page.to_str().unwrap(),
        "--plots",
        "0",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let md = std::fs::read_to_string(page.with_extension("md")).unwrap();
    assert!(
        md.contains(
            "far is not compared: `near` and `far` share no scored episodes (1 only in `near`, 1 only in `far`)"
        ),
        "{md}"
    );
}

#[test]
fn a_sweep_base_must_name_one_of_its_runs() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    toy_split(d, &["toy"], 2);
    std::fs::write(
        d.join("exp.toml"),
        "[run]\ndataset = \"r2r\"\nsplit = \"val_unseen\"\nmode = \"follower\"\n[follower]\nmodels = [\"builtin:keyword-direction\"]\nensemble = \"summed\"\n[locator]\nranker = \"none\"\n",
    )
    .unwrap();
    let runs = "[[runs]]\nconfig = \"exp.toml\"\nname = \"one\"\n[[runs]]\nconfig = \"exp.toml\"\nname = \"two\"\n";
    std::fs::write(d.join("bad.toml"), format!("[sweep]\nbase = \"three\"\n{runs}")).unwrap();
    std::fs::write(d.join("good.toml"), format!("[sweep]\nbase = \"one\"\n{runs}")).unwrap();
    let dry = |file: &str, extra: &[&str]| {
        let mut args = vec!["--data-dir", d.to_str().unwrap(), "sweep"];
        let f = d.join(file);
        args.push(f.to_str().unwrap());
        args.extend_from_slice(&["--dry-run", "--out"]);
        let out = d.join("sw");
        args.push(out.to_str().unwrap());
        args.extend_from_slice(extra);
        flexvln(&args)
    };
    let o = dry("bad.toml", &[]);
    assert!(!o.status.success());
    assert!(
        stderr(&o).contains("sweep.base: `three` is not a run of this sweep (its runs: one, two)"),
        "{}",
        stderr(&o)
    );
    assert!(
        dry("good.toml", &[]).status.success(),
        "{}",
        stderr(&dry("good.toml", &[]))
    );
    let o = dry("good.toml", &["--base", "nope"]);
    assert!(!o.status.success());
    assert!(
        stderr(&o).contains("--base: `nope` is not a run of this sweep"),
        "{}",
        stderr(&o)
    );
    assert!(dry("good.toml", &["--base", "two"]).status.success());
}

// ---------------------------------------------------------------------------------------
// Against numpy and scipy, on real runs.

/// The independent implementations: numpy's bootstrap with its own generator, scipy's
/// binomial and permutation tests. Reads a run's per-episode metrics (`score
/// --per-episode`) and its episodes.jsonl (for the scans).
const REFERENCE_PY: &str = r#"
import json, sys
import numpy as np
from scipy import stats

PCT = {"sr", "osr", "spl", "ndtw", "sdtw", "rgs", "rgspl"}
BINARY = {"sr", "osr", "rgs"}
R = int(sys.argv[2])
rng = np.random.default_rng(12345)

def load(per_episode, episodes_jsonl):
    scans = {}
    with open(episodes_jsonl) as f:
        for line in f:
            if line.strip():
                r = json.loads(line)
                scans[r["instr_id"]] = r["scan"]
    with open(per_episode) as f:
        rows = [json.loads(l) for l in f if l.strip()]
    return rows, [scans[r["instr_id"]] for r in rows]

def replicates(values, scans, method):
    values = np.asarray(values, dtype=float)
    out = np.empty(R)
    if method == "scans":
        names = sorted(set(scans))
        ix = np.array([names.index(s) for s in scans])
        sums = np.bincount(ix, weights=values, minlength=len(names))
        counts = np.bincount(ix, minlength=len(names)).astype(float)
        for s in range(0, R, 20000):
            k = min(20000, R - s)
            d = rng.integers(0, len(names), size=(k, len(names)))
            out[s:s + k] = sums[d].sum(axis=1) / counts[d].sum(axis=1)
    else:
        n = len(values)
        for s in range(0, R, 2000):
            k = min(2000, R - s)
            d = rng.integers(0, n, size=(k, n))
            out[s:s + k] = values[d].mean(axis=1)
    return out

def interval(values, scans, method, scale):
    r = replicates(values, scans, method) * scale
    lo, hi = np.percentile(r, [2.5, 97.5])
    return {"lo": float(lo), "hi": float(hi), "se": float(r.std(ddof=1)), "mean": float(np.mean(values) * scale)}

def keys(rows):
    return [k for k in rows[0] if k != "instr_id"]

def sign_flip(d):
    d = np.asarray(d, dtype=float)
    nz = d[d != 0]
    if len(nz) == 0:
        return 1.0, True
    stat = lambda x, axis: np.mean(x, axis=axis)
    if len(nz) <= 16:
        res = stats.permutation_test((nz,), stat, permutation_type="samples", n_resamples=np.inf, vectorized=True)
        return float(res.pvalue), True
    res = stats.permutation_test((d,), stat, permutation_type="samples", n_resamples=R, vectorized=True, random_state=rng)
    return float(res.pvalue), False

cmd = sys.argv[1]
if cmd == "ci":
    rows, scans = load(sys.argv[4], sys.argv[5])
    method = sys.argv[3]
    out = {k: interval([r[k] for r in rows], scans, method, 100.0 if k in PCT else 1.0) for k in keys(rows)}
    print(json.dumps(out))
elif cmd == "compare":
    method = sys.argv[3]
    ra, sa = load(sys.argv[4], sys.argv[5])
    rb, _ = load(sys.argv[6], sys.argv[7])
    b_by = {r["instr_id"]: r for r in rb}
    pairs = [(r, b_by[r["instr_id"]], s) for r, s in zip(ra, sa) if r["instr_id"] in b_by]
    scans = [s for _, _, s in pairs]
    out = {"common": len(pairs), "only_a": len(ra) - len(pairs), "only_b": len(rb) - len(pairs), "metrics": {}}
    for k in [k for k in keys(ra) if k in rb[0]]:
        scale = 100.0 if k in PCT else 1.0
        d = np.array([b[k] - a[k] for a, b, _ in pairs])
        m = interval(d, scans, method, scale)
        m["a"] = float(np.mean([a[k] for a, _, _ in pairs]) * scale)
        m["b"] = float(np.mean([b[k] for _, b, _ in pairs]) * scale)
        if k in BINARY:
            b_only, a_only = int((d > 0).sum()), int((d < 0).sum())
            m["discordant"] = {"a_only": a_only, "b_only": b_only}
            m["p"] = float(stats.binomtest(b_only, b_only + a_only, 0.5).pvalue) if b_only + a_only else 1.0
            m["p_exact"] = True
        else:
            m["p"], m["p_exact"] = sign_flip(d)
        if method == "scans":
            names = sorted(set(scans))
            sums = np.array([d[[s == n for s in scans]].sum() for n in names])
            m["p_scans"] = sign_flip(sums)[0]
        out["metrics"][k] = m
    print(json.dumps(out))
"#;

fn reference(py: &str, script: &Path, args: &[&str]) -> Value {
    let o = std::process::Command::new(py)
        .arg(script)
        .args(args)
        .output()
        .expect("run python");
    assert!(
        o.status.success(),
        "reference script failed: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    serde_json::from_slice(&o.stdout).unwrap()
}

/// How far apart two Monte-Carlo bootstrap quantiles may be: one step of a 0/1 metric's
/// grid (100/N points: a mean of 0/1 values only takes those, and where the 2.5 % point falls
/// near a step two generators can land on either side), else a tenth of a standard error
/// (the quantiles' Monte-Carlo error is about a fiftieth with these resamples).
fn tolerance(key: &str, n: usize, se: f64) -> f64 {
    if ["sr", "osr", "rgs"].contains(&key) {
        1.02 * 100.0 / n as f64
    } else {
        0.1 * se + 1e-9
    }
}

thread_local! {
    /// The largest |ours − numpy| / tolerance seen (printed: how much room the checks leave).
    static WORST: std::cell::Cell<[f64; 2]> = const { std::cell::Cell::new([0.0; 2]) };
}

fn close_interval(what: &str, ours: &Value, theirs: &Value, key: &str, n: usize) {
    let g = |v: &Value, f: &str| v[f].as_f64().unwrap_or_else(|| panic!("{what}: no {f} in {v}"));
    let se = g(theirs, "se");
    let tol = tolerance(key, n, se);
    for f in ["lo", "hi"] {
        let k = usize::from(!["sr", "osr", "rgs"].contains(&key));
        WORST.with(|w| {
            let mut v = w.get();
            v[k] = v[k].max((g(ours, f) - g(theirs, f)).abs() / tol);
            w.set(v)
        });
        assert!(
            (g(ours, f) - g(theirs, f)).abs() <= tol,
            "{what} {key}.{f}: ours {} numpy {} (tolerance {tol}): {ours} vs {theirs}",
            g(ours, f),
            g(theirs, f)
        );
    }
    assert!(
        (g(ours, "se") - se).abs() <= 0.02 * se + 1e-9,
        "{what} {key}.se: ours {} numpy {se}",
        g(ours, "se")
    );
}

#[test]
#[ignore = "needs the shared data, the trained followers (ORT_DYLIB_PATH, models), numpy and scipy: run scripts/test.sh"]
fn intervals_and_tests_agree_with_numpy_and_scipy_on_real_follower_runs() {
    let data = shared_data();
    ort_ready();
    let py = python(&["numpy", "scipy"]);
    let started = std::time::Instant::now();
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let script = d.join("reference.py");
    std::fs::write(&script, REFERENCE_PY).unwrap();
    let configs = Path::new(env!("CARGO_MANIFEST_DIR")).join("configs");
    let cfg = |name: &str| configs.join(name).display().to_string();
    // One sweep, one process: REVERIE's ablation split with the ensemble (the base) and one
    // follower; R2R and CVDN-target pairs, which the base cannot be compared with.
    let keyword = d.join("keyword.toml");
    std::fs::write(
        &keyword,
        "[run]\ndataset = \"r2r\"\nsplit = \"val_unseen\"\nmode = \"follower\"\nmax_steps = 15\n[follower]\nmodels = [\"builtin:keyword-objects\"]\nensemble = \"summed\"\n[locator]\nranker = \"none\"\n",
    )
    .unwrap();
    let sweep = d.join("sweep.toml");
    std::fs::write(
        &sweep,
        format!(
            "[sweep]\nname = \"stats\"\nbase = \"ens\"\n[set]\n\"run.subset\" = \"ablation100\"\n\
             [[runs]]\nconfig = \"{}\"\nname = \"ens\"\n\
             [[runs]]\nconfig = \"{}\"\nname = \"topo\"\n\
             [[runs]]\nconfig = \"{}\"\nname = \"r2r_ens\"\n\
             [[runs]]\nconfig = \"{}\"\nname = \"r2r_kw\"\n\
             [[runs]]\nconfig = \"{}\"\nname = \"cvdn_ens\"\nset = {{ \"run.dataset\" = \"cvdn\" }}\n\
             [[runs]]\nconfig = \"{}\"\nname = \"cvdn_kw\"\nset = {{ \"run.dataset\" = \"cvdn\" }}\n",
            cfg("follower_reverie_ablation100_high.toml"),
            cfg("follower_reverie_val_unseen_high_topo.toml"),
            cfg("follower_r2r_val_unseen.toml"),
            keyword.display(),
            cfg("follower_r2r_val_unseen.toml"),
            keyword.display(),
        ),
    )
    .unwrap();
    let out = d.join("sweep");
    let dd = data.to_str().unwrap();
    let o = flexvln(&[
        "--data-dir",
        dd,
        "sweep",
        sweep.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}\n{}", stdout(&o), stderr(&o));
    let table = stdout(&o);
    assert!(table.contains("differences to base `ens`"), "{table}");
    eprintln!("sweep done: {:?}", started.elapsed());
    let summary: Value = serde_json::from_slice(&std::fs::read(out.join("summary.json")).unwrap()).unwrap();
    assert_eq!(summary["base"], "ens");
    let row = |name: &str| {
        summary["rows"]
            .as_array()
            .unwrap()
            .iter()
            .find(|r| r["name"] == name)
            .unwrap()
            .clone()
    };
    assert!(
        row("ens").get("vs_base").is_none(),
        "the base is not compared with itself"
    );
    assert!(
        row("r2r_ens")["vs_base"]["error"]
            .as_str()
            .unwrap()
            .contains("one dataset and split"),
        "{}",
        row("r2r_ens")
    );

    // Per run: its per-episode metrics, as score writes them (once).
    let per_episode = |run: &str, dataset: &str| -> PathBuf {
        let p = d.join(format!("{run}.jsonl"));
        if p.is_file() {
            return p;
        }
        let o = flexvln(&[
            "--data-dir",
            dd,
            "score",
            "--dataset",
            dataset,
            "--split",
            "val_unseen",
            "--allow-missing",
            "--json",
            "--per-episode",
            p.to_str().unwrap(),
            out.join(run).join("submission.json").to_str().unwrap(),
        ]);
        assert!(o.status.success(), "{}", stderr(&o));
        p
    };
    let episodes = |run: &str| out.join(run).join("episodes.jsonl").display().to_string();

    // 1. score's intervals, both schemes, against numpy's.
    for (run, dataset) in [("ens", "reverie"), ("r2r_ens", "r2r"), ("cvdn_ens", "cvdn")] {
        let rows = per_episode(run, dataset);
        for method in ["scans", "episodes"] {
            let o = flexvln(&[
                "--data-dir",
                dd,
                "score",
                "--dataset",
                dataset,
                "--split",
                "val_unseen",
                "--allow-missing",
                "--json",
                "--ci",
                method,
                "--resamples",
                "100000",
                out.join(run).join("submission.json").to_str().unwrap(),
            ]);
            assert!(o.status.success(), "{}", stderr(&o));
            let ours: Value = serde_json::from_str(&stdout(&o)).unwrap();
            let theirs = reference(
                &py,
                &script,
                &["ci", "200000", method, rows.to_str().unwrap(), &episodes(run)],
            );
            let keys: Vec<&String> = theirs.as_object().unwrap().keys().collect();
            assert!(keys.len() >= 2, "{theirs}");
            for key in keys {
                let c = &ours["ci"][key];
                assert_eq!(c["method"], method, "{run} {key}");
                assert_eq!(c["clusters"], 10, "the ablation split's 10 scans");
                assert!((ours[key].as_f64().unwrap() - theirs[key]["mean"].as_f64().unwrap()).abs() < 1e-9);
                close_interval(&format!("{run} score --ci {method}"), c, &theirs[key], key, 100);
            }
        }
    }

    eprintln!("score checks done: {:?}", started.elapsed());
    // 2. compare's differences, intervals and tests against numpy's and scipy's.
    let pairs = [
        ("ens", "topo", "reverie"),
        ("r2r_ens", "r2r_kw", "r2r"),
        ("cvdn_ens", "cvdn_kw", "cvdn"),
    ];
    let mut seen_tests = std::collections::BTreeSet::new();
    for (a, b, dataset) in pairs {
        let (ra, rb) = (per_episode(a, dataset), per_episode(b, dataset));
        for method in ["scans", "episodes"] {
            let ours = compare(
                &data,
                &out.join(a),
                &out.join(b),
                &["--ci", method, "--resamples", "50000"],
            )
            .unwrap();
            let theirs = reference(
                &py,
                &script,
                &[
                    "compare",
                    "100000",
                    method,
                    ra.to_str().unwrap(),
                    &episodes(a),
                    rb.to_str().unwrap(),
                    &episodes(b),
                ],
            );
            for f in ["common", "only_a", "only_b"] {
                assert_eq!(ours[f], theirs[f], "{a}/{b} {f}");
            }
            assert_eq!(ours["common"], 100);
            for (key, t) in theirs["metrics"].as_object().unwrap() {
                let m = metric(&ours, key);
                let what = format!("compare {a} {b} --ci {method} {key}");
                for f in ["a", "b"] {
                    assert!(
                        (m[f].as_f64().unwrap() - t[f].as_f64().unwrap()).abs() < 1e-9,
                        "{what}: {m} vs {t}"
                    );
                }
                close_interval(&what, m, t, key, 100);
                let (p, tp) = (m["p"].as_f64().unwrap(), t["p"].as_f64().unwrap());
                assert_eq!(m["p_exact"], t["p_exact"], "{what}");
                if m["p_exact"] == true {
                    // McNemar against scipy.stats.binomtest; exact sign flips against scipy's
                    // exact permutation test.
                    assert!((p - tp).abs() <= 1e-9 * tp.max(1e-300), "{what}: p ours {p} scipy {tp}");
                } else {
                    assert!((p - tp).abs() <= 0.015, "{what}: p ours {p} scipy (Monte Carlo) {tp}");
                }
                if let Some(d) = t.get("discordant") {
                    assert_eq!(&m["discordant"], d, "{what}");
                    assert_eq!(m["test"], "mcnemar_exact");
                } else {
                    assert_eq!(m["test"], "sign_flip");
                }
                seen_tests.insert(format!("{}/{}", m["test"], m["p_exact"]));
                match method {
                    "scans" => {
                        let (ps, tps) = (m["p_scans"].as_f64().unwrap(), t["p_scans"].as_f64().unwrap());
                        assert!(
                            (ps - tps).abs() < 1e-9,
                            "{what}: p_scans ours {ps} scipy (exact, 10 scans) {tps}"
                        );
                    }
                    _ => assert!(m.get("p_scans").is_none()),
                }
                let level_p = m.get("p_scans").and_then(Value::as_f64).unwrap_or(p);
                let excl = m["lo"].as_f64().unwrap() > 0.0 || m["hi"].as_f64().unwrap() < 0.0;
                assert_eq!(m["significant"], excl && level_p < 0.05, "{what}");
            }
        }
    }
    for t in ["\"mcnemar_exact\"/true", "\"sign_flip\"/false"] {
        assert!(seen_tests.contains(t), "the runs exercise {t}: {seen_tests:?}");
    }

    let w = WORST.with(|w| w.get());
    eprintln!(
        "largest bootstrap-quantile gap to numpy, as a share of the tolerance: {:.2} (0/1 metrics: one grid step), {:.2} (the others: 0.1 se); {:?}",
        w[0],
        w[1],
        started.elapsed()
    );

    // 3. The sweep's marks are compare's (default options).
    let c = compare(&data, &out.join("ens"), &out.join("topo"), &[]).unwrap();
    assert_eq!(row("topo")["vs_base"]["metrics"], c["metrics"]);
    assert_eq!(row("topo")["vs_base"]["method"], "scans");
}
