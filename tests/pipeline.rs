//! Full episodes of the FlexVLN pipeline through real HTTP against the mock endpoint, with
//! replies written to exercise each branch.

use serde_json::Value;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;

use flexvln::agents::EpisodeRecord;
use flexvln::datadir::DataRoot;
use flexvln::llm::mock::{MockConfig, MockServer, Responder};
use flexvln::run::{eval, EvalOptions};

use crate::support::{flexvln, shared_data, stderr};

pub(crate) fn text_of(body: &Value, i: usize) -> String {
    let c = &body["messages"][i]["content"];
    c.as_str().map(str::to_string).unwrap_or_else(|| c.to_string())
}

/// Which prompt a request comes from, by its system message.
pub(crate) fn role(body: &Value) -> &'static str {
    let sys = text_of(body, 0);
    if sys.contains("candidate actions") {
        "arbiter"
    } else if sys.contains("You are a navigation agent") {
        "planner"
    } else if sys.contains("navigation guidance can be carried out") {
        "verifier"
    } else if sys.contains("extract the target object") {
        "locator"
    } else if sys.contains("kind of place") {
        "perception"
    } else {
        "unknown"
    }
}

fn write_config(dir: &Path, url: &str, extra: &str) -> PathBuf {
    let p = dir.join("exp.toml");
    let text = format!(
        "[llm.models.m]\nbase_url = \"{url}\"\nmodel = \"mock-model\"\nprice_input_per_mtok = 1.0\nprice_output_per_mtok = 2.0\n\
         [llm.roles]\nplanner = \"m\"\nverifier = \"m\"\narbiter = \"m\"\nlocator = \"m\"\nperception = \"m\"\n\
         [llm.retry]\nbase_delay_ms = 1\nmax_delay_ms = 5\n[llm.cache]\nmode = \"off\"\n\
         [run]\ndataset = \"reverie\"\nsplit = \"val_unseen\"\nconcurrency = 4\n{extra}"
    );
    std::fs::write(&p, text).unwrap();
    p
}

fn records(out: &Path) -> Vec<EpisodeRecord> {
    std::fs::read_to_string(out.join("episodes.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}

fn run(
    data: &Path,
    responder: Responder,
    extra: &str,
    limit: usize,
) -> (tempfile::TempDir, flexvln::run::EvalSummary, MockServer) {
    let server = MockServer::spawn(MockConfig {
        responder,
        ..Default::default()
    })
    .unwrap();
    let dir = tempfile::tempdir().unwrap();
    let config = write_config(dir.path(), &server.base_url(), extra);
    let opts = EvalOptions {
        config,
        out: dir.path().join("run"),
        limit: Some(limit),
        ..Default::default()
    };
    let summary = eval(&DataRoot::at(data), &opts).unwrap();
    (dir, summary, server)
}

/// A well-behaved model: one guidance, then `Finished!`.
pub(crate) fn polite(body: &Value) -> String {
    match role(body) {
        "planner" if text_of(body, 1).contains("Navigation History:\n(none)") => {
            "Thought: I should look around.\nDirection: Front\nGuidance: Go forward and stop.".into()
        }
        "planner" => "Thought: the target should be here.\nFinished!".into(),
        "verifier" => "Feasible: Yes\nReason: the way is open.".into(),
        "arbiter" => "A".into(),
        "locator" => "Target: table".into(),
        "perception" => "Position: a hallway".into(),
        _ => "?".into(),
    }
}

#[ignore = "needs the shared data and the models (ONNX Runtime, MiniLM): run scripts/test.sh"]
#[test]
fn episodes_run_end_to_end_into_a_complete_run_directory() {
    let data = shared_data();
    let (dir, s, server) = run(&data, Responder::from_fn(polite), "", 3);
    assert_eq!(s.episodes, 3);
    assert_eq!(s.end_reasons.get("finished"), Some(&3), "{:?}", s.end_reasons);
    let out = dir.path().join("run");
    for f in [
        "manifest.json",
        "episodes.jsonl",
        "ledger.jsonl",
        "submission.json",
        "metrics.json",
    ] {
        assert!(out.join(f).is_file(), "{f} missing");
    }
    let manifest: Value = serde_json::from_slice(&std::fs::read(out.join("manifest.json")).unwrap()).unwrap();
    assert_eq!(manifest["episodes"].as_array().unwrap().len(), 3);
    assert_eq!(manifest["config_sha256"].as_str().unwrap().len(), 64);
    assert!(manifest["prompts"]["planner/role"].is_string());
    let recs = records(&out);
    assert_eq!(recs.len(), 3);
    for r in &recs {
        assert_eq!(r.plans.len(), 1);
        assert_eq!(r.plans[0].guidance, "Go forward and stop.");
        assert_eq!(r.plans[0].feasible, Some(true));
        assert_eq!(r.planner_calls, 2);
        assert_eq!(r.target_phrase.as_deref(), Some("table"));
        assert!(r.pred_obj_id.is_some());
    }
    // Calls by role: 2 planner, 1 verifier, 1 locator per episode, positions once per viewpoint.
    let by_role = &s.ledger.by_role;
    assert_eq!(by_role["planner"].calls, 6);
    assert_eq!(by_role["verifier"].calls, 3);
    assert_eq!(by_role["locator"].calls, 3);
    assert!(by_role["perception"].calls >= 1);
    assert_eq!(s.ledger.total.calls as usize, server.request_count());
    // metrics.json is what `flexvln score` says of submission.json.
    let m: Value = serde_json::from_slice(&std::fs::read(out.join("metrics.json")).unwrap()).unwrap();
    let o = flexvln(&[
        "--data-dir",
        data.to_str().unwrap(),
        "score",
        "--dataset",
        "reverie",
        "--split",
        "val_unseen",
        "--allow-missing",
        "--json",
        out.join("submission.json").to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let scored: Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(scored["sr"], m["sr"]);
    assert_eq!(m["episodes"], 3);
    // The planner saw the paper's observation text.
    let first_plan = server
        .requests()
        .into_iter()
        .find(|r| role(&r.body) == "planner")
        .unwrap();
    let user = text_of(&first_plan.body, 1);
    assert!(
        user.contains("Height off ground is") && user.contains("Objects in 3m:") && user.contains("A hallway."),
        "{user}"
    );
}

#[ignore = "needs the shared data and the models (ONNX Runtime, MiniLM): run scripts/test.sh"]
#[test]
fn an_infeasible_guidance_goes_back_to_the_planner_with_the_reason() {
    let data = shared_data();
    let verdicts = Arc::new(AtomicUsize::new(0));
    let v = verdicts.clone();
    let responder = Responder::from_fn(move |body| match role(body) {
        "verifier" if v.fetch_add(1, Ordering::SeqCst) == 0 => {
            "Feasible: No\nReason: a closed door blocks the way.".into()
        }
        "planner" if text_of(body, 1).contains("not feasible") => {
            "Thought: try elsewhere.\nDirection: Left\nGuidance: Turn left and stop.".into()
        }
        "planner" if text_of(body, 1).contains("Navigation History:\n(none)") => {
            "Thought: t.\nDirection: Front\nGuidance: Go forward and stop.".into()
        }
        _ => polite(body),
    });
    let (dir, s, server) = run(&data, responder, "[locator]\nranker = \"none\"\n", 1);
    assert_eq!(s.end_reasons.get("finished"), Some(&1), "{:?}", s.end_reasons);
    let r = &records(&dir.path().join("run"))[0];
    assert_eq!(r.plans.len(), 2);
    assert_eq!(
        (r.plans[0].feasible, r.plans[0].verdict_reason.as_deref()),
        (Some(false), Some("a closed door blocks the way."))
    );
    assert!(
        r.plans[0].moves.is_empty(),
        "nothing is executed after an infeasible verdict"
    );
    assert_eq!(
        (r.plans[1].guidance.as_str(), r.plans[1].direction.as_str()),
        ("Turn left and stop.", "left")
    );
    let replans: Vec<String> = server
        .requests()
        .iter()
        .filter(|q| role(&q.body) == "planner")
        .map(|q| text_of(&q.body, 1))
        .collect();
    assert!(replans[1].contains("a closed door blocks the way"), "{}", replans[1]);
    assert!(r.pred_obj_id.is_none(), "ranker = none: navigation only");
}

#[ignore = "needs the shared data and the models (ONNX Runtime, MiniLM): run scripts/test.sh"]
#[test]
fn a_guidance_outside_the_action_space_is_reasked_and_unparseable_answers_end_the_episode() {
    let data = shared_data();
    let asked = Arc::new(AtomicUsize::new(0));
    let a = asked.clone();
    let responder = Responder::from_fn(move |body| match role(body) {
        "planner" if a.fetch_add(1, Ordering::SeqCst) == 0 => {
            "Thought: t.\nDirection: Front\nGuidance: Walk to the kitchen.".into()
        }
        _ => polite(body),
    });
    let (_dir, s, server) = run(&data, responder, "[locator]\nranker = \"none\"\n", 1);
    assert_eq!(s.end_reasons.get("finished"), Some(&1));
    let planner: Vec<Value> = server
        .requests()
        .into_iter()
        .filter(|q| role(&q.body) == "planner")
        .map(|q| q.body)
        .collect();
    // The re-ask carries the bad answer and the reason back.
    let reask = planner[1]["messages"].as_array().unwrap();
    assert_eq!(reask.len(), 4);
    assert!(reask[3]["content"]
        .as_str()
        .unwrap()
        .contains("does not start with an action phrase"));
    assert_eq!(s.ledger.total.reasks, 1);

    // A model that never answers in the format: the episode ends with the reason recorded.
    let (dir, s, _server) = run(
        &data,
        Responder::from_fn(|body| {
            if role(body) == "planner" {
                "I think we should go.".into()
            } else {
                polite(body)
            }
        }),
        "[locator]\nranker = \"none\"\n[planner]\nmax_reasks = 1\n",
        1,
    );
    assert_eq!(s.end_reasons.get("error"), Some(&1), "{:?}", s.end_reasons);
    let r = &records(&dir.path().join("run"))[0];
    assert!(
        r.error.as_deref().unwrap().contains("still unusable after 2 ask(s)"),
        "{:?}",
        r.error
    );
    assert_eq!(r.trajectory.len(), 1, "the episode stays at its start");
}

#[ignore = "needs the shared data and the models (ONNX Runtime, MiniLM): run scripts/test.sh"]
#[test]
fn budgets_end_episodes_with_their_reason() {
    let data = shared_data();
    // A planner that never finishes: the planner-call budget ends it.
    let restless = Responder::from_fn(|body| match role(body) {
        "planner" => "Thought: keep going.\nDirection: Front\nGuidance: Go forward.".into(),
        _ => polite(body),
    });
    let (dir, s, _) = run(
        &data,
        restless,
        "[locator]\nranker = \"none\"\n[planner]\nmax_calls = 3\n[verifier]\nenabled = false\n",
        2,
    );
    let errs: Vec<_> = records(&dir.path().join("run"))
        .into_iter()
        .filter_map(|r| r.error)
        .collect();
    assert_eq!(
        s.end_reasons.get("planner_budget"),
        Some(&2),
        "{:?} {errs:?}",
        s.end_reasons
    );
    for r in records(&dir.path().join("run")) {
        assert_eq!(r.planner_calls, 3);
        assert!(r.plans.iter().all(|p| p.feasible.is_none()), "verifier disabled");
        assert!(r.trajectory.len() > 1, "the followers moved");
    }
    assert!(!s.ledger.by_role.contains_key("verifier"));
    // Disagreeing followers were arbitrated by the LLM, and every arbitration is recorded.
    let arbitrations: u32 = records(&dir.path().join("run")).iter().map(|r| r.arbitrations).sum();
    assert!(
        arbitrations > 0,
        "the keyword followers disagree somewhere along these walks"
    );
    // The arbiter was asked through the gateway. (Its choice is not always a move: the mock
    // answers option A, which with the version-3 followers is often the first follower's stop.)
    assert!(
        s.ledger.by_role.contains_key("arbiter"),
        "{:?}",
        s.ledger.by_role.keys()
    );
    assert_eq!(
        s.ledger.by_role.get("arbiter").map(|t| t.calls as u32).unwrap_or(0),
        arbitrations
    );
}

#[test]
fn every_config_file_parses_and_names_a_model_for_each_role_it_uses() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("configs");
    let mut n = 0;
    for entry in std::fs::read_dir(&dir).unwrap() {
        let p = entry.unwrap().path();
        if p.extension().is_some_and(|e| e == "toml") {
            if p.file_name().unwrap().to_str().unwrap().starts_with("sweep_") {
                continue; // sweep files: tests/sweep.rs
            }
            let cfg = flexvln::run::ExperimentConfig::load(&p).unwrap_or_else(|e| panic!("{e}"));
            if p.file_name().unwrap().to_str().unwrap().starts_with("llm_") {
                continue;
            }
            cfg.check_roles(&p).unwrap_or_else(|e| panic!("{e}"));
            // The paper's loop (issue 15 item 5) in every shipped experiment but the local
            // SmolLM2 ones, which keep the loop their results row was measured with.
            let name = p.file_name().unwrap().to_str().unwrap();
            if cfg.run.mode == flexvln::run::config::RunMode::Flexvln && !name.contains("local_smollm2") {
                assert!(
                    cfg.run.max_steps.is_none_or(|m| m >= 50),
                    "{name}: run.max_steps = {:?} cuts the paper's 10 x 5 moves",
                    cfg.run.max_steps
                );
                assert!(!cfg.follower.face_direction, "{name}: follower.face_direction");
                assert_eq!(
                    cfg.locator.tie_break,
                    flexvln::agents::flexvln::locator::config::TieBreak::MostViews,
                    "{name}: locator.tie_break"
                );
            }
            n += 1;
        }
    }
    assert!(n >= 19, "the paper settings and the ablations: {n}");
    let p = dir.join("ablation_no_verification.toml");
    assert!(!flexvln::run::ExperimentConfig::load(&p).unwrap().verifier.enabled);
    // A pipeline key misspelt is an error naming it.
    let tmp = tempfile::tempdir().unwrap();
    let bad = tmp.path().join("bad.toml");
    std::fs::write(&bad, "[llm.models.m]\nmodel = \"x\"\n[follower]\nkeep_mapp = true\n").unwrap();
    let err = flexvln::run::ExperimentConfig::load(&bad).unwrap_err().to_string();
    assert!(err.contains("bad.toml") && err.contains("keep_mapp"), "{err}");
    std::fs::write(&bad, "[llm.models.m]\nmodel = \"x\"\n").unwrap();
    let cfg = flexvln::run::ExperimentConfig::load(&bad).unwrap();
    let err = cfg.check_roles(&bad).unwrap_err().to_string();
    assert!(err.contains("llm.roles.planner"), "{err}");
}

#[ignore = "needs the shared data and the models (ONNX Runtime, MiniLM): run scripts/test.sh"]
#[test]
fn the_precomputed_source_feeds_the_planner_and_a_missing_observation_ends_the_episode() {
    let data = shared_data();
    // The first REVERIE val_unseen episode's start, facing its start heading's bucket.
    let eps = flexvln::benchmark::datasets::load(
        &DataRoot::at(&data),
        flexvln::benchmark::DatasetKind::Reverie,
        "val_unseen",
        None,
    )
    .unwrap();
    let ep = &eps[0];
    let b = flexvln::agents::flexvln::perception::precomputed::bucket(ep.heading);
    let server = MockServer::spawn(MockConfig {
        responder: Responder::from_fn(polite),
        ..Default::default()
    })
    .unwrap();
    let dir = tempfile::tempdir().unwrap();
    let views = r#"[{"sector": "front", "scene": "a long dining table", "objects": ["table"]}, {"sector": "right"}, {"sector": "back"}, {"sector": "left"}]"#;
    std::fs::write(dir.path().join("obs.jsonl"), format!("{{\"scan\": \"{}\", \"viewpoint\": \"{}\", \"heading_deg\": {b}, \"current_position\": \"a dining room\", \"views\": {views}}}\n", ep.scan, ep.start)).unwrap();
    let config = write_config(
        dir.path(),
        &server.base_url(),
        "[perception]\nsource = \"precomputed\"\nfile = \"obs.jsonl\"\n[locator]\nranker = \"none\"\n",
    );
    let s = eval(
        &DataRoot::at(&data),
        &EvalOptions {
            config,
            out: dir.path().join("run"),
            limit: Some(1),
            ..Default::default()
        },
    )
    .unwrap();
    let first_plan = server
        .requests()
        .into_iter()
        .find(|r| role(&r.body) == "planner")
        .unwrap();
    assert!(text_of(&first_plan.body, 1).contains("A dining room. Front: a long dining table. Objects in 3m: table."));
    assert!(
        !s.ledger.by_role.contains_key("perception"),
        "no position call with precomputed observations"
    );
    // The followers moved on to a viewpoint the file does not cover: the episode ends there,
    // with the reason, instead of inventing an observation; a missing input is not an
    // outcome (not recorded or scored: in failures.jsonl, run again by --resume).
    assert!(records(&dir.path().join("run")).is_empty());
    assert_eq!(s.end_reasons.get("infrastructure"), Some(&1), "{:?}", s.end_reasons);
    let failures = std::fs::read_to_string(dir.path().join("run/failures.jsonl")).unwrap();
    assert!(failures.contains("no precomputed observation"), "{failures}");
}

#[actix::test]
async fn each_model_actor_is_restarted_after_a_crash() {
    use flexvln::actors::supervision::{InjectPanic, Restarts};
    use flexvln::agents::flexvln::followers::{
        Ensemble, Follow, Follower, FollowerActor, FollowerFactory, FollowerHandle, KeywordFollower,
    };
    use flexvln::agents::flexvln::perception::{Perceive, PerceptionActor};
    use flexvln::benchmark::objects::ObjectIndex;
    use flexvln::env::NavGraph;
    use std::collections::HashMap;
    let dir = tempfile::tempdir().unwrap();
    let g = Arc::new(NavGraph::load("toy", &crate::support::toy_scan(dir.path())).unwrap());
    let graphs = Arc::new(HashMap::from([("toy".to_string(), g.clone())]));
    let objects = Arc::new(ObjectIndex::default());
    let perception = PerceptionActor::start_supervised(graphs.clone(), objects.clone(), None, None);
    let a = g.ix("a").unwrap();
    let ask = || Perceive {
        scan: "toy".into(),
        viewpoint: a,
        heading: 0.0,
    };
    assert!(perception.send(ask()).await.unwrap().is_ok());
    perception.send(InjectPanic).await.unwrap();
    assert!(
        perception.send(ask()).await.unwrap().is_ok(),
        "served again after the restart"
    );
    assert_eq!(perception.send(Restarts).await.unwrap(), 1);

    let preset = KeywordFollower::presets().remove(0);
    let factory: FollowerFactory = Arc::new(move || Box::new(preset.clone()) as Box<dyn Follower>);
    let follower = FollowerActor::start_supervised(factory, graphs.clone(), objects.clone());
    // The ensemble is no actor (it holds only the followers' handles): it asks them again
    // while a crashed one restarts.
    let ensemble = Ensemble::of(vec![FollowerHandle::Local(follower.clone())]);
    let step = Follow {
        episode: "e1".into(),
        scan: "toy".into(),
        current: a,
        heading: 0.0,
        guidance: "Turn right and stop".into(),
        guidance_start: 0,
        kind: flexvln::agents::flexvln::followers::TextKind::Guidance,
        guidance_index: 0,
        keep_map: true,
        moves: 0,
        visited: vec![a],
    };
    follower.send(InjectPanic).await.unwrap();
    let proposals = ensemble.propose(&step).await.unwrap();
    assert_eq!(proposals.len(), 1);
    assert_eq!(
        (follower.send(Restarts).await.unwrap(), ensemble.restarts().await),
        (1, 1)
    );
}

#[ignore = "needs the shared data and the models (ONNX Runtime, MiniLM): run scripts/test.sh"]
#[test]
fn a_run_survives_every_model_actor_crashing_mid_run() {
    let data = shared_data();
    let server = MockServer::spawn(MockConfig {
        responder: Responder::from_fn(polite),
        latency: flexvln::llm::mock::Latency::Fixed(std::time::Duration::from_millis(20)),
        ..Default::default()
    })
    .unwrap();
    let dir = tempfile::tempdir().unwrap();
    let config = write_config(dir.path(), &server.base_url(), "");
    let opts = EvalOptions {
        config,
        out: dir.path().join("run"),
        limit: Some(8),
        concurrency: Some(4),
        chaos: Some(flexvln::run::ChaosPlan {
            every: std::time::Duration::from_millis(60),
            times: 4,
        }),
        ..Default::default()
    };
    let s = eval(&DataRoot::at(&data), &opts).unwrap();
    assert_eq!(s.episodes, 8, "every episode is accounted for");
    let recs = records(&dir.path().join("run"));
    let ids: std::collections::BTreeSet<_> = recs.iter().map(|r| r.instr_id.clone()).collect();
    assert_eq!(ids.len(), 8);
    assert_eq!(
        s.end_reasons.get("finished"),
        Some(&8),
        "{:?} {:?}",
        s.end_reasons,
        recs.iter().filter_map(|r| r.error.clone()).collect::<Vec<_>>()
    );
    assert!(dir.path().join("run/metrics.json").is_file());
    // Every kind crashed at least once (3 followers, perception, ensemble, planner, verifier,
    // locator, gateway).
    assert!(s.model_restarts >= 9, "only {} restarts", s.model_restarts);
}

/// A toy data root (the toy scan, one REVERIE episode, objects) and solid-colour skyboxes.
fn toy_vlm_root(dir: &Path) -> (PathBuf, PathBuf) {
    let data = dir.join("data");
    crate::support::toy_scan(&data);
    crate::support::toy_regions(&data);
    std::fs::create_dir_all(data.join("reverie")).unwrap();
    std::fs::write(
        data.join("reverie/BBoxes.json"),
        r#"{"toy_c": {"7": {"name": "sofa", "visible_pos": [12], "bbox2d": [[0,0,1,1]]}}, "toy_b": {"8": {"name": "lamp", "visible_pos": [15], "bbox2d": [[0,0,1,1]]}}}"#,
    )
    .unwrap();
    std::fs::write(data.join("reverie/REVERIE_toy.json"), r#"[{"id": "1_7", "scan": "toy", "path": ["a", "b", "c"], "heading": 0.0, "objId": 7, "instructions": ["Find the sofa"]}]"#).unwrap();
    let images = dir.join("images");
    let sky = images.join("toy/matterport_skybox_images");
    std::fs::create_dir_all(&sky).unwrap();
    let colours = [
        [250u8, 250, 250],
        [220, 30, 30],
        [30, 200, 30],
        [30, 30, 220],
        [230, 230, 30],
        [20, 20, 20],
    ];
    for vp in ["a", "b", "c", "d", "e"] {
        for (i, c) in colours.iter().enumerate() {
            let img = image::RgbImage::from_pixel(64, 64, image::Rgb(*c));
            img.save(sky.join(format!("{vp}_skybox{i}_sami.jpg"))).unwrap();
        }
    }
    (data, images)
}

/// The toy scan's data root with two episodes that both start at a (split `toy`), the house
/// regions and the objects.
fn toy_root(dir: &Path) -> PathBuf {
    let data = dir.join("data");
    crate::support::toy_scan(&data);
    crate::support::toy_regions(&data);
    std::fs::create_dir_all(data.join("reverie")).unwrap();
    std::fs::write(
        data.join("reverie/BBoxes.json"),
        r#"{"toy_c": {"7": {"name": "sofa", "visible_pos": [12], "bbox2d": [[0,0,1,1]]}}, "toy_b": {"8": {"name": "bed", "visible_pos": [15], "bbox2d": [[0,0,1,1]]}}}"#,
    )
    .unwrap();
    std::fs::write(
        data.join("reverie/REVERIE_toy.json"),
        r#"[{"id": "1_7", "scan": "toy", "path": ["a", "c"], "heading": 0.0, "objId": 7, "instructions": ["Find the sofa"]},
            {"id": "2_7", "scan": "toy", "path": ["a", "c"], "heading": 0.0, "objId": 7, "instructions": ["Look for the sofa"]}]"#,
    )
    .unwrap();
    data
}

#[test]
fn scenes_come_from_the_house_regions_and_a_move_reads_the_same_whatever_ran_before() {
    let dir = tempfile::tempdir().unwrap();
    let data = toy_root(dir.path());
    let extra = "[locator]\nranker = \"none\"\n\
         [follower]\nmodels = [\"builtin:keyword-direction\", \"builtin:keyword-objects\", \"builtin:keyword-map\"]\n";
    // The planner requests of episode 2_7: after 1_7 in the same run, and alone.
    let planner_of_2 = |episodes: Option<Vec<String>>, name: &str| {
        let server = MockServer::spawn(MockConfig {
            responder: Responder::from_fn(polite),
            ..Default::default()
        })
        .unwrap();
        let config = write_config(dir.path(), &server.base_url(), extra);
        let text = std::fs::read_to_string(&config)
            .unwrap()
            .replace("split = \"val_unseen\"", "split = \"toy\"");
        std::fs::write(&config, text).unwrap();
        let out = dir.path().join(name);
        let s = eval(
            &DataRoot::at(&data),
            &EvalOptions {
                config,
                out: out.clone(),
                episodes,
                concurrency: Some(1),
                ..Default::default()
            },
        )
        .unwrap();
        assert!(s.end_reasons.contains_key("finished"), "{:?}", s.end_reasons);
        let m: Value = serde_json::from_slice(&std::fs::read(out.join("metrics.json")).unwrap()).unwrap();
        assert!(
            m["perception_scenes"]
                .as_str()
                .is_some_and(|n| n.contains("house regions")),
            "metrics.json labels the ground-truth scenes: {m}"
        );
        server
            .requests()
            .into_iter()
            .filter(|r| role(&r.body) == "planner" && text_of(&r.body, 1).contains("Look for the sofa"))
            .map(|r| text_of(&r.body, 1))
            .collect::<Vec<_>>()
    };
    let after = planner_of_2(None, "both");
    let alone = planner_of_2(Some(vec!["2_7_0".into()]), "alone");
    assert_eq!(after.len(), 2, "{after:?}");
    // Every view carries its scene; the start is in the bedroom's region, c ahead is the
    // living room.
    assert!(
        after[0].contains("Front: a bedroom, a living room ahead. Objects in 3m: none."),
        "{}",
        after[0]
    );
    assert!(after[1].contains(", facing toward a living room"), "{}", after[1]);
    assert_eq!(after, alone, "what 1_7 perceived before does not change 2_7's prompts");
}

#[test]
fn the_loop_follows_the_paper_no_turn_to_the_direction_no_extra_step_cap_unless_configured() {
    let dir = tempfile::tempdir().unwrap();
    let data = toy_root(dir.path());
    // A planner that never finishes and always points Right.
    let restless = |body: &Value| match role(body) {
        "planner" => "Thought: keep going.\nDirection: Right\nGuidance: Go forward.".into(),
        _ => polite(body),
    };
    // `run_keys` go into [run], `follower_keys` into [follower].
    let walk = |run_keys: &str, follower_keys: &str, name: &str| {
        let server = MockServer::spawn(MockConfig {
            responder: Responder::from_fn(restless),
            ..Default::default()
        })
        .unwrap();
        let extra = format!(
            "{run_keys}[locator]\nranker = \"none\"\n[verifier]\nenabled = false\n\
             [follower]\nmodels = [\"builtin:keyword-direction\", \"builtin:keyword-direction\", \"builtin:keyword-direction\"]\n{follower_keys}"
        );
        let config = write_config(dir.path(), &server.base_url(), &extra);
        let text = std::fs::read_to_string(&config)
            .unwrap()
            .replace("split = \"val_unseen\"", "split = \"toy\"");
        std::fs::write(&config, text).unwrap();
        let out = dir.path().join(name);
        eval(
            &DataRoot::at(&data),
            &EvalOptions {
                config,
                out: out.clone(),
                episodes: Some(vec!["1_7_0".into()]),
                ..Default::default()
            },
        )
        .unwrap();
        records(&out).remove(0)
    };
    // The paper: the Direction picks the verifier's view only; the followers start facing
    // where the agent faced (north), so "go forward" leads to c (37°), not b (90°, Right).
    // (20 planner calls, so that the walk outlasts the old 30-move cap: the keyword followers
    // make two moves a guidance.)
    let paper = walk("[planner]\nmax_calls = 20\n", "", "paper");
    assert_eq!(paper.plans[0].direction, "right");
    assert_eq!(paper.trajectory[1].viewpoint, "c", "{:?}", paper.plans[0].moves);
    assert_eq!(paper.end_reason.as_str(), "planner_budget");
    assert!(
        paper.trajectory.len() - 1 > 30,
        "only the budgets end the walk, not the old 30-move cap: {} moves",
        paper.trajectory.len() - 1
    );
    // `follower.face_direction = true` (before issue 15) turns to the Right first: b ahead.
    let facing = walk("", "face_direction = true\n", "facing");
    assert_eq!(facing.trajectory[1].viewpoint, "b", "{:?}", facing.plans[0].moves);
    // `run.max_steps` still caps when set.
    let capped = walk("max_steps = 3\n", "", "capped");
    assert_eq!(capped.end_reason.as_str(), "step_cap");
    assert_eq!(capped.trajectory.len(), 4, "the start and three moves");
}

/// Answers the vlm rounds; the rest as `polite`.
fn vlm_polite(body: &Value) -> String {
    let sys = text_of(body, 0);
    if sys.contains("indoor robot sees") {
        let n = body["messages"].as_array().map(Vec::len).unwrap_or(0);
        if n >= 4 {
            return "Position: a colourful room".into();
        }
        let images = body["messages"][1]["content"]
            .as_array()
            .map(|p| p.iter().filter(|x| x["type"] == "image_url").count())
            .unwrap_or(0);
        return if images == 4 {
            "Front: a red wall.\nRight: a green wall.\nBack: a blue wall.\nLeft: a yellow wall.".into()
        } else {
            format!("got {images} images")
        };
    }
    polite(body)
}

#[test]
fn the_vlm_source_renders_views_talks_twice_and_feeds_planner_verifier_and_perceive() {
    let dir = tempfile::tempdir().unwrap();
    let (data, images) = toy_vlm_root(dir.path());
    let server = MockServer::spawn(MockConfig {
        responder: Responder::from_fn(vlm_polite),
        ..Default::default()
    })
    .unwrap();
    let extra = format!(
        "[perception]\nsource = \"vlm\"\nimages = \"{}\"\nimage_size = 64\n[locator]\nranker = \"none\"\n\
         [follower]\nmodels = [\"builtin:keyword-direction\", \"builtin:keyword-objects\", \"builtin:keyword-map\"]\n",
        images.display()
    );
    let config = write_config(dir.path(), &server.base_url(), &extra)
        .to_string_lossy()
        .into_owned();
    let text = std::fs::read_to_string(&config)
        .unwrap()
        .replace("split = \"val_unseen\"", "split = \"toy\"");
    std::fs::write(&config, text).unwrap();
    // eval with the live source.
    let s = eval(
        &DataRoot::at(&data),
        &EvalOptions {
            config: PathBuf::from(&config),
            out: dir.path().join("run"),
            ..Default::default()
        },
    )
    .unwrap();
    assert_eq!(
        s.end_reasons.get("finished"),
        Some(&1),
        "{:?} {:?}",
        s.end_reasons,
        records(&dir.path().join("run"))[0].error
    );
    let reqs = server.requests();
    let plan = reqs.iter().find(|r| role(&r.body) == "planner").unwrap();
    let user = text_of(&plan.body, 1);
    // Heading 0: face 1 (red) ahead, face 2 (green) to the right, and so on.
    assert!(
        user.contains("A colourful room. Front: a red wall. Objects in 3m: none. Right: a green wall."),
        "{user}"
    );
    let verify = reqs.iter().find(|r| role(&r.body) == "verifier").unwrap();
    let parts = verify.body["messages"][1]["content"].as_array().expect("text + image");
    assert!(parts.iter().any(|p| p["image_url"]["url"]
        .as_str()
        .is_some_and(|u| u.starts_with("data:image/jpeg;base64,"))));
    // Two rounds for the start viewpoint, memoised across the planner and the verifier.
    let rounds = reqs
        .iter()
        .filter(|r| text_of(&r.body, 0).contains("indoor robot sees"))
        .count();
    assert!(rounds >= 2 && rounds % 2 == 0, "{rounds}");

    // perceive writes what the precomputed source reads.
    let out = dir.path().join("obs.jsonl");
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_flexvln"))
        .args([
            "--data-dir",
            data.to_str().unwrap(),
            "perceive",
            "--config",
            &config,
            "--out",
            out.to_str().unwrap(),
            "--scans",
            "toy",
            "--concurrency",
            "4",
        ])
        .env("RUST_LOG", "warn")
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    let pre = flexvln::agents::flexvln::perception::precomputed::PrecomputedObservations::load(&out).unwrap();
    assert_eq!(pre.len(), 5 * 4, "five viewpoints, four headings each");
    let g = flexvln::env::NavGraph::load("toy", &data.join("connectivity/toy_connectivity.json")).unwrap();
    let back = pre.get(&g, g.ix("b").unwrap(), std::f64::consts::PI).unwrap();
    assert!(
        back.text().contains("Front: a red wall"),
        "the describer answers the same for every heading: {}",
        back.text()
    );
    assert_eq!(back.views[0].objects, Vec::<String>::new());
}

#[ignore = "needs the shared data and the models (ONNX Runtime, MiniLM): run scripts/test.sh"]
#[test]
fn the_budget_stops_a_run_gracefully_and_only_outcomes_are_recorded_with_their_cost() {
    let data = shared_data();
    let server = MockServer::spawn(MockConfig {
        responder: Responder::from_fn(polite),
        ..Default::default()
    })
    .unwrap();
    let dir = tempfile::tempdir().unwrap();
    let config = write_config(dir.path(), &server.base_url(), "[locator]\nranker = \"none\"\n");
    // $1 per million input tokens: an episode costs about $0.003; stop after about two.
    let opts = EvalOptions {
        config,
        out: dir.path().join("run"),
        limit: Some(6),
        max_usd: Some(0.005),
        concurrency: Some(1),
        ..Default::default()
    };
    let s = eval(&DataRoot::at(&data), &opts).unwrap();
    // Some episodes fit the budget, the next one hits it (not an outcome: not recorded, in
    // failures.jsonl), and no episode starts after that.
    let recs = records(&dir.path().join("run"));
    assert_eq!(s.end_reasons.get("budget"), Some(&1), "{:?}", s.end_reasons);
    assert!(
        matches!(s.end, flexvln::run::RunEnd::Stopped(flexvln::run::StopCause::Budget(_))),
        "{:?}",
        s.end
    );
    assert!(s.episodes < 6 && s.episodes == recs.len(), "{:?}", s.end_reasons);
    let finished: Vec<&EpisodeRecord> = recs
        .iter()
        .filter(|r| r.end_reason == flexvln::agents::EndReason::Finished)
        .collect();
    assert!(
        !finished.is_empty() && finished.len() == recs.len(),
        "{:?}",
        s.end_reasons
    );
    let failures = std::fs::read_to_string(dir.path().join("run/failures.jsonl")).unwrap();
    assert_eq!(failures.lines().count(), 1, "{failures}");
    assert!(
        failures.contains("\"budget\"") && failures.contains("budget reached"),
        "{failures}"
    );
    assert!(
        s.ledger.total.cost_usd >= 0.005 && s.ledger.total.cost_usd < 0.02,
        "${}",
        s.ledger.total.cost_usd
    );
    // Per-episode cost in the records adds up to the ledger's, less the stopped episode's.
    let sum: f64 = recs.iter().map(|r| r.cost_usd).sum();
    assert!(sum > 0.0 && sum <= s.ledger.total.cost_usd + 1e-12);
    assert!(finished
        .iter()
        .all(|r| r.llm_calls > 0 && r.tokens > 0 && r.cost_usd > 0.0));
    let m: Value = serde_json::from_slice(&std::fs::read(dir.path().join("run/metrics.json")).unwrap()).unwrap();
    assert_eq!(m["episodes"].as_u64(), Some(recs.len() as u64));
    assert!(m["perception_objects"].as_str().unwrap().contains("oracle"));
}

#[ignore = "needs the shared data and the models (ONNX Runtime, MiniLM): run scripts/test.sh"]
#[test]
fn a_run_killed_with_sigkill_resumes_with_every_episode_once_and_the_same_metrics() {
    let data = shared_data();
    let server = MockServer::spawn(MockConfig {
        responder: Responder::from_fn(polite),
        latency: flexvln::llm::mock::Latency::Fixed(std::time::Duration::from_millis(15)),
        ..Default::default()
    })
    .unwrap();
    let dir = tempfile::tempdir().unwrap();
    let extra = "[locator]\nranker = \"none\"\n";
    let config = write_config(dir.path(), &server.base_url(), extra);
    // Each run gets its own response cache.
    let with_cache = |name: &str| {
        let p = dir.path().join(format!("{name}.toml"));
        let t = std::fs::read_to_string(&config).unwrap().replace(
            "mode = \"off\"",
            &format!(
                "mode = \"read-write\"\ndir = \"{}\"",
                dir.path().join(format!("cache-{name}")).display()
            ),
        );
        std::fs::write(&p, t).unwrap();
        p
    };
    let run = |args: &[&str]| {
        std::process::Command::new(env!("CARGO_BIN_EXE_flexvln"))
            .args(["--data-dir", data.to_str().unwrap()])
            .args(args)
            .env("RUST_LOG", "warn")
            .output()
            .unwrap()
    };
    // The uninterrupted reference run.
    let (ca, cb) = (with_cache("a"), with_cache("b"));
    let (ra, rb) = (dir.path().join("run-a"), dir.path().join("run-b"));
    let o = run(&[
        "eval",
        "--config",
        ca.to_str().unwrap(),
        "--out",
        ra.to_str().unwrap(),
        "--limit",
        "16",
        "--concurrency",
        "3",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let reference_calls = server.request_count();
    server.reset_stats();
    // The same run, killed with SIGKILL twice, then resumed until done.
    for kill in 0..2 {
        let mut args = vec!["eval".to_string(), "--concurrency".into(), "3".into()];
        if kill == 0 {
            args.extend([
                "--config".into(),
                cb.display().to_string(),
                "--out".into(),
                rb.display().to_string(),
                "--limit".into(),
                "16".into(),
            ]);
        } else {
            args.extend(["--resume".into(), rb.display().to_string()]);
        }
        let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_flexvln"))
            .arg("--data-dir")
            .arg(&data)
            .args(&args)
            .env("RUST_LOG", "error")
            .spawn()
            .unwrap();
        let lines = |p: &Path| {
            std::fs::read_to_string(p.join("episodes.jsonl"))
                .map(|t| t.lines().count())
                .unwrap_or(0)
        };
        let target = lines(&rb) + 3;
        let t = std::time::Instant::now();
        while lines(&rb) < target && t.elapsed() < std::time::Duration::from_secs(20) {
            std::thread::sleep(std::time::Duration::from_millis(20));
        }
        child.kill().unwrap(); // SIGKILL
        child.wait().unwrap();
    }
    let before = std::fs::read_to_string(rb.join("episodes.jsonl"))
        .unwrap()
        .lines()
        .count();
    assert!(
        (3..16).contains(&before),
        "the kills interrupted the run: {before} of 16 done"
    );
    // A torn line, as a crash mid-write leaves, is dropped on resume.
    let mut f = std::fs::OpenOptions::new()
        .append(true)
        .open(rb.join("episodes.jsonl"))
        .unwrap();
    std::io::Write::write_all(&mut f, b"{\"instr_id\": \"4634_2").unwrap();
    let mut f = std::fs::OpenOptions::new()
        .append(true)
        .open(rb.join("ledger.jsonl"))
        .unwrap();
    std::io::Write::write_all(&mut f, b"{\"run_id\": \"run-b\", \"role").unwrap();
    let o = run(&["eval", "--resume", rb.to_str().unwrap()]);
    assert!(o.status.success(), "{}", stderr(&o));
    let recs = records(&rb);
    let ids: Vec<&str> = recs.iter().map(|r| r.instr_id.as_str()).collect();
    let unique: std::collections::BTreeSet<&str> = ids.iter().copied().collect();
    assert_eq!((ids.len(), unique.len()), (16, 16), "every episode exactly once");
    let metrics =
        |p: &Path| -> Value { serde_json::from_slice(&std::fs::read(p.join("metrics.json")).unwrap()).unwrap() };
    assert_eq!(metrics(&ra), metrics(&rb), "the same metrics as the uninterrupted run");
    // The ledger reads back whole: the torn line is gone, nothing else is.
    let ledger = flexvln::llm::Ledger::read(&rb.join("ledger.jsonl")).unwrap();
    assert!(ledger.iter().all(|c| !c.role.is_empty()));
    // The cache answered what had been asked before a kill: at most the calls in flight at
    // each kill (3 episodes) are paid twice.
    let resumed_calls = server.request_count();
    assert!(
        resumed_calls <= reference_calls + 2 * 3 * 2,
        "{resumed_calls} vs {reference_calls}"
    );
    // A changed experiment cannot resume.
    let text = std::fs::read_to_string(&cb)
        .unwrap()
        .replace("concurrency = 4", "concurrency = 5");
    std::fs::write(&cb, text).unwrap();
    let o = run(&["eval", "--resume", rb.to_str().unwrap()]);
    assert!(!o.status.success());
    assert!(
        stderr(&o).contains("resume refused") && stderr(&o).contains("config_sha256"),
        "{}",
        stderr(&o)
    );
    // And a finished run directory is not overwritten by accident.
    let o = run(&[
        "eval",
        "--config",
        ca.to_str().unwrap(),
        "--out",
        ra.to_str().unwrap(),
        "--limit",
        "2",
    ]);
    assert!(!o.status.success() && stderr(&o).contains("--resume"), "{}", stderr(&o));
}

#[ignore = "needs the shared data and the models (ONNX Runtime, MiniLM): run scripts/test.sh"]
#[test]
fn shards_merge_into_the_unsharded_run_and_bad_merges_are_refused() {
    let data = shared_data();
    let server = MockServer::spawn(MockConfig {
        responder: Responder::from_fn(polite),
        ..Default::default()
    })
    .unwrap();
    let dir = tempfile::tempdir().unwrap();
    let config = write_config(dir.path(), &server.base_url(), "[locator]\nranker = \"none\"\n");
    let root = DataRoot::at(&data);
    let go = |out: &str, shard: Option<(usize, usize)>| {
        eval(
            &root,
            &EvalOptions {
                config: config.clone(),
                out: dir.path().join(out),
                limit: Some(9),
                shard,
                ..Default::default()
            },
        )
        .unwrap()
    };
    let whole = go("whole", None);
    let parts: Vec<_> = (0..3).map(|i| go(&format!("shard{i}"), Some((i, 3)))).collect();
    assert_eq!(parts.iter().map(|p| p.episodes).sum::<usize>(), 9);
    assert!(parts.iter().all(|p| p.episodes == 3), "round-robin shards are even");
    let shard_dirs: Vec<PathBuf> = (0..3).map(|i| dir.path().join(format!("shard{i}"))).collect();
    let merged = flexvln::run::merge::merge(&root, &shard_dirs, &dir.path().join("merged"), false).unwrap();
    assert_eq!(merged.episodes, 9);
    assert_eq!(
        merged.metrics, whole.metrics,
        "metrics recomputed from the records equal the unsharded run's"
    );
    assert_eq!(
        merged.ledger.total.calls,
        parts.iter().map(|p| p.ledger.total.calls).sum::<u64>()
    );
    // The same shard twice: duplicates.
    let err = flexvln::run::merge::merge(
        &root,
        &[shard_dirs[0].clone(), shard_dirs[0].clone()],
        &dir.path().join("dup"),
        false,
    )
    .unwrap_err()
    .to_string();
    assert!(err.contains("also in another shard"), "{err}");
    // A shard of another experiment: refused.
    let other = dir.path().join("other.toml");
    std::fs::write(
        &other,
        std::fs::read_to_string(&config)
            .unwrap()
            .replace("concurrency = 4", "concurrency = 2"),
    )
    .unwrap();
    eval(
        &root,
        &EvalOptions {
            config: other,
            out: dir.path().join("foreign"),
            limit: Some(9),
            shard: Some((1, 3)),
            ..Default::default()
        },
    )
    .unwrap();
    let err = flexvln::run::merge::merge(
        &root,
        &[shard_dirs[0].clone(), dir.path().join("foreign")],
        &dir.path().join("mixed"),
        false,
    )
    .unwrap_err()
    .to_string();
    assert!(
        err.contains("not a shard of the same run") && err.contains("config_sha256"),
        "{err}"
    );
    // A run stopped after 5 of its 9 episodes, finished by a second process over the other
    // 4 (`--episodes`): a part of the same run, merged like a shard.
    let head = dir.path().join("head");
    std::fs::create_dir_all(&head).unwrap();
    std::fs::copy(dir.path().join("whole/manifest.json"), head.join("manifest.json")).unwrap();
    let lines: Vec<String> = std::fs::read_to_string(dir.path().join("whole/episodes.jsonl"))
        .unwrap()
        .lines()
        .map(str::to_string)
        .collect();
    std::fs::write(head.join("episodes.jsonl"), lines[..5].join("\n") + "\n").unwrap();
    let done: Vec<String> = records(&head).into_iter().map(|r| r.instr_id).collect();
    let whole_manifest: Value = serde_json::from_slice(&std::fs::read(head.join("manifest.json")).unwrap()).unwrap();
    let rest: Vec<String> = whole_manifest["episodes"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_str().unwrap().to_string())
        .filter(|id| !done.contains(id))
        .collect();
    let part = eval(
        &root,
        &EvalOptions {
            config: config.clone(),
            out: dir.path().join("rest"),
            episodes: Some(rest.clone()),
            ..Default::default()
        },
    )
    .unwrap();
    assert_eq!(part.episodes, 4);
    let joined = flexvln::run::merge::merge(
        &root,
        &[head.clone(), dir.path().join("rest")],
        &dir.path().join("joined"),
        false,
    )
    .unwrap();
    assert_eq!((joined.episodes, joined.selected), (9, 9));
    assert!(joined.missing.is_empty());
    assert_eq!(
        joined.metrics, whole.metrics,
        "the head and its rest score as the whole run"
    );
    // The head alone: merged, and the 4 missing episodes are named, in selection order.
    let alone =
        flexvln::run::merge::merge(&root, std::slice::from_ref(&head), &dir.path().join("alone"), false).unwrap();
    assert_eq!((alone.episodes, alone.selected, &alone.missing), (5, 9, &rest));
    let m: Value = serde_json::from_slice(&std::fs::read(dir.path().join("alone/manifest.json")).unwrap()).unwrap();
    assert_eq!(m["missing_episodes"], serde_json::json!(rest));
    // A run that selected an episode the first did not is no part of it.
    eval(
        &root,
        &EvalOptions {
            config: config.clone(),
            out: dir.path().join("wider"),
            limit: Some(10),
            ..Default::default()
        },
    )
    .unwrap();
    let err = flexvln::run::merge::merge(&root, &[head, dir.path().join("wider")], &dir.path().join("bad"), false)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("selection_sha256 differs") && err.contains("is not among the 9 episodes"),
        "{err}"
    );
    // The binary takes its shard from Slurm's array variables.
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_flexvln"))
        .args([
            "--data-dir",
            data.to_str().unwrap(),
            "eval",
            "--config",
            config.to_str().unwrap(),
            "--out",
            dir.path().join("slurm").to_str().unwrap(),
            "--limit",
            "9",
        ])
        .env("SLURM_ARRAY_TASK_ID", "2")
        .env("SLURM_ARRAY_TASK_COUNT", "3")
        .env("RUST_LOG", "warn")
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    let m: Value = serde_json::from_slice(&std::fs::read(dir.path().join("slurm/manifest.json")).unwrap()).unwrap();
    assert_eq!(m["shard"], serde_json::json!({"index": 2, "count": 3}));
    assert_eq!(m["episodes"].as_array().unwrap().len(), 3);
}
