//! `flexvln sweep`: several experiments as one session against the loopback mock endpoint,
//! a real sweep process killed with SIGKILL and resumed, and bad sweep files.

use serde_json::Value;
use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use flexvln::agents::EpisodeRecord;
use flexvln::datadir::DataRoot;
use flexvln::llm::mock::{Latency, MockConfig, MockServer, Responder};
use flexvln::run::sweep::{sweep, Sweep, SweepOptions};
use flexvln::run::{eval, EvalOptions};

use crate::support::{shared_data, stderr, stdout};

/// An experiment against `url`, with its response cache in `cache`. The current position is
/// left to the planner: the position memo is shared by concurrent episodes, so with
/// `position = "llm"` a move's description depends on which episode reached a viewpoint
/// first, and walks could differ between two runs of one experiment.
fn experiment(dir: &Path, name: &str, url: &str, cache: &Path, extra: &str) -> PathBuf {
    let p = dir.join(name);
    let text = format!(
        "[llm.models.m]\nbase_url = \"{url}\"\nmodel = \"mock-model\"\nprice_input_per_mtok = 1.0\nprice_output_per_mtok = 2.0\n\
         [llm.roles]\nplanner = \"m\"\nverifier = \"m\"\narbiter = \"m\"\nlocator = \"m\"\nperception = \"m\"\n\
         [llm.retry]\nbase_delay_ms = 1\nmax_delay_ms = 5\n[llm.cache]\nmode = \"read-write\"\ndir = \"{}\"\n\
         [run]\ndataset = \"reverie\"\nsplit = \"val_unseen\"\nconcurrency = 4\n[locator]\nranker = \"none\"\n[perception]\nposition = \"planner\"\n{extra}",
        cache.display()
    );
    std::fs::write(&p, text).unwrap();
    p
}

/// Three runs: the experiment as it is, and a grid over the follower ensemble without the
/// verifier. They share many planner prompts (the first of every episode).
const THREE_RUNS: &str = "[sweep]\nname = \"three\"\nconcurrency = 6\n\
    [[runs]]\nconfig = \"exp.toml\"\nname = \"base\"\n\
    [[grid]]\nbase = \"exp.toml\"\nname = \"g\"\n[grid.axes]\n\"verifier.enabled\" = [false]\n\"follower.ensemble\" = [\"arbiter\", \"summed\"]\n";

const RUN_NAMES: [&str; 3] = [
    "base",
    "g-ensemble_arbiter-enabled_false",
    "g-ensemble_summed-enabled_false",
];

fn records(dir: &Path) -> Vec<EpisodeRecord> {
    std::fs::read_to_string(dir.join("episodes.jsonl"))
        .unwrap_or_default()
        .lines()
        .filter(|l| !l.trim().is_empty())
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}

fn json(p: &Path) -> Value {
    serde_json::from_slice(&std::fs::read(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()))).unwrap()
}

/// Trajectories by episode id.
fn walks(dir: &Path) -> BTreeMap<String, Vec<String>> {
    records(dir)
        .into_iter()
        .map(|r| (r.instr_id, r.trajectory.into_iter().map(|s| s.viewpoint).collect()))
        .collect()
}

#[ignore = "needs the shared data and the models (ONNX Runtime, MiniLM): run scripts/test.sh"]
#[test]
fn a_sweep_runs_each_experiment_in_its_own_directory_through_one_cache_with_the_single_run_results() {
    let data = shared_data();
    let root = DataRoot::at(&data);
    let server = MockServer::spawn(MockConfig {
        responder: Responder::from_fn(flexvln::agents::flexvln::scripted::reply),
        ..Default::default()
    })
    .unwrap();
    let dir = tempfile::tempdir().unwrap();
    experiment(
        dir.path(),
        "exp.toml",
        &server.base_url(),
        &dir.path().join("cache"),
        "",
    );
    let file = dir.path().join("sweep.toml");
    std::fs::write(
        &file,
        THREE_RUNS.replace("concurrency = 6\n", "concurrency = 6\nlimit = 4\n"),
    )
    .unwrap();
    let out = dir.path().join("out");
    let s = sweep(
        &root,
        &SweepOptions {
            file: file.clone(),
            out: out.clone(),
            ..Default::default()
        },
    )
    .unwrap();
    let provider_calls = server.request_count();
    let bodies: Vec<String> = server.requests().iter().map(|r| r.body.to_string()).collect();
    assert_eq!(s.rows.iter().map(|r| r.name.as_str()).collect::<Vec<_>>(), RUN_NAMES);
    assert!(
        s.rows
            .iter()
            .all(|r| r.status == flexvln::run::sweep::RowStatus::Finished && r.episodes == 4 && r.selected == 4),
        "{}",
        s.table()
    );
    // Identical calls of different runs (and of concurrent episodes) reached the provider once:
    // the shared cache answered the rest, or they waited for the identical call in flight.
    let unique: BTreeSet<&String> = bodies.iter().collect();
    assert_eq!(unique.len(), bodies.len(), "a request was sent to the provider twice");
    let calls: u64 = s.rows.iter().map(|r| r.calls).sum();
    let hits: u64 = s.rows.iter().map(|r| r.cache_hits).sum();
    assert_eq!(calls - hits, provider_calls as u64);
    assert_eq!(s.provider_calls, provider_calls as u64);
    assert!(hits > 0, "the runs share planner calls");
    let summary = json(&out.join("summary.json"));
    assert_eq!(summary["rows"].as_array().unwrap().len(), 3);
    assert!(json(&out.join("sweep.json"))["runs"][1]["set"]["follower.ensemble"] == "arbiter");

    // Each run directory is complete and equals a single-config run of its effective experiment
    // (with a cache of its own).
    let mut single_calls = 0;
    for (name, row) in RUN_NAMES.iter().zip(&s.rows) {
        let run = out.join(name);
        for f in [
            "config.toml",
            "manifest.json",
            "episodes.jsonl",
            "ledger.jsonl",
            "submission.json",
            "metrics.json",
        ] {
            assert!(run.join(f).is_file(), "{name}: {f} missing");
        }
        let alone = dir.path().join(format!("{name}.toml"));
        let text = std::fs::read_to_string(run.join("config.toml")).unwrap().replace(
            &dir.path().join("cache").display().to_string(),
            &dir.path().join(format!("cache-{name}")).display().to_string(),
        );
        std::fs::write(&alone, text).unwrap();
        server.reset_stats();
        let single = eval(
            &root,
            &EvalOptions {
                config: alone,
                out: dir.path().join(format!("single-{name}")),
                limit: Some(4),
                ..Default::default()
            },
        )
        .unwrap();
        single_calls += server.request_count();
        assert_eq!(
            walks(&run),
            walks(&dir.path().join(format!("single-{name}"))),
            "{name}: the same walks"
        );
        // (Both read back from their files: serde_json's float parsing may differ from the
        // in-memory value in the last bit.)
        assert_eq!(
            json(&run.join("metrics.json")),
            json(&single.out.join("metrics.json")),
            "{name}: the sweep's metrics equal the single run's"
        );
        assert!(row.calls > 0 && single.ledger.total.calls > 0);
    }
    assert!(
        provider_calls < single_calls,
        "the sweep paid for {provider_calls} calls, the runs alone for {single_calls}"
    );
    // The runs differ where their experiments do.
    let m0 = json(&out.join(RUN_NAMES[0]).join("manifest.json"));
    let m2 = json(&out.join(RUN_NAMES[2]).join("manifest.json"));
    assert_eq!(
        (
            m0["config"]["verifier"]["enabled"].as_bool(),
            m2["config"]["verifier"]["enabled"].as_bool()
        ),
        (Some(true), Some(false))
    );
    assert_eq!(m2["config"]["follower"]["ensemble"], "summed");
    assert!(records(&out.join(RUN_NAMES[2]))
        .iter()
        .all(|r| r.arbitrations == 0 && r.plans.iter().all(|p| p.feasible.is_none())));
}

#[ignore = "needs the shared data and the models (ONNX Runtime, MiniLM): run scripts/test.sh"]
#[test]
fn a_sweep_killed_with_sigkill_resumes_with_every_episode_of_every_run_exactly_once() {
    let data = shared_data();
    let root = DataRoot::at(&data);
    let server = MockServer::spawn(MockConfig {
        responder: Responder::from_fn(flexvln::agents::flexvln::scripted::reply),
        latency: Latency::Fixed(std::time::Duration::from_millis(15)),
        ..Default::default()
    })
    .unwrap();
    let dir = tempfile::tempdir().unwrap();
    let episodes = 8;
    let body = THREE_RUNS.replace("concurrency = 6\n", &format!("concurrency = 3\nlimit = {episodes}\n"));
    // The uninterrupted reference, with its own cache.
    std::fs::create_dir_all(dir.path().join("ref")).unwrap();
    experiment(
        &dir.path().join("ref"),
        "exp.toml",
        &server.base_url(),
        &dir.path().join("cache-ref"),
        "",
    );
    std::fs::write(dir.path().join("ref/sweep.toml"), &body).unwrap();
    let reference = sweep(
        &root,
        &SweepOptions {
            file: dir.path().join("ref/sweep.toml"),
            out: dir.path().join("ref/out"),
            ..Default::default()
        },
    )
    .unwrap();
    assert!(reference
        .rows
        .iter()
        .all(|r| r.status == flexvln::run::sweep::RowStatus::Finished));

    experiment(
        dir.path(),
        "exp.toml",
        &server.base_url(),
        &dir.path().join("cache"),
        "",
    );
    let file = dir.path().join("sweep.toml");
    std::fs::write(&file, &body).unwrap();
    let out = dir.path().join("out");
    let cli = |args: &[&str]| {
        std::process::Command::new(env!("CARGO_BIN_EXE_flexvln"))
            .args(["--data-dir", data.to_str().unwrap()])
            .args(args)
            .env("RUST_LOG", "warn")
            .output()
            .unwrap()
    };
    let recorded = || RUN_NAMES.iter().map(|n| records(&out.join(n)).len()).sum::<usize>();
    let first_done =
        || records(&out.join(RUN_NAMES[0])).len() == episodes && out.join(RUN_NAMES[0]).join("metrics.json").is_file();
    // Kill it twice: early in the first run, then once the first run is done and the second under way.
    for kill in 0..2 {
        let reached = || {
            if kill == 0 {
                recorded() >= 3
            } else {
                first_done() && records(&out.join(RUN_NAMES[1])).len() >= 2
            }
        };
        let mut args = vec!["sweep".to_string()];
        if kill == 0 {
            args.extend([file.display().to_string(), "--out".into(), out.display().to_string()]);
        } else {
            args.extend(["--resume".into(), out.display().to_string()]);
        }
        let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_flexvln"))
            .arg("--data-dir")
            .arg(&data)
            .args(&args)
            .env("RUST_LOG", "error")
            .spawn()
            .unwrap();
        let t = std::time::Instant::now();
        while !reached() && t.elapsed() < std::time::Duration::from_secs(30) {
            std::thread::sleep(std::time::Duration::from_millis(10));
        }
        if kill == 0 {
            // A second process cannot work on the same sweep meanwhile.
            let o = cli(&["sweep", "--resume", out.to_str().unwrap()]);
            assert!(
                !o.status.success() && stderr(&o).contains("another flexvln process"),
                "{}",
                stderr(&o)
            );
        }
        child.kill().unwrap(); // SIGKILL
        child.wait().unwrap();
    }
    let before = recorded();
    assert!(
        (episodes + 2..3 * episodes).contains(&before),
        "the kills interrupted the sweep: {before} of {} recorded",
        3 * episodes
    );
    let done_before: Vec<bool> = RUN_NAMES
        .iter()
        .map(|n| records(&out.join(n)).len() == episodes && out.join(n).join("metrics.json").is_file())
        .collect();
    assert!(done_before[0], "the first run finished before the second kill");
    // The dry run shows where each run stands, and changes nothing.
    let o = cli(&["sweep", "--resume", out.to_str().unwrap(), "--dry-run"]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(
        stdout(&o).contains("done") && (stdout(&o).contains("partial") || stdout(&o).contains("new")),
        "{}",
        stdout(&o)
    );
    assert_eq!(recorded(), before);
    server.reset_stats();
    let o = cli(&["sweep", "--resume", out.to_str().unwrap(), "--json"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let summary: Value = serde_json::from_slice(&o.stdout).unwrap();
    for (i, name) in RUN_NAMES.iter().enumerate() {
        let recs = records(&out.join(name));
        let ids: BTreeSet<&str> = recs.iter().map(|r| r.instr_id.as_str()).collect();
        assert_eq!(
            (recs.len(), ids.len()),
            (episodes, episodes),
            "{name}: every episode exactly once"
        );
        assert_eq!(
            json(&out.join(name).join("metrics.json")),
            json(&dir.path().join("ref/out").join(name).join("metrics.json")),
            "{name}: the uninterrupted sweep's metrics"
        );
        let status = summary["rows"][i]["status"].as_str().unwrap();
        assert_eq!(status, if done_before[i] { "skipped" } else { "finished" }, "{name}");
    }
    // The finished runs cost nothing on resume; the interrupted ones replay from the cache,
    // paying at most for the calls in flight at each kill.
    let total_reference: u64 = reference.rows.iter().map(|r| r.calls - r.cache_hits).sum();
    assert!(
        (server.request_count() as u64) < total_reference,
        "{} vs {total_reference}",
        server.request_count()
    );

    // A sweep that changed since it started is refused, naming the difference.
    std::fs::write(
        &file,
        body.replace(
            "[\"arbiter\", \"summed\"]",
            "[\"arbiter\", \"summed\"]\n\"planner.max_calls\" = [7]",
        ),
    )
    .unwrap();
    let o = cli(&["sweep", "--resume", out.to_str().unwrap()]);
    assert!(!o.status.success());
    assert!(
        stderr(&o).contains("resume refused")
            && stderr(&o).contains("is no longer in the sweep")
            && stderr(&o).contains("is new"),
        "{}",
        stderr(&o)
    );
    std::fs::write(&file, &body).unwrap();
    std::fs::write(
        dir.path().join("exp.toml"),
        std::fs::read_to_string(dir.path().join("exp.toml"))
            .unwrap()
            .replace("concurrency = 4", "concurrency = 4\nmax_steps = 12"),
    )
    .unwrap();
    let o = cli(&["sweep", "--resume", out.to_str().unwrap()]);
    assert!(!o.status.success());
    assert!(
        stderr(&o).contains("run `base`: run.max_steps: (unset) -> 12"),
        "{}",
        stderr(&o)
    );
    // A directory that holds a sweep is not started over by accident.
    let o = cli(&["sweep", file.to_str().unwrap(), "--out", out.to_str().unwrap()]);
    assert!(!o.status.success() && stderr(&o).contains("--resume"), "{}", stderr(&o));
}

#[test]
fn bad_sweep_files_are_refused_with_the_file_the_run_and_the_key() {
    let dir = tempfile::tempdir().unwrap();
    let cache = dir.path().join("cache");
    experiment(dir.path(), "exp.toml", "http://127.0.0.1:9/v1", &cache, "");
    let load = |body: &str| {
        let p = dir.path().join("bad.toml");
        std::fs::write(&p, body).unwrap();
        Sweep::load(&p).map(|_| ()).unwrap_err().to_string()
    };
    let grid = |axes: &str| format!("[[grid]]\nbase = \"exp.toml\"\nname = \"h\"\n[grid.axes]\n{axes}\n");
    let cases: Vec<(String, Vec<&str>)> = vec![
        ("[sweep]\nconcurrenzy = 3\n[[runs]]\nconfig = \"exp.toml\"\n".into(), vec!["bad.toml", "concurrenzy"]),
        ("[[runs]]\nconfig = \"exp.toml\"\nname = \"x\"\nset = { \"planner.histroy\" = \"none\" }\n".into(), vec!["bad.toml", "run `x`", "planner.histroy", "unknown field `histroy`"]),
        (grid("\"planner.history\" = [\"none\", \"sideways\"]"), vec!["bad.toml", "run `h-history_sideways`", "key `planner.history`", "sideways"]),
        (grid("\"planner.history\" = \"none\""), vec!["bad.toml", "axis `planner.history`", "expected an array"]),
        (grid("\"run.concurrency\" = [0]"), vec!["bad.toml", "run `h-concurrency_0`", "run.concurrency"]),
        (grid("\"llm.roles.planner\" = [\"nobody\"]"), vec!["run `h-planner_nobody`", "llm.roles.planner", "nobody"]),
        ("[[runs]]\nconfig = \"exp.toml\"\n[[runs]]\nconfig = \"exp.toml\"\n".into(), vec!["two runs are named `exp`"]),
        ("[[runs]]\nconfig = \"missing.toml\"\n".into(), vec!["missing.toml", "cannot read"]),
        ("[sweep]\nname = \"empty\"\n".into(), vec!["bad.toml", "no runs"]),
        ("[[runs]]\nconfig = \"exp.toml\"\n[[runs]]\nconfig = \"exp.toml\"\nname = \"other\"\nset = { \"llm.models.m.rpm\" = 100 }\n".into(), vec!["model key `m`", "`exp` and `other`", "rpm"]),
        ("[[runs]]\nconfig = \"exp.toml\"\n[[runs]]\nconfig = \"exp.toml\"\nname = \"other\"\nset = { \"llm.cache.dir\" = \"elsewhere\" }\n".into(), vec!["`exp` and `other`", "llm.cache"]),
        ("[[runs]]\nconfig = \"exp.toml\"\nset = { \"run.split.deep\" = 1 }\n".into(), vec!["key `run.split.deep`", "`run.split` is a value, not a table"]),
    ];
    for (body, wanted) in cases {
        let err = load(&body);
        for w in wanted {
            assert!(err.contains(w), "{body}\n-> {err}\n(missing `{w}`)");
        }
    }
    // Paths relative to an experiment file stay relative to it in the run's effective config.
    let p = dir.path().join("paths.toml");
    std::fs::write(
        &p,
        "[[runs]]\nconfig = \"exp.toml\"\nset = { \"follower.models\" = [\"onnx:mine/xmodal\", \"builtin:topo\"] }\n",
    )
    .unwrap();
    let planned = Sweep::load(&p).unwrap();
    let models = serde_json::to_value(&planned.runs[0].config.follower.models).unwrap();
    assert_eq!(
        models[0],
        format!(
            "onnx:{}",
            std::path::absolute(dir.path().join("mine/xmodal")).unwrap().display()
        ),
        "{models}"
    );
    assert_eq!(models[1], "builtin:topo");
    // The shipped ablation sweep expands to its runs, all on the ablation split, one gateway
    // holding both planner models.
    let shipped = Sweep::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/sweep_ablations.toml")).unwrap();
    assert_eq!(shipped.runs.len(), 14);
    assert!(shipped
        .runs
        .iter()
        .all(|r| r.config.run.subset == flexvln::benchmark::subset::Subset::Ablation100));
    assert_eq!(shipped.llm.models.keys().collect::<Vec<_>>(), ["gpt4o", "gpt4o-mini"]);
    let t9 = shipped.runs.iter().find(|r| r.name == "t10-planner_gpt4o").unwrap();
    assert_eq!(t9.config.llm.model_for_role("planner"), Some("gpt4o"));
}

#[ignore = "needs the shared data and the models (ONNX Runtime, MiniLM): run scripts/test.sh"]
#[test]
fn the_dry_run_lists_the_shipped_ablation_sweep_on_the_ablation_split() {
    let data = shared_data();
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("ablations");
    let o = crate::support::flexvln(&[
        "--data-dir",
        data.to_str().unwrap(),
        "sweep",
        concat!(env!("CARGO_MANIFEST_DIR"), "/configs/sweep_ablations.toml"),
        "--out",
        out.to_str().unwrap(),
        "--dry-run",
        "--json",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: Value = serde_json::from_slice(&o.stdout).unwrap();
    let runs = v["runs"].as_array().unwrap();
    assert_eq!(runs.len(), 14);
    assert!(
        runs.iter()
            .all(|r| r["episodes"] == 100 && r["state"] == "new" && r["dataset"] == "reverie"),
        "{v}"
    );
    assert!(!out.exists(), "a dry run writes nothing");
}

#[test]
fn an_experiment_extends_its_base_with_chains_cycles_refused_and_errors_naming_the_file() {
    use flexvln::run::ExperimentConfig;
    let dir = tempfile::tempdir().unwrap();
    let sub = dir.path().join("sub");
    std::fs::create_dir_all(&sub).unwrap();
    let write = |name: &str, text: &str| {
        let p = dir.path().join(name);
        std::fs::write(&p, text).unwrap();
        p
    };
    let base = write(
        "base.toml",
        "[llm.models.m]\nmodel = \"gpt-4o-mini\"\ntemperature = 0.0\n[llm.roles]\nplanner = \"m\"\n[run]\nconcurrency = 8\n[follower]\nmodels = [\"onnx:models/x\"]\n",
    );
    // A chain: mid extends base, top extends mid; tables merge, arrays replace.
    write("mid.toml", "extends = \"base.toml\"\n[run]\nsubset = \"ablation100\"\n");
    let top = write(
        "top.toml",
        "extends = \"mid.toml\"\n[llm.models.m]\ntemperature = 0.5\n[verifier]\nenabled = false\n",
    );
    let cfg = ExperimentConfig::load(&top).unwrap();
    assert_eq!(cfg.llm.models["m"].model, "gpt-4o-mini", "kept from the base");
    assert_eq!(cfg.llm.models["m"].temperature, 0.5, "overridden");
    assert_eq!(cfg.run.concurrency, 8);
    assert_eq!(
        cfg.run.subset,
        flexvln::benchmark::subset::Subset::Ablation100,
        "from the middle"
    );
    assert!(!cfg.verifier.enabled);
    // The effective experiment's hash: a change in a base changes it.
    let before = cfg.sha256();
    assert_eq!(ExperimentConfig::load(&top).unwrap().sha256(), before);
    std::fs::write(
        &base,
        std::fs::read_to_string(&base)
            .unwrap()
            .replace("concurrency = 8", "concurrency = 9"),
    )
    .unwrap();
    assert_ne!(ExperimentConfig::load(&top).unwrap().sha256(), before);
    // A base in another directory keeps its relative paths relative to itself.
    let far = sub.join("far.toml");
    std::fs::write(&far, "extends = \"../base.toml\"\n").unwrap();
    let far_cfg = ExperimentConfig::load(&far).unwrap();
    let spec = far_cfg.follower.models[0].to_string();
    let root = std::fs::canonicalize(dir.path()).unwrap();
    assert!(spec.contains(&root.join("models/x").display().to_string()), "{spec}");
    // A cycle is refused, naming the chain.
    write("a.toml", "extends = \"b.toml\"\n");
    let b = write("b.toml", "extends = \"a.toml\"\n");
    let err = ExperimentConfig::load(&b).unwrap_err().to_string();
    assert!(
        err.contains("extends") && err.contains("a.toml -> ") && err.contains("b.toml"),
        "{err}"
    );
    // A bad key names the file that holds it, not the one that was loaded.
    write("bad_base.toml", "[run]\nconcurrency = 0\n");
    let child = write("child.toml", "extends = \"bad_base.toml\"\n[planner]\nmax_calls = 3\n");
    let err = ExperimentConfig::load(&child).unwrap_err().to_string();
    assert!(
        err.contains("bad_base.toml") && err.contains("run.concurrency"),
        "{err}"
    );
    let child = write("typo.toml", "extends = \"base.toml\"\n[planner]\nmax_cals = 3\n");
    let err = ExperimentConfig::load(&child).unwrap_err().to_string();
    assert!(err.contains("typo.toml") && err.contains("max_cals"), "{err}");
    let err = ExperimentConfig::load(&write("missing.toml", "extends = \"nope.toml\"\n"))
        .unwrap_err()
        .to_string();
    assert!(err.contains("nope.toml"), "{err}");
    // The shipped overrides are each runnable alone: they load, and differ from their base.
    let configs = Path::new(env!("CARGO_MANIFEST_DIR")).join("configs");
    let base = ExperimentConfig::load(&configs.join("ablation_planner_gpt4o_mini.toml")).unwrap();
    let nv = ExperimentConfig::load(&configs.join("ablation_no_verification.toml")).unwrap();
    assert!(!nv.verifier.enabled && base.verifier.enabled);
    assert_eq!(nv.llm, base.llm);
    assert_eq!(nv.run, base.run);
}

/// The paper's table of each ablation, as numbered in the .tex (checked against its captions
/// by the next test): the config's first line and the sweep's run names say the same.
const ABLATION_TABLES: &[(&str, &str, &str)] = &[
    ("ablation_no_verification.toml", "Table IV", "t4-"),
    ("ablation_no_action_space.toml", "Table IV", "t4-"),
    ("ablation_no_verification_no_action_space.toml", "Table IV", "t4-"),
    ("ablation_position_by_planner.toml", "Table VI", "t6-"),
    ("ablation_single_guidance.toml", "Table VII", "t7-"),
    ("ablation_no_map.toml", "Table VII", "t7-"),
    ("ablation_single_guidance_no_map.toml", "Table VII", "t7-"),
    ("ablation_history_none.toml", "Table VIII", "t8-"),
    ("ablation_history_trajectory1.toml", "Table VIII", "t8-"),
    ("ablation_history_guidance_trajectory1.toml", "Table VIII", "t8-"),
    ("ablation_history_guidance_trajectory2.toml", "Table VIII", "t8-"),
    ("ablation_ensemble_summed.toml", "Table IX", "t9-"),
    ("ablation_planner_gpt4o.toml", "Table X", "t10-"),
];

#[test]
fn each_ablation_config_and_sweep_run_names_the_papers_table() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let shipped = Sweep::load(&root.join("configs/sweep_ablations.toml")).unwrap();
    for (file, table, prefix) in ABLATION_TABLES {
        let text = std::fs::read_to_string(root.join("configs").join(file)).unwrap();
        let first = text.lines().next().unwrap();
        let named = first.strip_prefix("# ").unwrap_or(first);
        assert!(
            named.starts_with(&format!("{table}:")) || named.starts_with(&format!("{table} (")),
            "{file}: `{first}` should name {table}"
        );
        assert!(
            first.contains("seeded redraw"),
            "{file}: the ablation split is a redraw: {first}"
        );
        let run = shipped
            .runs
            .iter()
            .find(|r| r.source.file_name().is_some_and(|f| f == *file))
            .unwrap_or_else(|| panic!("{file} is not in the sweep"));
        assert!(
            run.name.starts_with(prefix),
            "{file}: run `{}` should start with {prefix}",
            run.name
        );
    }
}

#[ignore = "needs the paper's text in ../shared/paper: run scripts/test.sh"]
#[test]
fn the_ablation_table_numbers_are_the_papers() {
    let tex = Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/paper/flexvln-paper.tex.txt");
    let tex = std::fs::read_to_string(&tex).unwrap_or_else(|e| panic!("{}: {e}", tex.display()));
    // Tables in the order they appear, by their captions.
    let captions: Vec<&str> = tex
        .split("\\begin{table}")
        .skip(1)
        .map(|t| t.split("\\caption{").nth(1).unwrap_or(""))
        .collect();
    let roman = ["I", "II", "III", "IV", "V", "VI", "VII", "VIII", "IX", "X", "XI", "XII"];
    assert_eq!(captions.len(), roman.len(), "the paper has twelve tables");
    let number = |needle: &str| {
        let i = captions
            .iter()
            .position(|c| c.contains(needle))
            .unwrap_or_else(|| panic!("no table `{needle}`"));
        format!("Table {}", roman[i])
    };
    for (caption, table) in [
        ("feasibility verification", "Table IV"),
        ("environmental perception", "Table VI"),
        ("feeding guidances", "Table VII"),
        ("navigation history", "Table VIII"),
        ("various Instruction Followers", "Table IX"),
        ("(M)LLM Planners", "Table X"),
        ("object locators", "Table XI"),
        ("LLM calls", "Table XII"),
    ] {
        assert_eq!(number(caption), table, "{caption}");
        assert!(ABLATION_TABLES
            .iter()
            .all(|(_, t, _)| *t != table || number(caption) == *t));
    }
}
