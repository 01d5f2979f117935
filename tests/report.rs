//! `flexvln report`: a real run (eval against the loopback mock) reported and loaded in a
//! real headless Chromium; partial, stale and damaged run directories; bad input.

use serde_json::{json, Value};
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

use flexvln::llm::mock::{MockConfig, MockServer, Responder};
use flexvln::report::plot::{AGENT_COLOUR, GT_COLOUR};

use crate::support::{flexvln, shared_data, stderr, stdout};

/// The Chromium to test with: `FLEXVLN_CHROMIUM`, else the first of the usual names on PATH.
/// Its absence fails the test: the page must really be loaded.
fn chromium() -> PathBuf {
    if let Some(p) = std::env::var_os("FLEXVLN_CHROMIUM") {
        let p = PathBuf::from(p);
        assert!(
            p.is_file(),
            "FLEXVLN_CHROMIUM={} is not a file: point it at a Chromium, or unset it to use `chromium` from PATH",
            p.display()
        );
        return p;
    }
    let path = std::env::var_os("PATH").unwrap_or_default();
    for name in ["chromium", "chromium-browser", "google-chrome", "google-chrome-stable"] {
        for dir in std::env::split_paths(&path) {
            let p = dir.join(name);
            if p.is_file() {
                return p;
            }
        }
    }
    panic!(
        "the report test loads the page in a headless Chromium, and none was found on PATH (chromium, chromium-browser, google-chrome): \
         install it with `sudo apt-get install -y chromium` (scripts/test.sh does this), or point FLEXVLN_CHROMIUM at one"
    );
}

/// Run headless Chromium on `url` with the given extra flags (a fresh profile, no network
/// services), killing it after 90 s.
fn headless(url: &str, extra: &[&str]) -> Output {
    let profile = tempfile::tempdir().unwrap();
    let mut child = Command::new(chromium())
        .args([
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--disable-quic",
            "--no-first-run",
            "--disable-background-networking",
            "--disable-component-update",
            "--disable-sync",
            "--hide-scrollbars",
        ])
        .arg(format!("--user-data-dir={}", profile.path().display()))
        .args(extra)
        .arg(url)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("start chromium");
    // Drain the pipes while waiting, so that a chatty browser cannot block on them.
    let mut out = child.stdout.take().unwrap();
    let mut err = child.stderr.take().unwrap();
    let t_out = std::thread::spawn(move || {
        let mut v = Vec::new();
        std::io::Read::read_to_end(&mut out, &mut v).ok();
        v
    });
    let t_err = std::thread::spawn(move || {
        let mut v = Vec::new();
        std::io::Read::read_to_end(&mut err, &mut v).ok();
        v
    });
    let started = Instant::now();
    let status = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break s;
        }
        if started.elapsed() > Duration::from_secs(90) {
            child.kill().ok();
            panic!("chromium did not finish within 90 s on {url}");
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    Output {
        status,
        stdout: t_out.join().unwrap(),
        stderr: t_err.join().unwrap(),
    }
}

/// What the page's self-test wrote into `<body data-selftest>`, from a `--dump-dom`.
fn selftest(page: &Path) -> Value {
    let o = headless(&format!("file://{}#selftest", page.display()), &["--dump-dom"]);
    assert!(o.status.success(), "chromium --dump-dom failed: {}", stderr(&o));
    let dom = stdout(&o);
    let attr = dom.split("data-selftest=\"").nth(1).unwrap_or_else(|| {
        panic!(
            "the page's self-test did not run (a script error before it?): {}",
            &dom[..dom.len().min(2000)]
        )
    });
    let raw = attr
        .split('"')
        .next()
        .unwrap()
        .replace("&quot;", "\"")
        .replace("&lt;", "<")
        .replace("&gt;", ">")
        .replace("&amp;", "&");
    serde_json::from_str(&raw).unwrap_or_else(|e| panic!("{e}: {raw}"))
}

/// Answers as `mock-server --flexvln` does, except that the verifier rejects guidances
/// towards "the next room", so some episodes run into their planner budget with infeasible
/// guidances on record.
fn picky(body: &Value) -> String {
    let system = body["messages"][0]["content"].as_str().unwrap_or("");
    let user = body["messages"][1]["content"].as_str().unwrap_or("");
    if system.contains("navigation guidance can be carried out") && user.contains("next room") {
        return "Feasible: No\nReason: there is no door that way.".into();
    }
    flexvln::agents::flexvln::scripted::reply(body)
}

fn write_config(dir: &Path, url: &str) -> PathBuf {
    let p = dir.join("rvu_mock.toml");
    std::fs::write(
        &p,
        format!(
            "[llm.models.m]\nbase_url = \"{url}\"\nmodel = \"mock-model\"\nprice_input_per_mtok = 0.15\nprice_output_per_mtok = 0.6\n\
             [llm.roles]\nplanner = \"m\"\nverifier = \"m\"\narbiter = \"m\"\nlocator = \"m\"\nperception = \"m\"\n\
             [llm.retry]\nbase_delay_ms = 1\nmax_delay_ms = 5\n[llm.cache]\nmode = \"off\"\n\
             [run]\ndataset = \"reverie\"\nsplit = \"val_unseen\"\nconcurrency = 3\n[planner]\nmax_calls = 6\n[locator]\nranker = \"none\"\n"
        ),
    )
    .unwrap();
    p
}

fn read_json(p: &Path) -> Value {
    serde_json::from_slice(&std::fs::read(p).unwrap()).unwrap()
}

/// The row of run `name` in the Markdown table under `### {title}`, as cells.
fn md_row(md: &str, title: &str, name: &str) -> Vec<String> {
    let table = md
        .split(&format!("### {title}\n"))
        .nth(1)
        .unwrap_or_else(|| panic!("no table {title} in:\n{md}"));
    let line = table
        .lines()
        .find(|l| l.starts_with(&format!("| {name} |")))
        .unwrap_or_else(|| panic!("no row {name} under {title}:\n{table}"));
    line.trim_matches('|')
        .split(" | ")
        .map(|c| c.trim().to_string())
        .collect()
}

#[ignore = "needs the shared data, the models and Chromium: run scripts/test.sh"]
#[test]
fn a_real_run_is_reported_and_the_page_loads_in_headless_chromium_with_its_plots_drawn() {
    // First: a missing browser fails the test with how to install one, data or not.
    let chromium = chromium();
    let data = shared_data();
    let server = MockServer::spawn(MockConfig {
        responder: Responder::from_fn(picky),
        ..Default::default()
    })
    .unwrap();
    let dir = tempfile::tempdir().unwrap();
    let config = write_config(dir.path(), &server.base_url());
    let run = dir.path().join("rvu-mock");
    let d = data.to_str().unwrap();
    let o = flexvln(&[
        "--data-dir",
        d,
        "eval",
        "--config",
        config.to_str().unwrap(),
        "--out",
        run.to_str().unwrap(),
        "--limit",
        "6",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let page = dir.path().join("out/report.html");
    let o = flexvln(&[
        "--data-dir",
        d,
        "report",
        run.to_str().unwrap(),
        "--out",
        page.to_str().unwrap(),
        "--plots",
        "2",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stdout(&o).contains("1 run(s), 6 episodes, "), "{}", stdout(&o));
    let html = std::fs::read_to_string(&page).unwrap();
    let md = std::fs::read_to_string(page.with_extension("md")).unwrap();

    // The tables carry the run's own numbers.
    let metrics = read_json(&run.join("metrics.json"));
    let row = md_row(&md, "REVERIE val_unseen", "rvu-mock");
    assert_eq!(
        row[..6],
        [
            "rvu-mock",
            "flexvln",
            "rvu_mock",
            "mock-model§",
            "annotations (oracle objects, scenes)†",
            "6 [split: 3,521]"
        ]
    );
    assert!(
        md.contains("† Scenes: scene descriptions from CVDN's house regions"),
        "the ground-truth scenes are declared under the table"
    );
    for (cell, key) in row[6..10].iter().zip(["tl", "osr", "sr", "spl"]) {
        assert_eq!(cell, &format!("{:.2}", metrics[key].as_f64().unwrap()), "{key}");
    }
    assert_eq!(
        row[10..],
        ["–", "–"],
        "navigation only (ranker = none): no grounding metrics"
    );
    assert!(
        md.contains("† Objects from REVERIE ground-truth object annotations"),
        "the oracle note is shown"
    );
    // The verifier judged text, not the view's image: labelled in metrics.json and the report.
    assert!(
        metrics["verifier_evidence"]
            .as_str()
            .is_some_and(|n| n.contains("not its image")),
        "{metrics}"
    );
    assert!(
        md.contains("§ Verifier: the verifier judged the text of the chosen view's ground-truth objects"),
        "the text-verifier note is shown"
    );
    let ledger = flexvln::llm::Ledger::read(&run.join("ledger.jsonl")).unwrap();
    let cost = md_row(&md, "LLM cost (the paper's Table XII)", "rvu-mock");
    assert_eq!(
        cost[2],
        flexvln::report::tables::thousands(ledger.len() as u64),
        "LLM calls = ledger records"
    );
    let tokens: u64 = ledger.iter().map(|c| c.prompt_tokens + c.completion_tokens).sum();
    assert_eq!(cost[3], flexvln::report::tables::thousands(tokens));
    assert!(md.contains("| rvu-mock | verifier | mock-model |"), "per-role rows");
    assert!(md.contains("| rvu-mock | m (mock-model) | "), "latency per model");
    // Outcomes: the rejected guidances made some episodes spend their planner budget.
    let outcomes = md.split("### Episode outcomes and failure reasons").nth(1).unwrap();
    let counted: usize = outcomes
        .lines()
        .filter(|l| l.starts_with("| ") && !l.starts_with("| Outcome"))
        .map(|l| {
            l.rsplit(" | ")
                .next()
                .unwrap()
                .split(' ')
                .next()
                .unwrap()
                .parse::<usize>()
                .unwrap()
        })
        .sum();
    assert_eq!(counted, 6, "every episode has one outcome:\n{outcomes}");
    let records: Vec<flexvln::agents::EpisodeRecord> = std::fs::read_to_string(run.join("episodes.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    let budget = records
        .iter()
        .filter(|r| r.end_reason == flexvln::agents::EndReason::PlannerBudget)
        .count();
    if budget > 0 {
        assert!(
            outcomes.contains(&format!("| planner call budget spent (planner_budget) | {budget} (")),
            "{outcomes}"
        );
    }

    // Self-contained: nothing is fetched from anywhere.
    for needle in [
        "src=\"http",
        "href=\"http",
        "src=\"//",
        "href=\"//",
        "@import",
        "url(",
        "<link",
        "<img",
        "<iframe",
    ] {
        assert!(
            !html.contains(needle),
            "the page references an external resource ({needle})"
        );
    }
    let plots = html.matches("<svg class=\"plot\"").count();
    assert!(
        (2..=4).contains(&plots),
        "the first 2 episodes plus up to 2 failed ones: {plots}"
    );
    assert!(html.contains(&format!("data-plots=\"{plots}\"")));
    let infeasible = records
        .iter()
        .flat_map(|r| r.plans.iter())
        .any(|p| p.feasible == Some(false));
    assert!(infeasible, "the picky verifier rejected something");

    // Loaded in a real browser: no error, every plot drew inside its frame.
    let verdict = selftest(&page);
    assert_eq!(verdict["ok"], true, "{verdict}");
    assert_eq!(verdict["svgs"], plots, "{verdict}");
    assert_eq!(verdict["errors"], json!([]), "{verdict}");

    // And as pixels: the screenshot shows the agent's and the ground truth's colours.
    let shot = dir.path().join("shot.png");
    let o = headless(
        &format!("file://{}#selftest", page.display()),
        &[&format!("--screenshot={}", shot.display()), "--window-size=1300,4200"],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    if let Some(keep) = std::env::var_os("FLEXVLN_REPORT_SCREENSHOT") {
        std::fs::copy(&shot, keep).unwrap();
    }
    let img = image::open(&shot).unwrap().to_rgb8();
    let rgb = |hex: &str| -> [u8; 3] {
        let v = u32::from_str_radix(&hex[1..], 16).unwrap();
        [(v >> 16) as u8, (v >> 8) as u8, v as u8]
    };
    let count = |c: [u8; 3]| {
        img.pixels()
            .filter(|p| p.0.iter().zip(c).all(|(a, b)| a.abs_diff(b) <= 6))
            .count()
    };
    let (agent, gt) = (count(rgb(AGENT_COLOUR)), count(rgb(GT_COLOUR)));
    eprintln!("screenshot: {agent} agent and {gt} ground-truth pixels");
    // The legend's swatches are 22 × 6 px of each colour; the plots must add far more.
    assert!(
        agent > 400 && gt > 1000,
        "the plots are not on the screenshot: {agent} agent and {gt} ground-truth pixels (chromium {})",
        chromium.display()
    );

    // The self-test is not blind: a script error and an empty plot are caught.
    let broken = dir.path().join("out/broken.html");
    let bad = html.replacen("<section id=\"plots\">", "<script>window.notAFunction();</script><svg class=\"plot\" id=\"empty\" viewBox=\"0 0 10 10\"></svg><section id=\"plots\">", 1);
    std::fs::write(&broken, bad).unwrap();
    let verdict = selftest(&broken);
    assert_eq!(verdict["ok"], false, "{verdict}");
    let text = verdict.to_string();
    assert!(
        text.contains("notAFunction") && text.contains("empty: nothing drawn") && text.contains("expected"),
        "{verdict}"
    );
}

/// A toy data root: the toy scan and one REVERIE split of three episodes.
fn toy_root(dir: &Path) -> PathBuf {
    let data = dir.join("data");
    crate::support::toy_scan(&data);
    std::fs::create_dir_all(data.join("reverie")).unwrap();
    std::fs::write(
        data.join("reverie/BBoxes.json"),
        r#"{"toy_c": {"7": {"name": "sofa", "visible_pos": [12], "bbox2d": [[0,0,1,1]]}}}"#,
    )
    .unwrap();
    std::fs::write(data.join("reverie/REVERIE_toy.json"), r#"[{"id": "1_7", "scan": "toy", "path": ["a", "b", "c"], "heading": 0.0, "objId": 7, "instructions": ["Find the sofa", "Go to the sofa", "The sofa"]}]"#).unwrap();
    data
}

fn record(id: &str, path: &[&str], end: &str) -> Value {
    let traj: Vec<Value> = path
        .iter()
        .map(|v| json!({"viewpoint": v, "heading": 0.0, "elevation": 0.0}))
        .collect();
    let moves: Vec<Value> = path[1..]
        .iter()
        .map(|v| json!({"to": v, "text": "Go forward", "decided_by": "agreement"}))
        .collect();
    json!({
        "instr_id": id, "scan": "toy", "instruction": "Find the sofa", "trajectory": traj,
        "plans": [{"thought": "t", "direction": "front", "guidance": "Go forward and stop.", "feasible": true, "verdict_reason": "open", "moves": moves, "stopped": true}],
        "planner_calls": 2, "arbitrations": 0, "end_reason": end, "error": if end == "error" { json!("planner: still unusable after 3 ask(s)") } else { Value::Null },
        "target_phrase": null, "pred_obj_id": null, "llm_calls": 3, "tokens": 100, "cost_usd": 0.001
    })
}

fn call(id: &str, role: &str, ms: f64) -> Value {
    json!({"run_id": "r", "episode_id": id, "role": role, "model": "m", "provider_model": "gpt-4o-mini", "prompt_tokens": 100, "completion_tokens": 10,
        "cached_tokens": 0, "attempts": 1, "rate_limited": 0, "reask": 0, "queue_wait_ms": 0.5, "latency_ms": ms, "http_status": 200,
        "cache_hit": false, "cost_usd": 0.0001, "error": null, "ts_ms": 1_700_000_060_000u64})
}

/// A run directory over the toy split: `records` and a ledger; metrics.json when given.
fn toy_run(dir: &Path, name: &str, records: &[Value], metrics: Option<Value>) -> PathBuf {
    let run = dir.join(name);
    std::fs::create_dir_all(&run).unwrap();
    let manifest = json!({
        "config_file": "configs/toy_gpt4o_mini.toml", "dataset": "reverie", "split": "toy",
        "episodes": ["1_7_0", "1_7_1", "1_7_2"], "started_unix_s": 1_700_000_000u64, "git_revision": "0123456789abcdef",
        "models": {"m": {"model": "gpt-4o-mini"}},
        "config": {"llm": {"roles": {"planner": "m", "verifier": "m"}}, "perception": {"source": "annotations"}},
    });
    std::fs::write(run.join("manifest.json"), serde_json::to_vec_pretty(&manifest).unwrap()).unwrap();
    let lines: String = records.iter().map(|r| format!("{r}\n")).collect();
    std::fs::write(run.join("episodes.jsonl"), lines).unwrap();
    let calls: String = records
        .iter()
        .flat_map(|r| {
            [
                call(r["instr_id"].as_str().unwrap(), "planner", 800.0),
                call(r["instr_id"].as_str().unwrap(), "verifier", 200.0),
            ]
        })
        .map(|c| format!("{c}\n"))
        .collect();
    std::fs::write(run.join("ledger.jsonl"), calls).unwrap();
    if let Some(m) = metrics {
        std::fs::write(run.join("metrics.json"), serde_json::to_vec_pretty(&m).unwrap()).unwrap();
    }
    run
}

fn report(data: &Path, runs: &[&Path], out: &Path) -> Output {
    let mut args = vec!["--data-dir".to_string(), data.display().to_string(), "report".into()];
    args.extend(runs.iter().map(|r| r.display().to_string()));
    // The tests write one page again and again: replacing it takes --force.
    args.extend(["--out".into(), out.display().to_string(), "--force".into()]);
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    flexvln(&args)
}

#[test]
fn finished_partial_and_resumed_runs_are_labelled_and_scored_from_their_records() {
    let dir = tempfile::tempdir().unwrap();
    let data = toy_root(dir.path());
    // SR needs the sofa (visible from c) at the end: episode 0 succeeds, 1 stops at b, 2 errs at a.
    let recs = [
        record("1_7_0", &["a", "b", "c"], "finished"),
        record("1_7_1", &["a", "b"], "finished"),
        record("1_7_2", &["a"], "error"),
    ];
    // metrics.json as eval writes it (TL: (7 + 3 + 0) / 3; SR 1/3; SPL: ℓ = d(a, c) = 5 over max(TL, ℓ) = 7).
    let finished_metrics = json!({"dataset": "reverie", "split": "toy", "episodes": 3, "tl": 10.0 / 3.0, "sr": 100.0 / 3.0, "osr": 100.0 / 3.0, "spl": 100.0 * 5.0 / 7.0 / 3.0, "perception_objects": "ground-truth objects (an oracle)"});
    let done = toy_run(dir.path(), "done", &recs, Some(finished_metrics.clone()));
    // In progress: two records, no metrics.json, a torn last line being written.
    let partial = toy_run(dir.path(), "partial", &recs[..2], None);
    let mut f = std::fs::OpenOptions::new()
        .append(true)
        .open(partial.join("episodes.jsonl"))
        .unwrap();
    std::io::Write::write_all(&mut f, b"{\"instr_id\": \"1_7_2\", \"sc").unwrap();
    let before = std::fs::read(partial.join("episodes.jsonl")).unwrap();
    // Resumed after a fatal stop: metrics.json counts one episode, the records are two.
    let resumed = toy_run(
        dir.path(),
        "resumed",
        &recs[1..],
        Some(json!({"dataset": "reverie", "split": "toy", "episodes": 1, "tl": 99.0})),
    );
    let out = dir.path().join("r/report.html");
    let o = report(&data, &[&done, &partial, &resumed], &out);
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(
        std::fs::read(partial.join("episodes.jsonl")).unwrap(),
        before,
        "a report never touches a run's files"
    );
    let md = std::fs::read_to_string(out.with_extension("md")).unwrap();
    let row = md_row(&md, "REVERIE toy", "done");
    assert_eq!(
        row[1..],
        [
            "flexvln",
            "toy_gpt4o_mini",
            "gpt-4o-mini",
            "annotations (oracle objects)†",
            "3",
            "3.33",
            "33.33",
            "33.33",
            "23.81",
            "–",
            "–"
        ]
    );
    let row = md_row(&md, "REVERIE toy", "partial");
    // Recomputed per episode from the two whole records: TL (7 + 3) / 2, SR 1/2, SPL 5/7/2.
    assert_eq!(row[5..10], ["2 of 3 (partial)", "5.00", "50.00", "50.00", "35.71"]);
    let row = md_row(&md, "REVERIE toy", "resumed");
    assert_eq!(
        row[5..7],
        ["2 of 3 (partial)", "1.50"],
        "the stale metrics.json (TL 99) is not used"
    );
    assert!(md.contains("partial: episodes.jsonl: line 3 is torn"), "{md}");
    assert!(
        md.contains("resumed: metrics.json counts 1 episodes but episodes.jsonl holds 2"),
        "{md}"
    );
    assert!(md.contains("† Objects from ground-truth objects (an oracle)"));
    // Outcomes by count, and Table XII from the ledgers.
    assert_eq!(
        md_row(&md, "Episode outcomes and failure reasons", "success")[1..],
        ["1 (33.3%)", "1 (50.0%)", "–"]
    );
    assert_eq!(
        md_row(
            &md,
            "Episode outcomes and failure reasons",
            "error: planner: still unusable after 3 ask(s)"
        )[1..],
        ["1 (33.3%)", "–", "1 (50.0%)"]
    );
    assert_eq!(
        md_row(&md, "LLM cost (the paper's Table XII)", "done")[1..7],
        ["3", "6", "660", "0.0006", "0.1", "1.0"]
    );
    assert_eq!(
        md_row(&md, "LLM latency per model", "done")[1..5],
        ["m (gpt-4o-mini)", "6", "200", "800"]
    );
    assert!(
        md.contains("| done | planner | gpt-4o-mini | 3 | 0 | 0 | 0 | 300 | 30 | 0.0003 | 0.0 |"),
        "{md}"
    );

    // A metrics.json that disagrees with its records is shown, and the disagreement said.
    let mut wrong = finished_metrics;
    wrong["sr"] = json!(90.0);
    let lying = toy_run(dir.path(), "lying", &recs, Some(wrong));
    let o = report(&data, &[&lying], &out);
    assert!(o.status.success(), "{}", stderr(&o));
    let md = std::fs::read_to_string(out.with_extension("md")).unwrap();
    assert_eq!(md_row(&md, "REVERIE toy", "lying")[8], "90.00");
    assert!(
        md.contains("metrics.json's sr (90.0000) differs from the records' (33.3333)"),
        "{md}"
    );
    // Every plot of the toy run (three episodes, at most 10 + 10) is on the page.
    let html = std::fs::read_to_string(&out).unwrap();
    assert_eq!(html.matches("<svg class=\"plot\"").count(), 3);
}

#[test]
fn bad_run_directories_are_clear_errors_naming_file_and_line() {
    let dir = tempfile::tempdir().unwrap();
    let data = toy_root(dir.path());
    let out = dir.path().join("report.html");
    let recs = [
        record("1_7_0", &["a", "b", "c"], "finished"),
        record("1_7_1", &["a", "b"], "finished"),
    ];
    let expect_error = |run: &Path, wanted: &[&str]| {
        let o = report(&data, &[run], &out);
        let e = stderr(&o);
        assert!(!o.status.success(), "accepted: {}", run.display());
        assert!(!e.contains("panicked"), "{e}");
        for w in wanted {
            assert!(e.contains(w), "expected `{w}` in: {e}");
        }
        assert!(!out.exists(), "no page is written for a bad run");
    };
    // Not a run directory.
    expect_error(&dir.path().join("nowhere"), &["nowhere", "not a directory"]);
    let empty = dir.path().join("empty");
    std::fs::create_dir_all(&empty).unwrap();
    expect_error(&empty, &["empty/manifest.json", "missing", "is this a run directory"]);
    // Manifest fields.
    let run = toy_run(dir.path(), "m1", &recs, None);
    std::fs::write(
        run.join("manifest.json"),
        r#"{"dataset": "mp3d", "split": "toy", "episodes": [], "config": {}}"#,
    )
    .unwrap();
    expect_error(
        &run,
        &["m1/manifest.json: field `dataset`: expected one of reverie, r2r, cvdn, soon, not `mp3d`"],
    );
    std::fs::write(
        run.join("manifest.json"),
        r#"{"dataset": "reverie", "split": "toy", "episodes": [], "config": {"perception": {}}}"#,
    )
    .unwrap();
    expect_error(&run, &["field `config.perception.source`: expected a string"]);
    std::fs::write(run.join("manifest.json"), "{\"dataset\": \"reverie\",\n \"split\": ").unwrap();
    expect_error(&run, &["m1/manifest.json: line 2: not valid JSON"]);
    // A bad record before the last line of episodes.jsonl.
    let run = toy_run(dir.path(), "e1", &recs, None);
    let text =
        std::fs::read_to_string(run.join("episodes.jsonl"))
            .unwrap()
            .replacen("\"trajectory\"", "\"trajectry\"", 1);
    std::fs::write(run.join("episodes.jsonl"), text).unwrap();
    expect_error(
        &run,
        &["e1/episodes.jsonl", "line 1: not an episode record", "trajectory"],
    );
    // A record of an episode that is not in the split.
    let run = toy_run(dir.path(), "e2", &[record("9_9_9", &["a"], "finished")], None);
    expect_error(&run, &["e2/episodes.jsonl", "`9_9_9` is not in reverie toy"]);
    // The ledger.
    let run = toy_run(dir.path(), "l1", &recs, None);
    std::fs::write(run.join("ledger.jsonl"), "{\"run_id\": 5}\n{}\n").unwrap();
    expect_error(&run, &["l1/ledger.jsonl: line 1: not a ledger record"]);
    std::fs::remove_file(run.join("ledger.jsonl")).unwrap();
    expect_error(&run, &["l1/ledger.jsonl: missing"]);
    // metrics.json: not JSON, a metric that is not a number.
    let run = toy_run(dir.path(), "x1", &recs, None);
    std::fs::write(run.join("metrics.json"), "{\n  \"episodes\": 2,\n  \"sr\": 5O\n}").unwrap();
    expect_error(&run, &["x1/metrics.json: line 3: not valid JSON"]);
    std::fs::write(run.join("metrics.json"), r#"{"episodes": 2, "sr": "high"}"#).unwrap();
    expect_error(&run, &["x1/metrics.json: field `sr`: expected a number"]);
    std::fs::write(run.join("metrics.json"), r#"{"sr": 1.0}"#).unwrap();
    expect_error(
        &run,
        &["x1/metrics.json: field `episodes`: expected a count of episodes"],
    );
    // A torn last line in a finished run (metrics.json counts it) is damage, not progress.
    let run = toy_run(dir.path(), "t1", &recs[..1], Some(json!({"episodes": 2, "tl": 5.0})));
    let mut f = std::fs::OpenOptions::new()
        .append(true)
        .open(run.join("episodes.jsonl"))
        .unwrap();
    std::io::Write::write_all(&mut f, b"{\"instr_id\": \"1_7_1\"").unwrap();
    expect_error(&run, &["t1/episodes.jsonl: line 2: torn record in a finished run"]);
    // --plot-episodes naming an episode no run has.
    let run = toy_run(dir.path(), "p1", &recs, None);
    let o = flexvln(&[
        "--data-dir",
        data.to_str().unwrap(),
        "report",
        run.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--plot-episodes",
        "1_7_0,nope",
    ]);
    assert!(
        !o.status.success() && stderr(&o).contains("--plot-episodes: `nope` is not an episode of any of the runs"),
        "{}",
        stderr(&o)
    );
}
