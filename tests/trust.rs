//! Results you can trust (issue 14), on the real binary against the loopback mock endpoint
//! and a toy data root the tests write (no shared data needed): an outage is never an
//! outcome and the circuit breaker halts the run; setup mistakes are found before the run
//! directory exists; exit codes; budgets and settings survive `--resume`; nothing is
//! overwritten; SIGTERM/SIGINT stop gracefully; the same episodes send the same requests at
//! any concurrency, and a killed run replays its calls from the cache.

use serde_json::{json, Value};
use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};

use flexvln::agents::EpisodeRecord;
use flexvln::llm::mock::{Latency, MockConfig, MockServer, Responder};

use crate::pipeline::polite;
use crate::support::{stderr, vp, write_graph};

/// A data root of `scans` copies of a small scan (`toy0`, `toy1`, ...), `per_scan` REVERIE
/// episodes each, in the split `toy`.
fn toy_root(dir: &Path, scans: usize, per_scan: usize) -> PathBuf {
    let data = dir.join("data");
    let mut bboxes = serde_json::Map::new();
    let mut episodes = Vec::new();
    for s in 0..scans {
        let scan = format!("toy{s}");
        write_graph(
            &data,
            &scan,
            &[
                vp("a", 0.0, 0.0, 0.0),
                vp("b", 3.0, 0.0, 0.0),
                vp("c", 3.0, 4.0, 0.0),
                vp("d", 3.0, 5.0, 1.0),
            ],
            &[("a", "b"), ("b", "c"), ("c", "a"), ("c", "d")],
        );
        bboxes.insert(
            format!("{scan}_c"),
            json!({"7": {"name": "sofa", "visible_pos": [12], "bbox2d": [[0, 0, 1, 1]]}}),
        );
        bboxes.insert(
            format!("{scan}_b"),
            json!({"8": {"name": "lamp", "visible_pos": [15], "bbox2d": [[0, 0, 1, 1]]}}),
        );
        for k in 0..per_scan {
            let (path, obj, what) = if k % 2 == 0 {
                (vec!["a", "b", "c"], 7, "sofa")
            } else {
                (vec!["c", "b"], 8, "lamp")
            };
            episodes.push(json!({
                "id": format!("{}_{obj}", 100 * s + k + 1), "scan": scan, "path": path,
                "heading": 0.5 * k as f64, "objId": obj, "instructions": [format!("Find the {what} number {k}")],
            }));
        }
    }
    // CVDN's house regions, which the scene phrases read: a and b in one region, c and d in
    // another, in every scan.
    let regions: serde_json::Map<String, Value> = (0..scans)
        .map(|s| (format!("toy{s}"), json!({"0": ["a", "b"], "1": ["c", "d"]})))
        .collect();
    let objs: serde_json::Map<String, Value> = (0..scans)
        .map(|s| (format!("toy{s}"), json!({"sofa": ["1"]})))
        .collect();
    let res = data.join("mp3d_meta/cvdn_resources");
    std::fs::create_dir_all(&res).unwrap();
    std::fs::write(
        res.join("house_region_to_panorama.json"),
        Value::Object(regions).to_string(),
    )
    .unwrap();
    std::fs::write(res.join("house_obj_regions.json"), Value::Object(objs).to_string()).unwrap();
    std::fs::create_dir_all(data.join("reverie")).unwrap();
    std::fs::write(data.join("reverie/BBoxes.json"), Value::Object(bboxes).to_string()).unwrap();
    std::fs::write(
        data.join("reverie/REVERIE_toy.json"),
        Value::Array(episodes).to_string(),
    )
    .unwrap();
    data
}

/// An experiment against `url` on the toy split; `run_extra` goes into `[run]`, `extra` at
/// the end; the response cache in `cache` (or off).
fn experiment(dir: &Path, name: &str, url: &str, cache: Option<&Path>, run_extra: &str, extra: &str) -> PathBuf {
    let cache = match cache {
        Some(c) => format!("mode = \"read-write\"\ndir = \"{}\"", c.display()),
        None => "mode = \"off\"".into(),
    };
    let p = dir.join(name);
    let text = format!(
        "[llm.models.m]\nbase_url = \"{url}\"\nmodel = \"mock-model\"\nprice_input_per_mtok = 1.0\nprice_output_per_mtok = 2.0\n\
         [llm.roles]\nplanner = \"m\"\nverifier = \"m\"\narbiter = \"m\"\nlocator = \"m\"\nperception = \"m\"\n\
         [llm.retry]\nbase_delay_ms = 1\nmax_delay_ms = 5\n[llm.cache]\n{cache}\n\
         [run]\ndataset = \"reverie\"\nsplit = \"toy\"\nconcurrency = 4\n{run_extra}\n\
         [locator]\nranker = \"none\"\n\
         [follower]\nmodels = [\"builtin:keyword-direction\", \"builtin:keyword-objects\", \"builtin:keyword-map\"]\n{extra}"
    );
    std::fs::write(&p, text).unwrap();
    p
}

fn mock(latency_ms: u64) -> MockServer {
    MockServer::spawn(mock_config(latency_ms)).unwrap()
}

fn mock_config(latency_ms: u64) -> MockConfig {
    MockConfig {
        responder: Responder::from_fn(polite),
        latency: Latency::Fixed(Duration::from_millis(latency_ms)),
        ..Default::default()
    }
}

fn command(data: &Path, args: &[&str]) -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_flexvln"));
    c.arg("--data-dir").arg(data).args(args).env("RUST_LOG", "warn");
    c.env_remove("FLEXVLN_DATA");
    c
}

fn flexvln_at(data: &Path, args: &[&str]) -> Output {
    command(data, args).output().unwrap()
}

fn spawn(data: &Path, args: &[&str]) -> Child {
    command(data, args)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap()
}

fn code(o: &Output) -> i32 {
    o.status.code().unwrap_or(-1)
}

fn records(out: &Path) -> Vec<EpisodeRecord> {
    std::fs::read_to_string(out.join("episodes.jsonl"))
        .unwrap_or_default()
        .lines()
        .filter(|l| !l.trim().is_empty())
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}

fn lines(p: &Path) -> usize {
    std::fs::read_to_string(p).map(|t| t.lines().count()).unwrap_or(0)
}

fn json_of(p: &Path) -> Value {
    serde_json::from_slice(&std::fs::read(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()))).unwrap()
}

fn walks(out: &Path) -> BTreeMap<String, Vec<String>> {
    records(out)
        .into_iter()
        .map(|r| (r.instr_id, r.trajectory.into_iter().map(|s| s.viewpoint).collect()))
        .collect()
}

/// Wait for `child` at most `limit`; its exit code and stderr.
fn wait(mut child: Child, limit: Duration) -> (i32, String) {
    let t = Instant::now();
    loop {
        if let Some(status) = child.try_wait().unwrap() {
            let mut err = String::new();
            std::io::Read::read_to_string(child.stderr.as_mut().unwrap(), &mut err).unwrap();
            return (status.code().unwrap_or(-1), err);
        }
        if t.elapsed() > limit {
            child.kill().unwrap();
            let _ = child.wait();
            panic!("flexvln still running after {limit:?}");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// Wait until `file` has at least `n` lines.
fn wait_lines(file: &Path, n: usize, limit: Duration) {
    let t = Instant::now();
    while lines(file) < n {
        assert!(
            t.elapsed() < limit,
            "{} has {} lines, not {n}",
            file.display(),
            lines(file)
        );
        std::thread::sleep(Duration::from_millis(10));
    }
}

fn signal(child: &Child, sig: i32) {
    // SAFETY: kill(2) on the pid of a child this test spawned and has not reaped.
    assert_eq!(unsafe { libc::kill(child.id() as i32, sig) }, 0);
}

/// A free loopback port (bound, then let go).
fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// Everything in a directory, name → bytes (to show nothing changed).
fn snapshot(dir: &Path) -> BTreeMap<String, Vec<u8>> {
    let mut out = BTreeMap::new();
    for e in std::fs::read_dir(dir).unwrap() {
        let e = e.unwrap();
        if e.path().is_file() {
            out.insert(
                e.file_name().to_string_lossy().into_owned(),
                std::fs::read(e.path()).unwrap(),
            );
        }
    }
    out
}

#[test]
fn an_outage_is_not_an_outcome_the_breaker_halts_the_run_and_resume_gives_the_same_metrics() {
    let dir = tempfile::tempdir().unwrap();
    let data = toy_root(dir.path(), 2, 8);
    // The uninterrupted reference.
    let server = mock(0);
    let reference = dir.path().join("reference");
    let config = experiment(dir.path(), "ref.toml", &server.base_url(), None, "", "");
    let o = flexvln_at(
        &data,
        &[
            "eval",
            "--config",
            config.to_str().unwrap(),
            "--out",
            reference.to_str().unwrap(),
            "--concurrency",
            "2",
        ],
    );
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    assert_eq!(records(&reference).len(), 16);
    drop(server);
    // The same experiment against an endpoint that goes away after a few episodes.
    let port = free_port();
    let server = MockServer::spawn_on(mock_config(40), port).unwrap();
    let config = experiment(dir.path(), "exp.toml", &server.base_url(), None, "", "");
    let out = dir.path().join("run");
    let child = spawn(
        &data,
        &[
            "eval",
            "--config",
            config.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--concurrency",
            "2",
        ],
    );
    wait_lines(&out.join("episodes.jsonl"), 3, Duration::from_secs(60));
    drop(server);
    let (rc, err) = wait(child, Duration::from_secs(120));
    assert_eq!(rc, 4, "the breaker's exit code: {err}");
    assert!(err.contains("circuit breaker") && err.contains("--resume"), "{err}");
    // Only outcomes are recorded and scored; the outage's episodes are in failures.jsonl.
    let recs = records(&out);
    assert!(recs.len() < 16, "{}", recs.len());
    assert!(recs.iter().all(|r| r.end_reason.is_outcome()), "{recs:?}");
    let failures = std::fs::read_to_string(out.join("failures.jsonl")).unwrap();
    assert!(failures.lines().count() >= 5, "{failures}");
    assert!(failures.contains("\"infrastructure\""), "{failures}");
    let m = json_of(&out.join("metrics.json"));
    assert_eq!(m["episodes"].as_u64(), Some(recs.len() as u64), "{m}");
    assert_eq!(m["selection"]["selected"], 16, "{m}");
    assert_eq!(m["selection"]["complete"], false, "{m}");
    // The endpoint is back: the resume runs exactly the episodes without an outcome.
    let server = MockServer::spawn_on(mock_config(0), port).unwrap();
    let o = flexvln_at(&data, &["eval", "--resume", out.to_str().unwrap()]);
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    let ids: Vec<String> = records(&out).into_iter().map(|r| r.instr_id).collect();
    let unique: BTreeSet<&String> = ids.iter().collect();
    assert_eq!((ids.len(), unique.len()), (16, 16));
    let (a, b) = (
        json_of(&reference.join("metrics.json")),
        json_of(&out.join("metrics.json")),
    );
    assert_eq!(a, b, "the same metrics as the uninterrupted run");
    assert_eq!(walks(&reference), walks(&out));
    drop(server);
}

#[test]
fn setup_mistakes_fail_before_the_run_directory_exists_and_the_same_out_then_works() {
    let dir = tempfile::tempdir().unwrap();
    let data = toy_root(dir.path(), 1, 2);
    let server = mock(0);
    let closed = format!("http://127.0.0.1:{}/v1", free_port());
    let prompts = dir.path().join("prompts");
    copy_dir(&Path::new(env!("CARGO_MANIFEST_DIR")).join("prompts"), &prompts);
    std::fs::remove_file(prompts.join("verifier/user.txt")).unwrap();
    type Case<'a> = (&'a str, String, String, Vec<(&'a str, &'a str)>, Vec<&'a str>);
    let cases: Vec<Case> = vec![
        (
            "closed.toml",
            closed.clone(),
            String::new(),
            vec![],
            vec!["llm.models.m.base_url", "cannot connect"],
        ),
        (
            "key.toml",
            server.base_url(),
            String::new(),
            vec![],
            vec!["llm.models.m.api_key_env", "FLEXVLN_TEST_NO_SUCH_KEY"],
        ),
        (
            "onnx.toml",
            server.base_url(),
            "".into(),
            vec![],
            vec!["follower.models[0]", "model.onnx"],
        ),
        (
            "vlm.toml",
            server.base_url(),
            "[perception]\nsource = \"vlm\"\nimages = \"/nonexistent/skyboxes\"\n".into(),
            vec![],
            vec!["perception.images", "/nonexistent/skyboxes"],
        ),
        (
            "prompts.toml",
            server.base_url(),
            String::new(),
            vec![("FLEXVLN_PROMPTS", prompts.to_str().unwrap())],
            vec!["verifier/user"],
        ),
    ];
    let out = dir.path().join("run");
    for (name, url, extra, env, wanted) in cases {
        let config = experiment(dir.path(), name, &url, None, "", &extra);
        let mut text = std::fs::read_to_string(&config).unwrap();
        if name == "key.toml" {
            text = text.replace(
                "model = \"mock-model\"",
                "model = \"mock-model\"\napi_key_env = \"FLEXVLN_TEST_NO_SUCH_KEY\"",
            );
        }
        if name == "onnx.toml" {
            text = text.replace("\"builtin:keyword-direction\"", "\"onnx:no/such/follower\"");
        }
        std::fs::write(&config, text).unwrap();
        let o = command(
            &data,
            &[
                "eval",
                "--config",
                config.to_str().unwrap(),
                "--out",
                out.to_str().unwrap(),
            ],
        )
        .envs(env)
        .env_remove("FLEXVLN_TEST_NO_SUCH_KEY")
        .output()
        .unwrap();
        let err = stderr(&o);
        assert_eq!(code(&o), 1, "{name}: {err}");
        for w in wanted {
            assert!(err.contains(w), "{name}: `{w}` not in {err}");
        }
        assert!(!out.exists(), "{name}: the run directory was made");
        assert_eq!(server.request_count(), 0, "{name}: a request was sent");
    }
    // Fixed, the same --out works.
    let config = experiment(dir.path(), "good.toml", &server.base_url(), None, "", "");
    let o = flexvln_at(
        &data,
        &[
            "eval",
            "--config",
            config.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ],
    );
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    assert_eq!(records(&out).len(), 2);
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        let p = e.path();
        if p.is_dir() {
            copy_dir(&p, &to.join(e.file_name()));
        } else {
            std::fs::copy(&p, to.join(e.file_name())).unwrap();
        }
    }
}

#[test]
fn a_budget_stop_exits_5_writes_no_unstarted_episode_and_settings_survive_resume() {
    let dir = tempfile::tempdir().unwrap();
    let data = toy_root(dir.path(), 1, 6);
    let server = mock(0);
    // What the whole run costs, uninterrupted.
    let config = experiment(dir.path(), "exp.toml", &server.base_url(), None, "", "");
    let full = dir.path().join("full");
    let o = flexvln_at(
        &data,
        &[
            "eval",
            "--config",
            config.to_str().unwrap(),
            "--out",
            full.to_str().unwrap(),
            "--json",
        ],
    );
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    let ledger = flexvln::llm::Ledger::read(&full.join("ledger.jsonl")).unwrap();
    let cost: f64 = ledger.iter().map(|c| c.cost_usd).sum();
    assert!(cost > 0.0);
    // A third of it: the run stops part way.
    let budget = format!("{:.6}", cost / 3.0);
    let out = dir.path().join("run");
    let o = flexvln_at(
        &data,
        &[
            "eval",
            "--config",
            config.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--max-usd",
            &budget,
            "--concurrency",
            "1",
        ],
    );
    assert_eq!(code(&o), 5, "the budget's exit code: {}", stderr(&o));
    assert!(
        stderr(&o).contains("budget") && stderr(&o).contains("--resume"),
        "{}",
        stderr(&o)
    );
    let recs = records(&out);
    assert!(!recs.is_empty() && recs.len() < 6, "{}", recs.len());
    assert!(recs.iter().all(|r| r.end_reason.is_outcome()), "{recs:?}");
    let m = json_of(&out.join("metrics.json"));
    assert_eq!(m["episodes"].as_u64(), Some(recs.len() as u64));
    assert_eq!(
        m["selection"],
        json!({"selected": 6, "scored": recs.len(), "not_run": 6 - recs.len(), "complete": false})
    );
    let manifest = json_of(&out.join("manifest.json"));
    assert_eq!(
        manifest["settings"],
        json!({"max_usd": budget.parse::<f64>().unwrap(), "concurrency": 1})
    );
    // A resume keeps the budget (it is spent): it stops again, and runs nothing.
    let before = server.request_count();
    let o = flexvln_at(&data, &["eval", "--resume", out.to_str().unwrap()]);
    assert_eq!(code(&o), 5, "{}", stderr(&o));
    assert_eq!(records(&out).len(), recs.len());
    assert_eq!(server.request_count(), before, "no call past the stored budget");
    // A flag given to the resume replaces it (and is stored); the concurrency stays.
    let o = flexvln_at(&data, &["eval", "--resume", out.to_str().unwrap(), "--max-usd", "5"]);
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    assert_eq!(records(&out).len(), 6);
    let manifest = json_of(&out.join("manifest.json"));
    assert_eq!(manifest["settings"], json!({"max_usd": 5.0, "concurrency": 1}));
    assert_eq!(json_of(&out.join("metrics.json"))["selection"]["complete"], true);
}

#[test]
fn sigterm_and_sigint_stop_eval_and_sweep_gracefully_and_a_second_signal_exits_at_once() {
    let dir = tempfile::tempdir().unwrap();
    let data = toy_root(dir.path(), 1, 12);
    let server = mock(40);
    let config = experiment(dir.path(), "exp.toml", &server.base_url(), None, "", "");
    for (sig, rc) in [(libc::SIGTERM, 143), (libc::SIGINT, 130)] {
        let out = dir.path().join(format!("run-{sig}"));
        let child = spawn(
            &data,
            &[
                "eval",
                "--config",
                config.to_str().unwrap(),
                "--out",
                out.to_str().unwrap(),
                "--concurrency",
                "2",
            ],
        );
        wait_lines(&out.join("episodes.jsonl"), 2, Duration::from_secs(60));
        signal(&child, sig);
        let (code_, err) = wait(child, Duration::from_secs(40));
        assert_eq!(code_, rc, "{err}");
        assert!(err.contains("no new episode starts"), "{err}");
        assert!(
            err.contains(&format!("flexvln eval --resume {}", out.display())),
            "{err}"
        );
        let n = records(&out).len();
        assert!((2..12).contains(&n), "{n}");
        // The episodes in flight finished and were recorded: nothing is left half-done.
        assert_eq!(lines(&out.join("failures.jsonl")), 0);
        let o = flexvln_at(&data, &["eval", "--resume", out.to_str().unwrap()]);
        assert_eq!(code(&o), 0, "{}", stderr(&o));
        assert_eq!(records(&out).len(), 12);
    }
    // A second signal exits at once, even with calls that would take a minute.
    let slow = mock(60_000);
    let config = experiment(dir.path(), "slow.toml", &slow.base_url(), None, "", "");
    let out = dir.path().join("run-slow");
    let child = spawn(
        &data,
        &[
            "eval",
            "--config",
            config.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ],
    );
    let t = Instant::now();
    while slow.request_count() == 0 {
        assert!(t.elapsed() < Duration::from_secs(30), "no request reached the mock");
        std::thread::sleep(Duration::from_millis(10));
    }
    signal(&child, libc::SIGINT);
    std::thread::sleep(Duration::from_millis(300));
    signal(&child, libc::SIGINT);
    let t = Instant::now();
    let (code_, err) = wait(child, Duration::from_secs(10));
    assert_eq!(code_, 130, "{err}");
    assert!(t.elapsed() < Duration::from_secs(5), "{:?}", t.elapsed());
    assert!(err.contains("exiting now"), "{err}");
    drop(slow);
    // A sweep stops the same way and resumes to the end.
    let sweep_file = dir.path().join("two.toml");
    std::fs::write(
        &sweep_file,
        "[sweep]\nname = \"two\"\nconcurrency = 2\n[[runs]]\nconfig = \"exp.toml\"\nname = \"a\"\n\
         [[runs]]\nconfig = \"exp.toml\"\nname = \"b\"\nset = { \"verifier.enabled\" = false }\n",
    )
    .unwrap();
    let out = dir.path().join("sweep");
    let child = spawn(
        &data,
        &["sweep", sweep_file.to_str().unwrap(), "--out", out.to_str().unwrap()],
    );
    wait_lines(&out.join("a/episodes.jsonl"), 2, Duration::from_secs(60));
    signal(&child, libc::SIGTERM);
    let (code_, err) = wait(child, Duration::from_secs(40));
    assert_eq!(code_, 143, "{err}");
    assert!(
        err.contains(&format!("flexvln sweep --resume {}", out.display())),
        "{err}"
    );
    let o = flexvln_at(&data, &["sweep", "--resume", out.to_str().unwrap()]);
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    assert_eq!(records(&out.join("a")).len(), 12);
    assert_eq!(records(&out.join("b")).len(), 12);
}

#[test]
fn no_command_overwrites_a_run_a_file_in_it_its_input_or_a_directory_not_its_own() {
    let dir = tempfile::tempdir().unwrap();
    let data = toy_root(dir.path(), 1, 3);
    let server = mock(0);
    let config = experiment(dir.path(), "exp.toml", &server.base_url(), None, "", "");
    let run = dir.path().join("run");
    let o = flexvln_at(
        &data,
        &[
            "eval",
            "--config",
            config.to_str().unwrap(),
            "--out",
            run.to_str().unwrap(),
        ],
    );
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    let kept = snapshot(&run);
    let refused = |args: &[&str], wanted: &str| {
        let o = flexvln_at(&data, args);
        assert_eq!(code(&o), 1, "{args:?}: {}", stderr(&o));
        assert!(
            stderr(&o).contains(wanted),
            "{args:?}: `{wanted}` not in {}",
            stderr(&o)
        );
    };
    let r = run.to_str().unwrap();
    let inside = run.join("episodes.jsonl");
    // A file inside a run, the command's own input.
    refused(
        &["report", r, "--out", inside.to_str().unwrap()],
        "inside the run directory",
    );
    refused(
        &["report", r, "--out", inside.to_str().unwrap(), "--force"],
        "inside the run directory",
    );
    refused(
        &[
            "score",
            "--dataset",
            "reverie",
            "--split",
            "toy",
            "--per-episode",
            run.join("rows.jsonl").to_str().unwrap(),
            run.join("submission.json").to_str().unwrap(),
        ],
        "inside the run directory",
    );
    // merge into its input, into another run (even with --force), into a non-empty
    // directory that is not a run.
    refused(&["merge", r, "--out", r], "an input of this command");
    let other = dir.path().join("other");
    let o = flexvln_at(
        &data,
        &[
            "eval",
            "--config",
            config.to_str().unwrap(),
            "--out",
            other.to_str().unwrap(),
        ],
    );
    assert_eq!(code(&o), 0);
    let other_kept = snapshot(&other);
    refused(&["merge", r, "--out", other.to_str().unwrap()], "already holds a run");
    refused(
        &["merge", r, "--force", "--out", other.to_str().unwrap()],
        "not a merge",
    );
    let notes = dir.path().join("notes");
    std::fs::create_dir_all(&notes).unwrap();
    std::fs::write(notes.join("todo.txt"), "mine").unwrap();
    refused(&["merge", r, "--out", notes.to_str().unwrap()], "not empty");
    // eval into a non-empty directory, into a run, into a directory with only a manifest.
    let c = config.to_str().unwrap();
    refused(&["eval", "--config", c, "--out", notes.to_str().unwrap()], "not empty");
    refused(&["eval", "--config", c, "--out", r], "--resume");
    let bare = dir.path().join("bare");
    std::fs::create_dir_all(&bare).unwrap();
    std::fs::copy(run.join("manifest.json"), bare.join("manifest.json")).unwrap();
    let bare_kept = snapshot(&bare);
    refused(&["eval", "--config", c, "--out", bare.to_str().unwrap()], "--resume");
    // A merge whose output is locked by a live process.
    let merged = dir.path().join("merged");
    let o = flexvln_at(&data, &["merge", r, "--out", merged.to_str().unwrap()]);
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    let lock = std::fs::OpenOptions::new()
        .write(true)
        .create(true)
        .truncate(false)
        .open(merged.join(".lock"))
        .unwrap();
    lock.try_lock().unwrap();
    refused(
        &["merge", r, "--force", "--out", merged.to_str().unwrap()],
        "another flexvln process",
    );
    drop(lock);
    let o = flexvln_at(&data, &["merge", r, "--force", "--out", merged.to_str().unwrap()]);
    assert_eq!(code(&o), 0, "an earlier merge is replaced with --force: {}", stderr(&o));
    assert_eq!(snapshot(&run), kept, "the run is untouched");
    assert_eq!(snapshot(&other), other_kept);
    assert_eq!(snapshot(&bare), bare_kept);
    assert_eq!(std::fs::read_to_string(notes.join("todo.txt")).unwrap(), "mine");
    assert_eq!(std::fs::read_dir(&notes).unwrap().count(), 1);
    // A duplicated record: the resume fails naming it, before submission.json is rewritten.
    let text = std::fs::read_to_string(&inside).unwrap();
    let first = text.lines().next().unwrap().to_string();
    std::fs::write(&inside, format!("{text}{first}\n")).unwrap();
    let submission = std::fs::read(run.join("submission.json")).unwrap();
    refused(&["eval", "--resume", r], "recorded twice");
    assert_eq!(std::fs::read(run.join("submission.json")).unwrap(), submission);
    // Sweep run names that are not a directory of the sweep.
    for name in ["..", ".", "", "a/b", "a\\\\b"] {
        let f = dir.path().join("bad-sweep.toml");
        std::fs::write(&f, format!("[[runs]]\nconfig = \"exp.toml\"\nname = \"{name}\"\n")).unwrap();
        let out = dir.path().join("bad-sweep-out");
        refused(
            &["sweep", f.to_str().unwrap(), "--out", out.to_str().unwrap()],
            "run name",
        );
        assert!(!out.exists());
    }
}

#[test]
fn the_manifest_stores_absolute_paths_so_resume_works_from_any_directory() {
    let dir = tempfile::tempdir().unwrap();
    let data = toy_root(dir.path(), 1, 3);
    let server = mock(0);
    let work = dir.path().join("work");
    std::fs::create_dir_all(&work).unwrap();
    // Relative config, output and cache, from `work`.
    experiment(&work, "exp.toml", &server.base_url(), Some(Path::new("cache")), "", "");
    let o = command(
        &data,
        &["eval", "--config", "exp.toml", "--out", "runs/x", "--limit", "2"],
    )
    .current_dir(&work)
    .output()
    .unwrap();
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    let m = json_of(&work.join("runs/x/manifest.json"));
    for p in [
        &m["config_file"],
        &m["paths"]["cache_dir"],
        &m["paths"]["data_dir"],
        &m["paths"]["prompts_dir"],
    ] {
        assert!(Path::new(p.as_str().unwrap()).is_absolute(), "{m}");
    }
    assert_eq!(m["paths"]["cache_dir"], work.join("cache").display().to_string());
    let calls = server.request_count();
    // From elsewhere: the same experiment file and cache (the finished calls replay free).
    let run = work.join("runs/x");
    let o = Command::new(env!("CARGO_BIN_EXE_flexvln"))
        .args(["eval", "--resume", run.to_str().unwrap()])
        .current_dir(dir.path())
        .env("RUST_LOG", "warn")
        .env_remove("FLEXVLN_DATA")
        .output()
        .unwrap();
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    assert_eq!(records(&run).len(), 2);
    assert_eq!(server.request_count(), calls, "nothing left to run");
}

#[test]
fn the_same_episodes_send_the_same_requests_at_any_concurrency_and_a_killed_run_replays_from_the_cache() {
    let dir = tempfile::tempdir().unwrap();
    // Three episodes per scan, so that episodes share viewpoints: what one episode learnt
    // (a memoised observation, a position) must not change what another sends. (The
    // run-wide position memo used to feed the moves' `facing toward {scene}`; the scene
    // phrase now comes from the house regions, a function of the viewpoint and heading.)
    let data = toy_root(dir.path(), 4, 3);
    let bodies = |server: &MockServer| -> BTreeSet<String> {
        server.requests().into_iter().map(|r| r.body.to_string()).collect()
    };
    let mut seen = Vec::new();
    for concurrency in ["1", "16"] {
        let server = mock(5);
        let d = dir.path().join(format!("c{concurrency}"));
        std::fs::create_dir_all(&d).unwrap();
        let config = experiment(&d, "exp.toml", &server.base_url(), None, "", "");
        let out = d.join("run");
        let o = flexvln_at(
            &data,
            &[
                "eval",
                "--config",
                config.to_str().unwrap(),
                "--out",
                out.to_str().unwrap(),
                "--concurrency",
                concurrency,
            ],
        );
        assert_eq!(code(&o), 0, "{}", stderr(&o));
        seen.push((bodies(&server), walks(&out)));
    }
    assert_eq!(seen[0].1, seen[1].1, "the same trajectories");
    assert_eq!(seen[0].1.len(), 12);
    let (a, b) = (&seen[0].0, &seen[1].0);
    assert_eq!(
        a,
        b,
        "the same distinct requests; only at concurrency 1: {:?}; only at 16: {:?}",
        a.difference(b).take(2).collect::<Vec<_>>(),
        b.difference(a).take(2).collect::<Vec<_>>()
    );
    // Killed with SIGKILL and resumed with the cache: what was answered before the kill is
    // not asked of the provider again.
    let server = mock(100);
    let cache = dir.path().join("cache");
    let config = experiment(dir.path(), "cached.toml", &server.base_url(), Some(&cache), "", "");
    let out = dir.path().join("killed");
    let mut child = spawn(
        &data,
        &[
            "eval",
            "--config",
            config.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--concurrency",
            "3",
        ],
    );
    wait_lines(&out.join("episodes.jsonl"), 6, Duration::from_secs(60));
    child.kill().unwrap();
    child.wait().unwrap();
    // Sent before the kill: answered and cached, except the calls in flight at the kill (one
    // per episode in flight: an episode's calls are sequential).
    let sent: BTreeSet<String> = server.requests().into_iter().map(|r| r.body.to_string()).collect();
    assert!(!sent.is_empty());
    let before = server.request_count();
    let o = flexvln_at(&data, &["eval", "--resume", out.to_str().unwrap()]);
    assert_eq!(code(&o), 0, "{}", stderr(&o));
    let resumed: Vec<String> = server.requests()[before..].iter().map(|r| r.body.to_string()).collect();
    let again: Vec<&String> = resumed.iter().filter(|b| sent.contains(*b)).collect();
    assert!(
        again.len() <= 3,
        "{} calls sent before the kill were asked again (at most the 3 in flight may be): {:?}",
        again.len(),
        again.first()
    );
    assert_eq!(
        walks(&out),
        seen[0].1,
        "the same trajectories as the uninterrupted runs"
    );
}

#[test]
fn a_closed_stdout_ends_a_command_quietly() {
    let dir = tempfile::tempdir().unwrap();
    let data = toy_root(dir.path(), 1, 200);
    let (reader, writer) = std::io::pipe().unwrap();
    drop(reader);
    let o = command(&data, &["episodes", "--dataset", "reverie", "--split", "toy"])
        .stdout(writer)
        .stderr(Stdio::piped())
        .output()
        .unwrap();
    let err = stderr(&o);
    assert_eq!(code(&o), 141, "{err}");
    assert!(!err.contains("panicked"), "{err}");
    assert!(err.is_empty(), "quietly: {err}");
}
