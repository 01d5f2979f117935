//! The trained followers (src/follower): ONNX Runtime against the training framework's
//! outputs, the model-directory contract, the training rows, follower-only evaluation, and
//! the HTTP protocol against the reference server (a real process) and a broken one.
//!
//! Needs the ONNX Runtime library (`bash scripts/setup_models.sh`, run by scripts/test.sh)
//! and the shared data.

use std::io::{BufRead, BufReader, Read, Write};
use std::path::Path;
use std::process::{Command, Stdio};

use flexvln::agents::flexvln::followers::features::{RowTarget, StepRows};
use flexvln::agents::flexvln::followers::model::{followers_root, FollowerModel};
use flexvln::agents::flexvln::followers::spec::TRAINED;
use flexvln::agents::EpisodeRecord;
use flexvln::datadir::DataRoot;
use flexvln::run::{eval, EvalOptions};

use crate::support::{flexvln, shared_data, stderr, stdout};

fn ort_ready() {
    crate::support::ort_ready();
}

fn records(run: &Path) -> Vec<EpisodeRecord> {
    std::fs::read_to_string(run.join("episodes.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}

#[ignore = "needs ONNX Runtime: run scripts/test.sh"]
#[test]
fn onnx_runtime_gives_the_training_frameworks_outputs_for_every_shipped_model() {
    ort_ready();
    for name in TRAINED {
        let dir = followers_root().join(name);
        let mut model = FollowerModel::load(&dir).unwrap_or_else(|e| panic!("{name}: {e}"));
        assert_eq!(model.meta.width, model.spec.width());
        let reference: serde_json::Value =
            serde_json::from_slice(&std::fs::read(dir.join("reference.json")).unwrap()).unwrap();
        let inputs: Vec<Vec<f32>> = serde_json::from_value(reference["inputs"].clone()).unwrap();
        let want: Vec<f32> = serde_json::from_value(reference["scores"].clone()).unwrap();
        assert!(inputs.len() >= 16 && inputs.len() == want.len());
        let rows = StepRows {
            width: model.spec.width(),
            data: inputs.concat(),
            targets: vec![RowTarget::Stop; inputs.len()],
        };
        let got = model.score(&rows).unwrap();
        for (i, (g, w)) in got.iter().zip(&want).enumerate() {
            assert!(
                (g - w).abs() <= 1e-4 * w.abs().max(1.0),
                "{name} row {i}: ort {g} vs numpy {w}"
            );
        }
        // Not a constant function: the recorded rows score differently.
        assert!(
            want.iter().any(|w| (w - want[0]).abs() > 1e-3),
            "{name}: every reference score equal"
        );
    }
}

#[ignore = "needs ONNX Runtime: run scripts/test.sh"]
#[test]
fn a_model_directory_that_does_not_fit_the_feature_code_is_refused_with_the_reason() {
    ort_ready();
    let src = followers_root().join("xmodal");
    let tmp = tempfile::tempdir().unwrap();
    let copy = |name: &str| {
        let d = tmp.path().join(name);
        std::fs::create_dir_all(&d).unwrap();
        for f in ["model.onnx", "vocab.txt", "meta.json"] {
            std::fs::copy(src.join(f), d.join(f)).unwrap();
        }
        d
    };
    let edit_meta = |d: &Path, key: &str, v: serde_json::Value| {
        let mut m: serde_json::Value = serde_json::from_slice(&std::fs::read(d.join("meta.json")).unwrap()).unwrap();
        m[key] = v;
        std::fs::write(d.join("meta.json"), serde_json::to_vec(&m).unwrap()).unwrap();
    };
    let d = copy("width");
    edit_meta(&d, "width", 7.into());
    let e = FollowerModel::load(&d).unwrap_err().to_string();
    assert!(e.contains("meta.json") && e.contains("width"), "{e}");
    let d = copy("version");
    edit_meta(&d, "feature_version", 999.into());
    let e = FollowerModel::load(&d).unwrap_err().to_string();
    assert!(e.contains("feature_version") && e.contains("retrain"), "{e}");
    let d = copy("vocab");
    std::fs::write(d.join("vocab.txt"), "left\nright\n").unwrap();
    let e = FollowerModel::load(&d).unwrap_err().to_string();
    assert!(e.contains("vocab_size"), "{e}");
    let d = copy("kind");
    edit_meta(&d, "kind", "bevbert".into());
    let e = FollowerModel::load(&d).unwrap_err().to_string();
    assert!(e.contains("meta.json") && e.contains("bevbert"), "{e}");
    let d = copy("missing");
    std::fs::remove_file(d.join("model.onnx")).unwrap();
    let e = FollowerModel::load(&d).unwrap_err().to_string();
    assert!(e.contains("model.onnx") && e.contains("not found"), "{e}");
}

/// The training files of `flexvln follower dataset`.
fn read_u32(p: &Path) -> Vec<u32> {
    std::fs::read(p)
        .unwrap()
        .chunks_exact(4)
        .map(|c| u32::from_le_bytes(c.try_into().unwrap()))
        .collect()
}

#[ignore = "needs the shared data: run scripts/test.sh"]
#[test]
fn teacher_roll_outs_write_consistent_rows_that_follow_the_ground_truth_path() {
    let data = shared_data();
    let tmp = tempfile::tempdir().unwrap();
    let data_arg = data.to_string_lossy().to_string();
    for kind in ["xmodal", "topo"] {
        let out = tmp.path().join(kind);
        let o = flexvln(&[
            "--data-dir",
            &data_arg,
            "follower",
            "dataset",
            "--kind",
            kind,
            "--limit",
            "25",
            "--noise",
            "0",
            "--vocab-size",
            "40",
            "--out",
            &out.to_string_lossy(),
        ]);
        assert!(o.status.success(), "{}", stderr(&o));
        let meta: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("meta.json")).unwrap()).unwrap();
        let width = meta["width"].as_u64().unwrap() as usize;
        let rows = std::fs::metadata(out.join("rows.f32")).unwrap().len() as usize / 4 / width;
        let (groups, labels) = (read_u32(&out.join("groups.u32")), read_u32(&out.join("labels.u32")));
        assert_eq!(groups.iter().map(|&g| g as usize).sum::<usize>(), rows);
        assert_eq!(groups.len(), labels.len());
        assert!(labels.iter().zip(&groups).all(|(l, g)| l < g));
        assert_eq!(
            std::fs::read_to_string(out.join("vocab.txt")).unwrap().lines().count(),
            40
        );
        // Noise 0: the teacher walks each R2R path (a shortest path), one step per viewpoint.
        let r2r: serde_json::Value =
            serde_json::from_slice(&std::fs::read(data.join("r2r/R2R_train.json")).unwrap()).unwrap();
        let mut want = 0usize;
        let mut n = 0usize;
        'outer: for item in r2r.as_array().unwrap() {
            for _ in item["instructions"].as_array().unwrap() {
                if n == 25 {
                    break 'outer;
                }
                want += item["path"].as_array().unwrap().len();
                n += 1;
            }
        }
        if kind == "xmodal" {
            assert_eq!(groups.len(), want, "{kind}: steps");
        } else {
            // Topo's teacher heads for the frontier viewpoint nearest the goal, which may take
            // a route with fewer hops than the (shortest-distance) ground-truth path.
            assert!(
                groups.len() <= want && groups.len() >= want - 25,
                "{kind}: {} steps for paths of {want} viewpoints",
                groups.len()
            );
        }
        // The last step of each walk is a stop: its label is the stop row, the group's last.
        let rows_f = std::fs::read(out.join("rows.f32")).unwrap();
        let mut at = 0usize;
        let mut stops = 0usize;
        for (&g, &l) in groups.iter().zip(&labels) {
            let is_stop = f32::from_le_bytes(rows_f[(at + l as usize) * width * 4..][..4].try_into().unwrap());
            if l == g - 1 {
                assert_eq!(is_stop, 1.0, "the stop row is last and flagged");
                stops += 1;
            }
            at += g as usize;
        }
        assert_eq!(stops, 25, "{kind}: one stop per walk");
    }
}

fn follower_config(dir: &Path, models: &[&str], extra: &str) -> std::path::PathBuf {
    let p = dir.join("follower.toml");
    let list = models.iter().map(|m| format!("\"{m}\"")).collect::<Vec<_>>().join(", ");
    std::fs::write(
        &p,
        format!("[run]\ndataset = \"r2r\"\nsplit = \"val_unseen\"\nmode = \"follower\"\nconcurrency = 8\nmax_steps = 15\n[follower]\nmodels = [{list}]\nensemble = \"summed\"\n[locator]\nranker = \"none\"\n{extra}"),
    )
    .unwrap();
    p
}

#[ignore = "needs the shared data, ONNX Runtime: run scripts/test.sh"]
#[test]
fn follower_only_runs_score_r2r_and_reverie_without_calling_an_llm() {
    let data = shared_data();
    ort_ready();
    let tmp = tempfile::tempdir().unwrap();
    let data_arg = data.to_string_lossy().to_string();
    let root = env!("CARGO_MANIFEST_DIR");
    for (config, limit, keys) in [
        (
            "follower_r2r_val_unseen.toml",
            "30",
            &["tl", "ne", "sr", "osr", "spl", "ndtw"][..],
        ),
        (
            "follower_reverie_val_unseen_fine.toml",
            "12",
            &["sr", "spl", "rgs", "rgspl"][..],
        ),
    ] {
        let out = tmp.path().join(config);
        let cfg = format!("{root}/configs/{config}");
        let o = flexvln(&[
            "--data-dir",
            &data_arg,
            "eval",
            "--config",
            &cfg,
            "--limit",
            limit,
            "--out",
            &out.to_string_lossy(),
            "--json",
        ]);
        assert!(o.status.success(), "{config}: {}", stderr(&o));
        let metrics: serde_json::Value =
            serde_json::from_slice(&std::fs::read(out.join("metrics.json")).unwrap()).unwrap();
        for k in keys {
            assert!(metrics[k].is_number(), "{config}: no {k} in {metrics}");
        }
        let recs = records(&out);
        assert_eq!(recs.len(), limit.parse::<usize>().unwrap());
        assert!(
            recs.iter()
                .all(|r| r.llm_calls == 0 && r.planner_calls == 0 && r.error.is_none()),
            "{config}: {:?}",
            recs.iter().find(|r| r.error.is_some())
        );
        assert!(recs
            .iter()
            .all(|r| r.plans.len() == 1 && r.plans[0].moves.iter().all(|m| m.decided_by == "summed")));
        assert!(
            recs.iter().any(|r| r.trajectory.len() > 2),
            "{config}: the followers walk"
        );
        assert!(
            !out.join("ledger.jsonl").is_file()
                || std::fs::read_to_string(out.join("ledger.jsonl"))
                    .unwrap()
                    .trim()
                    .is_empty()
        );
        if config.contains("fine") {
            // instructions_l, not the high-level instruction.
            let high: serde_json::Value =
                serde_json::from_slice(&std::fs::read(data.join("reverie/REVERIE_val_unseen.json")).unwrap()).unwrap();
            let first = &high[0];
            let r = recs
                .iter()
                .find(|r| {
                    r.instr_id
                        .starts_with(&format!("{}_", first["id"].as_str().unwrap_or_default()))
                })
                .or(recs.first())
                .unwrap();
            let highs: Vec<&str> = high
                .as_array()
                .unwrap()
                .iter()
                .flat_map(|x| x["instructions"].as_array().unwrap().iter().filter_map(|s| s.as_str()))
                .collect();
            assert!(
                !highs.contains(&r.instruction.as_str()),
                "{config}: ran a high-level instruction: {}",
                r.instruction
            );
            assert!(recs.iter().all(|r| r.pred_obj_id.is_some()), "the object is ranked");
        }
        let _ = stdout(&o);
    }
    // Bad follower settings name the field.
    let bad = std::fs::read_to_string(follower_config(tmp.path(), &["builtin:xmodal"], ""))
        .unwrap()
        .replace("ensemble = \"summed\"", "ensemble = \"arbiter\"");
    std::fs::write(tmp.path().join("bad.toml"), bad).unwrap();
    let o = flexvln(&[
        "--data-dir",
        &data_arg,
        "eval",
        "--config",
        &tmp.path().join("bad.toml").to_string_lossy(),
        "--limit",
        "1",
        "--out",
        &tmp.path().join("x").to_string_lossy(),
    ]);
    assert!(
        !o.status.success() && stderr(&o).contains("follower.ensemble"),
        "{}",
        stderr(&o)
    );
    let p = follower_config(tmp.path(), &["builtin:bevbert"], "");
    let o = flexvln(&[
        "--data-dir",
        &data_arg,
        "eval",
        "--config",
        &p.to_string_lossy(),
        "--limit",
        "1",
        "--out",
        &tmp.path().join("y").to_string_lossy(),
    ]);
    assert!(
        !o.status.success() && stderr(&o).contains("builtin:bevbert"),
        "{}",
        stderr(&o)
    );
}

/// `flexvln follower serve`, killed (SIGKILL) on drop.
struct Served {
    child: std::process::Child,
    url: String,
    /// Kept open: the server's stdout stays a live pipe for its whole life.
    _stdout: BufReader<std::process::ChildStdout>,
}

impl Drop for Served {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn serve(data: &Path, model: &str) -> Served {
    let mut child = Command::new(env!("CARGO_BIN_EXE_flexvln"))
        .args([
            "--data-dir",
            &data.to_string_lossy(),
            "follower",
            "serve",
            "--model",
            model,
            "--port",
            "0",
        ])
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .unwrap();
    let mut line = String::new();
    let mut stdout = BufReader::new(child.stdout.take().unwrap());
    stdout.read_line(&mut line).unwrap();
    let url = line
        .trim()
        .strip_prefix("listening on ")
        .unwrap_or_else(|| panic!("unexpected first line {line:?}"))
        .to_string();
    Served {
        child,
        url,
        _stdout: stdout,
    }
}

fn open_sessions(url: &str) -> u64 {
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    rt.block_on(async {
        reqwest::get(format!("{url}/sessions"))
            .await
            .unwrap()
            .json::<serde_json::Value>()
            .await
            .unwrap()["open"]
            .as_u64()
            .unwrap()
    })
}

#[ignore = "needs the shared data, ONNX Runtime: run scripts/test.sh"]
#[test]
fn a_model_behind_the_http_protocol_walks_exactly_as_it_does_in_process() {
    let data = shared_data();
    ort_ready();
    let server = serve(&data, "builtin:xmodal");
    let tmp = tempfile::tempdir().unwrap();
    let root = DataRoot::at(&data);
    // Eight episodes at a time, so sessions open, step and close concurrently (the first
    // reference server, on tiny_http, stalled when more than four clients connected at once).
    let run = |name: &str, models: &[&str], limit: usize| {
        let dir = tmp.path().join(name);
        std::fs::create_dir_all(&dir).unwrap();
        let config = follower_config(&dir, models, "");
        eval(
            &root,
            &EvalOptions {
                config,
                out: dir.join("run"),
                limit: Some(limit),
                concurrency: Some(8),
                ..Default::default()
            },
        )
        .unwrap();
        records(&dir.join("run"))
    };
    let remote = run("remote", &[&server.url], 16);
    let local = run("local", &["builtin:xmodal"], 16);
    let walk = |rs: &[EpisodeRecord]| {
        let mut v: Vec<(String, Vec<String>)> = rs
            .iter()
            .map(|r| {
                (
                    r.instr_id.clone(),
                    r.trajectory.iter().map(|s| s.viewpoint.clone()).collect(),
                )
            })
            .collect();
        v.sort();
        v
    };
    assert!(
        remote.iter().all(|r| r.error.is_none()),
        "{:?}",
        remote.iter().find_map(|r| r.error.clone())
    );
    assert_eq!(walk(&remote), walk(&local), "same model, same walks");
    assert!(remote.iter().any(|r| r.trajectory.len() > 2));
    // Every session was closed at the end of its episode (the close is sent as the episode
    // ends; give the last ones a moment).
    let mut open = open_sessions(&server.url);
    for _ in 0..50 {
        if open == 0 {
            break;
        }
        std::thread::sleep(std::time::Duration::from_millis(20));
        open = open_sessions(&server.url);
    }
    assert_eq!(open, 0, "sessions left open");
    // The server dies (SIGKILL): episodes end with an error naming it; the run still completes.
    let url = server.url.clone();
    drop(server);
    let dead = run("dead", &[&url], 3);
    assert_eq!(dead.len(), 3);
    for r in &dead {
        assert_eq!(r.end_reason, "error");
        assert!(r.error.as_deref().unwrap_or_default().contains(&url), "{:?}", r.error);
    }
}

#[ignore = "needs the shared data: run scripts/test.sh"]
#[test]
fn a_follower_server_that_breaks_the_protocol_fails_the_episode_with_the_reason() {
    let data = shared_data();
    // Answers every request with one logit, whatever the candidates.
    let listener = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let url = format!("http://{}", listener.local_addr().unwrap());
    std::thread::spawn(move || {
        for stream in listener.incoming() {
            let Ok(mut s) = stream else { continue };
            std::thread::spawn(move || {
                let mut buf = Vec::new();
                let mut chunk = [0u8; 4096];
                loop {
                    let n = s.read(&mut chunk).unwrap_or(0);
                    if n == 0 {
                        return;
                    }
                    buf.extend_from_slice(&chunk[..n]);
                    let text = String::from_utf8_lossy(&buf).to_string();
                    if let Some(h) = text.find("\r\n\r\n") {
                        let len = text[..h]
                            .lines()
                            .find_map(|l| {
                                l.to_ascii_lowercase()
                                    .strip_prefix("content-length:")
                                    .map(|v| v.trim().parse::<usize>().unwrap_or(0))
                            })
                            .unwrap_or(0);
                        if buf.len() >= h + 4 + len {
                            let body = r#"{"session": "s1", "logits": [0.5], "stop": 0.0}"#;
                            let _ = write!(
                                s,
                                "HTTP/1.1 200 OK\r\nContent-Type: application/json\r\nContent-Length: {}\r\n\r\n{body}",
                                body.len()
                            );
                            buf.drain(..h + 4 + len);
                        }
                    }
                }
            });
        }
    });
    let tmp = tempfile::tempdir().unwrap();
    let config = follower_config(tmp.path(), &[&url], "");
    eval(
        &DataRoot::at(&data),
        &EvalOptions {
            config,
            out: tmp.path().join("run"),
            limit: Some(6),
            ..Default::default()
        },
    )
    .unwrap();
    let recs = records(&tmp.path().join("run"));
    assert_eq!(recs.len(), 6);
    let errors: Vec<String> = recs.iter().filter_map(|r| r.error.clone()).collect();
    assert!(
        errors.iter().any(|e| e.contains(&url) && e.contains("logits for")),
        "{errors:?}"
    );
}

#[ignore = "needs the shared data, ONNX Runtime and MiniLM: run scripts/test.sh"]
#[test]
fn the_oracle_planner_walks_the_trained_followers_along_the_ground_truth_without_an_llm() {
    use flexvln::agents::flexvln::planner::check_action_space;
    use flexvln::agents::EndReason;
    use flexvln::benchmark::score::ScoringContext;
    use flexvln::benchmark::DatasetKind;

    let data = shared_data();
    ort_ready();
    let tmp = tempfile::tempdir().unwrap();
    let data_arg = data.to_string_lossy().to_string();
    let cfg = format!("{}/configs/oracle_reverie_val_unseen.toml", env!("CARGO_MANIFEST_DIR"));
    let out = tmp.path().join("oracle");
    let o = flexvln(&[
        "--data-dir",
        &data_arg,
        "eval",
        "--config",
        &cfg,
        "--limit",
        "24",
        "--out",
        &out.to_string_lossy(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let metrics: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("metrics.json")).unwrap()).unwrap();
    assert!(
        metrics["planner_source"]
            .as_str()
            .is_some_and(|s| s.contains("oracle planner")),
        "the ceiling is labelled: {metrics}"
    );
    for k in ["sr", "osr", "spl", "rgs", "rgspl"] {
        assert!(metrics[k].is_number(), "no {k} in {metrics}");
    }
    let ctx = ScoringContext::load(&DataRoot::at(&data), DatasetKind::Reverie, "val_unseen").unwrap();
    let recs = records(&out);
    assert_eq!(recs.len(), 24);
    let mut finished = 0;
    for r in &recs {
        assert!(r.error.is_none(), "{}: {:?}", r.instr_id, r.error);
        assert_eq!(r.llm_calls, 0, "no LLM at all");
        assert!((1..=10).contains(&r.planner_calls), "{}", r.planner_calls);
        let ep = ctx.episodes.iter().find(|e| e.instr_id == r.instr_id).unwrap();
        let goals = ep.goal_viewpoints();
        let last = r.trajectory.last().map(|s| s.viewpoint.as_str()).unwrap_or(&ep.start);
        match r.end_reason {
            // The oracle says Finished! only at a goal viewpoint.
            EndReason::Finished => {
                finished += 1;
                assert!(goals.contains(&last), "{}: finished at {last}, not a goal", r.instr_id);
                assert_eq!(r.plans.len() as u32, r.planner_calls - 1, "the last call is Finished!");
            }
            EndReason::PlannerBudget => assert_eq!(r.planner_calls, 10),
            other => assert_eq!(other, EndReason::StepCap, "{}", r.instr_id),
        }
        // The first guidance starts where the ground-truth path does, and every guidance is
        // in the action space, its moves decided by the summed logits.
        let first = &r.plans[0];
        assert!(first.thought.starts_with("oracle: the next "), "{}", first.thought);
        for p in &r.plans {
            check_action_space(&p.guidance).unwrap_or_else(|e| panic!("{}: {e}", p.guidance));
            assert!(p.feasible.is_none(), "nothing is verified");
            assert!(p.moves.iter().all(|m| m.decided_by == "summed"));
        }
        assert_eq!(
            r.target_phrase.as_deref(),
            Some(ep.instruction.as_str()),
            "ranked against the instruction"
        );
        assert!(r.pred_obj_id.is_some());
    }
    assert!(finished > 0, "some walks reach the goal");
    assert!(
        !out.join("ledger.jsonl").is_file()
            || std::fs::read_to_string(out.join("ledger.jsonl"))
                .unwrap()
                .trim()
                .is_empty()
    );
    // The report names the ceiling.
    let page = tmp.path().join("report/report.html");
    let o = flexvln(&[
        "--data-dir",
        &data_arg,
        "report",
        &out.to_string_lossy(),
        "--out",
        &page.to_string_lossy(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let md = std::fs::read_to_string(page.with_extension("md")).unwrap();
    assert!(md.contains("oracle planner, no LLM‡"), "{md}");
    assert!(
        md.contains("‡ oracle planner: each guidance written from the ground-truth path"),
        "{md}"
    );
}

#[test]
fn the_oracle_planner_refuses_a_verifier_and_the_follower_mode_naming_the_field() {
    let tmp = tempfile::tempdir().unwrap();
    let base = std::fs::read_to_string(format!(
        "{}/configs/oracle_reverie_val_unseen.toml",
        env!("CARGO_MANIFEST_DIR")
    ))
    .unwrap();
    let cases = [
        (
            base.replace("enabled = false", "enabled = true"),
            "verifier.enabled",
            "feasible by construction",
        ),
        (
            base.replace("max_steps = 50", "max_steps = 50\nmode = \"follower\""),
            "planner.source",
            "follower-only run",
        ),
    ];
    for (i, (text, field, why)) in cases.iter().enumerate() {
        let p = tmp.path().join(format!("bad{i}.toml"));
        std::fs::write(&p, text).unwrap();
        let e = flexvln::run::ExperimentConfig::load(&p).unwrap_err().to_string();
        assert!(e.contains(field) && e.contains(why), "{e}");
    }
    flexvln::run::ExperimentConfig::load(Path::new(&format!(
        "{}/configs/oracle_reverie_val_unseen.toml",
        env!("CARGO_MANIFEST_DIR")
    )))
    .unwrap();
}

/// SOON grounding (Table II's RGS/RGSPL): on a SOON file in the documented schema that the
/// test writes (SOON annotations are not public), over a toy scan with REVERIE-style boxes,
/// the located object's box gives the predicted heading and elevation.
#[ignore = "needs ONNX Runtime and MiniLM: run scripts/test.sh"]
#[test]
fn soon_episodes_predict_the_target_direction_from_the_located_objects_box() {
    ort_ready();
    let tmp = tempfile::tempdir().unwrap();
    let d = tmp.path();
    crate::support::toy_scan(d);
    std::fs::create_dir_all(d.join("reverie")).unwrap();
    // At d: a vase straight ahead in view 13 (heading 30°, level), a sofa in view 20.
    // Nothing is annotated at a.
    std::fs::write(
        d.join("reverie/BBoxes.json"),
        r#"{"toy_d": {"5": {"name": "vase", "visible_pos": [12, 13], "bbox2d": [[600, 100, 40, 80], [300, 200, 40, 80]]},
                      "6": {"name": "sofa", "visible_pos": [20], "bbox2d": [[0, 0, 300, 200]]}}}"#,
    )
    .unwrap();
    let target = |h: f64| {
        format!(
            r#"{{"center": {{"heading": {h}, "elevation": 0.0}}, "left_top": {{"heading": {}, "elevation": 0.05}}, "right_top": {{"heading": {}, "elevation": 0.05}}, "right_bottom": {{"heading": {}, "elevation": -0.05}}, "left_bottom": {{"heading": {}, "elevation": -0.05}}}}"#,
            h - 0.05,
            h + 0.05,
            h + 0.05,
            h - 0.05
        )
    };
    let vase = std::f64::consts::FRAC_PI_6;
    std::fs::create_dir_all(d.join("soon")).unwrap();
    std::fs::write(
        d.join("soon/val_unseen.jsonl"),
        format!(
            "{{\"path_id\": 1, \"scan\": \"toy\", \"path\": [\"d\"], \"heading\": 2.0, \"instructions\": [\"find the vase\"], \"bboxes\": [{{\"image_id\": \"d\", \"obj_name\": \"vase\", \"target\": {}}}]}}\n\
             {{\"path_id\": 2, \"scan\": \"toy\", \"path\": [\"a\"], \"heading\": 1.0, \"instructions\": [\"find the lamp\"], \"bboxes\": [{{\"image_id\": \"a\", \"target\": {}}}]}}\n",
            target(vase),
            target(1.0)
        ),
    )
    .unwrap();
    let cfg = d.join("soon.toml");
    std::fs::write(
        &cfg,
        "[run]\ndataset = \"soon\"\nsplit = \"val_unseen\"\nconcurrency = 2\n[planner]\nsource = \"oracle\"\n[verifier]\nenabled = false\n\
         [follower]\nmodels = [\"builtin:keyword-direction\"]\nensemble = \"summed\"\n[locator]\nranker = \"minilm\"\n",
    )
    .unwrap();
    let out = d.join("run");
    let o = flexvln(&[
        "--data-dir",
        &d.to_string_lossy(),
        "eval",
        "--config",
        &cfg.to_string_lossy(),
        "--out",
        &out.to_string_lossy(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let recs = records(&out);
    let by = |id: &str| recs.iter().find(|r| r.instr_id == id).unwrap();
    // At d the vase (most like "find the vase") is located: its box centre, view 13's direction.
    let r = by("1_0");
    let (h, e) = (r.obj_heading.unwrap(), r.obj_elevation.unwrap());
    assert!((h - vase).abs() < 1e-9 && e.abs() < 1e-9, "{h} {e}");
    // At a nothing is annotated: the direction the agent faces, level.
    let r = by("2_0");
    assert_eq!((r.obj_heading, r.obj_elevation), (Some(1.0), Some(0.0)));
    let sub: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("submission.json")).unwrap()).unwrap();
    let first = sub.as_array().unwrap().iter().find(|e| e["instr_id"] == "1_0").unwrap();
    assert!((first["trajectory"]["obj_heading"][0].as_f64().unwrap() - vase).abs() < 1e-9);
    let m: serde_json::Value = serde_json::from_slice(&std::fs::read(out.join("metrics.json")).unwrap()).unwrap();
    assert_eq!((m["sr"].as_f64(), m["rgs"].as_f64()), (Some(100.0), Some(100.0)), "{m}");
    assert!(m["rgspl"].is_number(), "{m}");
}
