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
    // The server dies (SIGKILL): a run against it is refused before its directory is made,
    // naming the follower (an outage is never an episode's outcome).
    let url = server.url.clone();
    drop(server);
    let dead = tmp.path().join("dead");
    std::fs::create_dir_all(&dead).unwrap();
    let err = eval(
        &root,
        &EvalOptions {
            config: follower_config(&dead, &[&url], ""),
            out: dead.join("run"),
            limit: Some(3),
            ..Default::default()
        },
    )
    .unwrap_err()
    .to_string();
    assert!(
        err.contains("follower.models[0]") && err.contains("cannot connect"),
        "{err}"
    );
    assert!(!dead.join("run").exists());
}

#[ignore = "needs the shared data: run scripts/test.sh"]
#[test]
fn a_follower_server_that_breaks_the_protocol_is_an_infrastructure_failure_with_the_reason() {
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
    // A follower server answering nonsense is not the agent's doing: the episodes are not
    // recorded (nor scored) but listed in failures.jsonl with the reason, for --resume.
    assert!(records(&tmp.path().join("run")).is_empty());
    let failures = std::fs::read_to_string(tmp.path().join("run/failures.jsonl")).unwrap();
    // Six episodes, or five when the circuit breaker (5 in a row) stopped the sixth.
    assert!((5..=6).contains(&failures.lines().count()), "{failures}");
    assert!(
        failures.contains(&url) && failures.contains("logits for") && failures.contains("\"infrastructure\""),
        "{failures}"
    );
}

/// `GET {url}{path}` as JSON.
fn get_json(url: &str, path: &str) -> serde_json::Value {
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    rt.block_on(async {
        let r = reqwest::get(format!("{url}{path}")).await.unwrap();
        assert!(r.status().is_success(), "GET {path}: {}", r.status());
        r.json::<serde_json::Value>().await.unwrap()
    })
}

/// The first R2R val_unseen episode's scan graph, follower world and path (by index).
fn first_r2r_episode(
    data: &Path,
) -> (
    flexvln::benchmark::Episode,
    std::sync::Arc<flexvln::env::NavGraph>,
    std::sync::Arc<flexvln::agents::flexvln::followers::world::FollowerWorld>,
) {
    use flexvln::agents::flexvln::followers::world::{FollowerWorld, RegionIndex};
    use flexvln::benchmark::objects::ObjectIndex;
    let root = DataRoot::at(data);
    let ctx =
        flexvln::benchmark::score::ScoringContext::load(&root, flexvln::benchmark::DatasetKind::R2r, "val_unseen")
            .unwrap();
    let ep = ctx.episodes[0].clone();
    let g = ctx.graphs[&ep.scan].clone();
    let graphs: std::collections::HashMap<String, std::sync::Arc<flexvln::env::NavGraph>> =
        [(ep.scan.clone(), g.clone())].into_iter().collect();
    let objects = ObjectIndex::load(&root.reverie_bboxes()).unwrap();
    let regions = RegionIndex::load(&root).unwrap();
    let world = std::sync::Arc::new(FollowerWorld::build(&graphs, &objects, &regions));
    (ep, g, world)
}

#[ignore = "needs the shared data, ONNX Runtime: run scripts/test.sh"]
#[test]
fn a_second_guidance_starts_at_its_own_first_clause_in_the_trained_features() {
    use flexvln::agents::flexvln::followers::features::{ParsedInstruction, StepState, TextKind, ROW_FEATURES};
    let data = shared_data();
    ort_ready();
    let (ep, g, world) = first_r2r_episode(&data);
    let places = world.scan(&ep.scan).unwrap();
    let path: Vec<_> = ep.gt_path.iter().map(|v| g.ix(v).unwrap()).collect();
    let first = "Walk forward past the table, then go through the doorway.";
    let second = "Turn left into the bedroom and stop by the bed.";
    let text = format!("{first} {second}");
    let model = FollowerModel::load(&followers_root().join("xmodal")).unwrap();
    let spec = &model.spec;
    let state = StepState {
        graph: &g,
        places,
        current: path[2],
        heading: g.heading(path[1], path[2]),
        moves: 0,
        visited: &path[..3],
    };
    let col = |name: &str| ROW_FEATURES.iter().position(|f| *f == name).unwrap();
    let v = spec.vocab.len();
    let width = spec.width();
    let bow_cur = width - 2 * v; // xmodal: the current clause's bag, then the next one's
    let concat = spec.rows(
        &ParsedInstruction::parse_at(&text, first.len() + 1, TextKind::Guidance),
        &state,
    );
    let alone = spec.rows(&ParsedInstruction::parse(second, TextKind::Guidance), &state);
    let old = spec.rows(&ParsedInstruction::parse(&text, TextKind::Guidance), &state); // the v1 pointer
    let left = spec.vocab.words.iter().position(|w| w == "left").unwrap();
    let table = spec.vocab.words.iter().position(|w| w == "table").unwrap();
    for r in 0..concat.targets.len() {
        let (c, a, o) = (
            &concat.data[r * width..(r + 1) * width],
            &alone.data[r * width..(r + 1) * width],
            &old.data[r * width..(r + 1) * width],
        );
        // The current clause is the second guidance's first: "turn left into the bedroom".
        assert_eq!(c[bow_cur + left], 1.0, "row {r}: cur bag has `left`");
        assert_eq!(c[bow_cur + table], 0.0, "row {r}: cur bag has no `table`");
        assert_eq!(
            &c[bow_cur..],
            &a[bow_cur..],
            "row {r}: bags as for the second guidance alone"
        );
        for f in [
            "cur_dir",
            "cur_room",
            "next_obj_at",
            "pointer",
            "words",
            "clauses",
            "guid_room",
        ] {
            assert_eq!(c[col(f)], a[col(f)], "row {r}: {f}");
        }
        assert_eq!(c[col("pointer")], 0.0);
        // The earlier guidance is context: its words and clause count are there.
        assert!(c[col("earlier_words")] > 0.0 && c[col("earlier_clauses")] == 2.0 / 8.0);
        assert_eq!(a[col("earlier_words")], 0.0);
        // The whole text from its start (what v1 did at a new guidance) points at the first
        // guidance's first clause: "walk forward past the table".
        assert_eq!(o[bow_cur + table], 1.0, "row {r}: the v1 pointer");
    }
    // The walk so far is the previous guidance's: 2 moves before, none in this one.
    assert_eq!(concat.data[col("travelled")], 0.0);
    assert!(concat.data[col("travelled_before")] > 0.0);
}

#[ignore = "needs the shared data, ONNX Runtime: run scripts/test.sh"]
#[test]
fn without_the_map_a_new_guidance_resets_the_reference_servers_map_over_http() {
    use flexvln::agents::flexvln::followers::ensemble::{Follower, FollowerInput};
    use flexvln::agents::flexvln::followers::features::TextKind;
    use flexvln::agents::flexvln::followers::http::{HttpFollowerClient, SessionState, StepAt};
    use flexvln::agents::flexvln::followers::model::OnnxFollower;
    let data = shared_data();
    ort_ready();
    // Topo scores the whole frontier of its map, so a map that was not reset shows.
    let server = serve(&data, "builtin:topo");
    let (ep, g, world) = first_r2r_episode(&data);
    let path: Vec<_> = ep.gt_path.iter().map(|v| g.ix(v).unwrap()).collect();
    assert!(path.len() >= 4);
    let first = "Walk past the café table, then go through the doorway.";
    let second = "Turn left and stop by the bed.";
    let text = format!("{first} {second}");
    let start = first.len() + 1;
    let client = HttpFollowerClient::new(&server.url, std::time::Duration::from_secs(20)).unwrap();
    let mut local = OnnxFollower::new(
        "topo".into(),
        FollowerModel::load(&followers_root().join("topo")).unwrap(),
        world,
    );
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    let heading = |i: usize| {
        if i == 0 {
            ep.heading
        } else {
            g.heading(path[i - 1], path[i])
        }
    };
    let at = |i: usize, instruction: &'static str, guidance_index: usize, keep_map: bool, moves: usize| StepAt {
        scan: &ep.scan,
        graph: &g,
        start: path[0],
        current: path[i],
        heading: heading(i),
        instruction,
        guidance_start: if guidance_index == 0 { 0 } else { start },
        kind: TextKind::Guidance,
        guidance_index,
        keep_map,
        moves,
    };
    let text: &'static str = Box::leak(text.into_boxed_str());
    let first: &'static str = Box::leak(first.to_string().into_boxed_str());
    for (episode, keep_map) in [("no-map", false), ("map", true)] {
        // The first guidance: three viewpoints walked.
        for i in 0..3 {
            rt.block_on(client.step(episode, &at(i, first, 0, keep_map, i)))
                .unwrap();
        }
        let ids = get_json(&server.url, "/sessions");
        let id = ids["sessions"]
            .as_array()
            .unwrap()
            .last()
            .unwrap()
            .as_str()
            .unwrap()
            .to_string();
        let s: SessionState = serde_json::from_value(get_json(&server.url, &format!("/sessions/{id}"))).unwrap();
        assert_eq!(s.trajectory, ep.gt_path[..3].to_vec());
        assert_eq!(
            (s.instruction.as_str(), s.start, s.kind),
            (first, 0, TextKind::Guidance)
        );
        // The second guidance, after the first.
        let remote = rt.block_on(client.step(episode, &at(2, text, 1, keep_map, 0))).unwrap();
        let s: SessionState = serde_json::from_value(get_json(&server.url, &format!("/sessions/{id}"))).unwrap();
        assert_eq!(s.instruction, text);
        // `start` travels in characters: "café" is one more byte than characters.
        assert_eq!(s.start, first.chars().count() + 1);
        assert_eq!(s.start + 1, start);
        let map: Vec<_> = if keep_map { path[..3].to_vec() } else { vec![path[2]] };
        assert_eq!(
            s.trajectory,
            map.iter().map(|&n| g.id(n).to_string()).collect::<Vec<_>>(),
            "{episode}: the server's map"
        );
        // The same model in process, given the same map, gives the same logits.
        let nothing = |_| Vec::new();
        let want = local
            .propose(&FollowerInput {
                scan: &ep.scan,
                graph: &g,
                current: path[2],
                heading: heading(2),
                guidance: text,
                guidance_start: start,
                kind: TextKind::Guidance,
                moves: 0,
                visited: &map,
                objects_at: &nothing,
            })
            .unwrap();
        // Equal up to the last digit of the JSON round trip (serde_json's default parser is
        // not correctly rounded in every case).
        let close = |a: &[f64], b: &[f64]| a.len() == b.len() && a.iter().zip(b).all(|(x, y)| (x - y).abs() <= 1e-9);
        assert!(
            close(&remote.logits, &want.logits),
            "{episode}: {:?} {:?}",
            remote.logits,
            want.logits
        );
        assert!(close(&[remote.stop], &[want.stop]), "{episode}");
        // A step of the same guidance sends no new instruction: the map grows again.
        rt.block_on(client.step(episode, &at(3, text, 1, keep_map, 1))).unwrap();
        let s: SessionState = serde_json::from_value(get_json(&server.url, &format!("/sessions/{id}"))).unwrap();
        assert_eq!(s.trajectory.len(), map.len() + 1, "{episode}");
        rt.block_on(client.end(episode)).unwrap();
    }
    // An old client's instruction (no `start`, no `reset_map`) is still understood, and a
    // `start` past the end is refused with the field named.
    let rt2 = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    rt2.block_on(async {
        let http = reqwest::Client::new();
        let s: serde_json::Value = http
            .post(format!("{}/sessions", server.url))
            .json(&serde_json::json!({"episode": "old", "scan": ep.scan, "viewpoint": ep.start, "heading": 0.0}))
            .send()
            .await
            .unwrap()
            .json()
            .await
            .unwrap();
        let id = s["session"].as_str().unwrap();
        let put = |body: serde_json::Value| {
            http.put(format!("{}/sessions/{id}/instruction", server.url))
                .json(&body)
                .send()
        };
        assert!(put(serde_json::json!({"instruction": "Walk forward."}))
            .await
            .unwrap()
            .status()
            .is_success());
        let at = format!("{}/sessions/{id}", server.url);
        let state = |http: reqwest::Client| {
            let at = at.clone();
            async move { http.get(at).send().await.unwrap().json::<SessionState>().await.unwrap() }
        };
        // No `kind`: a planner's guidance, as before the field.
        assert_eq!(state(http.clone()).await.kind, TextKind::Guidance);
        assert!(
            put(serde_json::json!({"instruction": "Walk forward.", "kind": "instruction"}))
                .await
                .unwrap()
                .status()
                .is_success()
        );
        assert_eq!(state(http.clone()).await.kind, TextKind::Instruction);
        let r = put(serde_json::json!({"instruction": "Walk.", "kind": "sentence"}))
            .await
            .unwrap();
        assert_eq!(r.status(), 400);
        let body = r.text().await.unwrap();
        assert!(body.contains("kind") || body.contains("variant"), "{body}");
        let r = put(serde_json::json!({"instruction": "Walk.", "start": 9}))
            .await
            .unwrap();
        assert_eq!(r.status(), 400);
        let body = r.text().await.unwrap();
        assert!(body.contains("start") && body.contains("past the end"), "{body}");
    });
}

#[ignore = "needs the shared data, ONNX Runtime: run scripts/test.sh"]
#[test]
fn a_remote_follower_walks_as_the_local_one_when_the_map_is_not_kept() {
    use flexvln::llm::mock::{MockConfig, MockServer, Responder};
    let data = shared_data();
    ort_ready();
    let server = serve(&data, "builtin:topo");
    let llm = MockServer::spawn(MockConfig {
        responder: Responder::from_fn(flexvln::agents::flexvln::scripted::reply),
        ..Default::default()
    })
    .unwrap();
    let tmp = tempfile::tempdir().unwrap();
    let root = DataRoot::at(&data);
    let run = |name: &str, model: &str, keep_map: bool| {
        let dir = tmp.path().join(name);
        std::fs::create_dir_all(&dir).unwrap();
        let config = dir.join("exp.toml");
        std::fs::write(
            &config,
            format!(
                "[llm.models.m]\nbase_url = \"{}\"\nmodel = \"mock-model\"\n\
                 [llm.roles]\nplanner = \"m\"\nverifier = \"m\"\narbiter = \"m\"\nlocator = \"m\"\nperception = \"m\"\n\
                 [llm.retry]\nbase_delay_ms = 1\nmax_delay_ms = 5\n\
                 [run]\ndataset = \"reverie\"\nsplit = \"val_unseen\"\nconcurrency = 4\n[locator]\nranker = \"none\"\n\
                 [perception]\nposition = \"planner\"\n\
                 [follower]\nmodels = [\"{model}\"]\nensemble = \"summed\"\nmax_moves = 2\nkeep_map = {keep_map}\n",
                llm.base_url()
            ),
        )
        .unwrap();
        eval(
            &root,
            &EvalOptions {
                config,
                out: dir.join("run"),
                limit: Some(8),
                ..Default::default()
            },
        )
        .unwrap();
        let mut recs = records(&dir.join("run"));
        recs.sort_by(|a, b| a.instr_id.cmp(&b.instr_id));
        recs
    };
    let walks = |rs: &[EpisodeRecord]| -> Vec<Vec<String>> {
        rs.iter()
            .map(|r| r.trajectory.iter().map(|s| s.viewpoint.clone()).collect())
            .collect()
    };
    let remote = run("remote", &server.url, false);
    let local = run("local", "builtin:topo", false);
    assert!(
        remote.iter().chain(&local).all(|r| r.error.is_none()),
        "{:?}",
        remote.iter().chain(&local).find_map(|r| r.error.clone())
    );
    // Several guidances an episode, later ones with moves: the reset had something to do.
    assert!(
        local
            .iter()
            .any(|r| r.plans.iter().skip(1).any(|p| !p.moves.is_empty())),
        "no episode moved on a second guidance"
    );
    assert_eq!(
        walks(&remote),
        walks(&local),
        "the server forgets its map at each guidance"
    );
    // The map matters in these episodes: kept, the walks differ; so a server that ignored
    // the reset (what the protocol could not say before) would fail the comparison above.
    let kept = run("kept", "builtin:topo", true);
    assert_ne!(walks(&kept), walks(&local), "keep_map makes no difference here");
}

#[ignore = "needs the shared data, ONNX Runtime: run scripts/test.sh"]
#[test]
fn the_rows_say_whether_the_text_is_a_dataset_instruction_or_a_guidance_and_http_carries_it() {
    use flexvln::agents::flexvln::followers::ensemble::{Follower, FollowerInput};
    use flexvln::agents::flexvln::followers::features::{ParsedInstruction, StepState, TextKind, ROW_FEATURES};
    use flexvln::agents::flexvln::followers::http::{HttpFollowerClient, StepAt};
    use flexvln::agents::flexvln::followers::model::OnnxFollower;
    let data = shared_data();
    ort_ready();
    let (ep, g, world) = first_r2r_episode(&data);
    let places = world.scan(&ep.scan).unwrap();
    let path: Vec<_> = ep.gt_path.iter().map(|v| g.ix(v).unwrap()).collect();
    let text = "Go to the bedroom and stop by the bed.";
    let col = ROW_FEATURES.iter().position(|f| *f == "is_instruction").unwrap();
    for name in ["xmodal", "history", "topo"] {
        let model = FollowerModel::load(&followers_root().join(name)).unwrap();
        let spec = &model.spec;
        let state = StepState {
            graph: &g,
            places,
            current: path[1],
            heading: g.heading(path[0], path[1]),
            moves: 1,
            visited: &path[..2],
        };
        let whole = spec.rows(&ParsedInstruction::parse(text, TextKind::Instruction), &state);
        let guidance = spec.rows(&ParsedInstruction::parse(text, TextKind::Guidance), &state);
        let w = spec.width();
        assert_eq!(whole.targets, guidance.targets);
        for r in 0..whole.targets.len() {
            let (a, b) = (&whole.data[r * w..(r + 1) * w], &guidance.data[r * w..(r + 1) * w]);
            assert_eq!((a[col], b[col]), (1.0, 0.0), "{name} row {r}");
            let differ: Vec<usize> = (0..w).filter(|&i| a[i] != b[i]).collect();
            assert_eq!(differ, [col], "{name} row {r}: only the flag differs");
        }
    }
    // Over HTTP the flag reaches the reference server: its logits are the in-process
    // model's for the same kind, and the two kinds score differently.
    let server = serve(&data, "builtin:history");
    let client = HttpFollowerClient::new(&server.url, std::time::Duration::from_secs(20)).unwrap();
    let mut local = OnnxFollower::new(
        "history".into(),
        FollowerModel::load(&followers_root().join("history")).unwrap(),
        world.clone(),
    );
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    let nothing = |_| Vec::new();
    let mut stops = Vec::new();
    for (episode, kind) in [("whole", TextKind::Instruction), ("guidance", TextKind::Guidance)] {
        let at = |i: usize| StepAt {
            scan: &ep.scan,
            graph: &g,
            start: path[0],
            current: path[i],
            heading: if i == 0 {
                ep.heading
            } else {
                g.heading(path[i - 1], path[i])
            },
            instruction: text,
            guidance_start: 0,
            kind,
            guidance_index: 0,
            keep_map: true,
            moves: i,
        };
        rt.block_on(client.step(episode, &at(0))).unwrap();
        let remote = rt.block_on(client.step(episode, &at(1))).unwrap();
        let want = local
            .propose(&FollowerInput {
                scan: &ep.scan,
                graph: &g,
                current: path[1],
                heading: g.heading(path[0], path[1]),
                guidance: text,
                guidance_start: 0,
                kind,
                moves: 1,
                visited: &path[..2],
                objects_at: &nothing,
            })
            .unwrap();
        // Equal up to the last digit of the JSON round trip.
        let close = |a: &[f64], b: &[f64]| a.len() == b.len() && a.iter().zip(b).all(|(x, y)| (x - y).abs() <= 1e-9);
        assert!(
            close(&remote.logits, &want.logits) && close(&[remote.stop], &[want.stop]),
            "{episode}: {:?} {} against {:?} {}",
            remote.logits,
            remote.stop,
            want.logits,
            want.stop
        );
        stops.push(remote.stop);
        rt.block_on(client.end(episode)).unwrap();
    }
    assert_ne!(stops[0], stops[1], "the model reads the flag");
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
    crate::support::toy_regions(d);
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
