//! Structured outputs: the reply schemas, the strict parsers on JSON replies, the request
//! bodies each `structured` mode produces (recorded by the loopback mock), and a whole
//! pipeline run in structured mode against `mock-server --flexvln`'s rules.

use serde_json::{json, Value};
use std::path::Path;
use std::sync::Arc;

use flexvln::agents::flexvln::describe::MoveText;
use flexvln::agents::flexvln::planner::{self, PlanError, PlannerOutput, ACTION_SPACE};
use flexvln::agents::flexvln::{followers::arbiter, locator, verifier};
use flexvln::env::geometry::Sector;
use flexvln::env::MoveDirection;
use flexvln::llm::cache::ResponseCache;
use flexvln::llm::config::{CacheMode, LlmConfig, ModelConfig, Provider};
use flexvln::llm::mock::{MockConfig, MockServer, Responder};
use flexvln::llm::structured::{self, ReplySchema, StructuredMode};
use flexvln::llm::{ChatRequest, Gateway, GatewayOptions, Ledger, Message};

use crate::support::shared_data;

/// Every `properties` object of a schema, depth first (to check what each level allows).
fn objects(v: &Value, out: &mut Vec<Value>) {
    match v {
        Value::Object(m) => {
            if m.get("type") == Some(&json!("object")) {
                out.push(v.clone());
            }
            m.values().for_each(|c| objects(c, out));
        }
        Value::Array(a) => a.iter().for_each(|c| objects(c, out)),
        _ => {}
    }
}

#[test]
fn the_schemas_constrain_what_the_parsers_check_and_follow_strict_mode_rules() {
    let plan = planner::schema(true).schema;
    let steps = &plan["properties"]["plan"]["anyOf"][0]["properties"]["guidance"];
    let actions: Vec<&str> = steps["items"]["properties"]["action"]["enum"]
        .as_array()
        .unwrap()
        .iter()
        .map(|a| a.as_str().unwrap())
        .collect();
    assert_eq!(actions, ACTION_SPACE, "the schema's actions are the action space");
    assert_eq!(steps["maxItems"], planner::MAX_STEPS);
    assert_eq!(
        plan["properties"]["plan"]["anyOf"][1]["properties"]["finished"]["enum"],
        json!([true])
    );
    // The ablation drops the constraint only.
    let free = planner::schema(false).schema;
    let action = &free["properties"]["plan"]["anyOf"][0]["properties"]["guidance"]["items"]["properties"]["action"];
    assert!(action.get("enum").is_none() && action["type"] == "string", "{action}");
    assert_eq!(
        arbiter::schema(3).schema["properties"]["answer"]["enum"],
        json!(["A", "B", "C"])
    );
    // OpenAI strict mode: every object lists all its properties as required and allows no others.
    for s in [
        plan,
        free,
        verifier::schema().schema,
        arbiter::schema(2).schema,
        locator::schema().schema,
    ] {
        let mut objs = Vec::new();
        objects(&s, &mut objs);
        assert!(!objs.is_empty());
        for o in objs {
            let props: Vec<&String> = o["properties"].as_object().unwrap().keys().collect();
            let required: Vec<&str> = o["required"]
                .as_array()
                .unwrap()
                .iter()
                .map(|r| r.as_str().unwrap())
                .collect();
            assert_eq!(props, required, "{o}");
            assert_eq!(o["additionalProperties"], false, "{o}");
        }
    }
    // ... and no maxLength for OpenAI, kept for llama.cpp (it bounds rambling).
    let with = planner::schema(true).schema.to_string();
    assert!(with.contains("maxLength"));
    assert!(!structured::without_length_bounds(&planner::schema(true).schema)
        .to_string()
        .contains("maxLength"));
}

#[ignore = "needs the shared data and the models (ONNX Runtime, MiniLM): run scripts/test.sh"]
#[test]
fn structured_planner_replies_go_through_the_same_strict_checks() {
    let reply = |v: Value| v.to_string();
    let step = reply(json!({"thought": "the kitchen is ahead", "plan": {"direction": "Left",
        "guidance": [{"action": "go through", "target": "the doorway"}, {"action": "turn right at", "target": "the sofa"}, {"action": "stop", "target": ""}]}}));
    assert_eq!(
        planner::parse(&step, true).unwrap(),
        PlannerOutput::Step {
            thought: "the kitchen is ahead".into(),
            direction: Sector::Left,
            guidance: "Go through the doorway, turn right at the sofa, stop.".into()
        }
    );
    // The rendered text passes the text parser's action-space check too.
    planner::check_action_space("Go through the doorway, turn right at the sofa, stop.").unwrap();
    assert_eq!(
        planner::render_steps(&[("go to".into(), "go to the bed.".into())]),
        "Go to the bed."
    );
    let done = reply(json!({"thought": "here", "plan": {"finished": true}}));
    assert_eq!(
        planner::parse(&done, true).unwrap(),
        PlannerOutput::Finished {
            thought: Some("here".into())
        }
    );
    // A fenced reply is read too.
    assert!(matches!(
        planner::parse(&format!("```json\n{done}\n```"), true),
        Ok(PlannerOutput::Finished { .. })
    ));
    // A backend that ignored the schema: an action outside the space, with and without the check.
    let walk = reply(
        json!({"thought": "t", "plan": {"direction": "Front", "guidance": [{"action": "walk", "target": "to the sofa"}]}}),
    );
    assert!(matches!(
        planner::parse(&walk, true),
        Err(PlanError::OutsideActionSpace { .. })
    ));
    assert!(matches!(planner::parse(&walk, false), Ok(PlannerOutput::Step { .. })));
    // A target that smuggles in another instruction is caught by the clause check.
    let smuggled = reply(
        json!({"thought": "t", "plan": {"direction": "Front", "guidance": [{"action": "go to", "target": "the sofa and walk upstairs"}]}}),
    );
    assert!(
        matches!(
            planner::parse(&smuggled, true),
            Err(PlanError::OutsideActionSpace { .. })
        ),
        "{:?}",
        planner::parse(&smuggled, true)
    );
    for (bad, why) in [
        (json!({"thought": "t"}), "missing field `plan`"),
        (
            json!({"thought": "t", "plan": {"direction": "Up", "guidance": [{"action": "stop", "target": ""}]}}),
            "Direction: Up",
        ),
        (
            json!({"thought": "t", "plan": {"direction": "Left", "guidance": []}}),
            "empty",
        ),
        (json!({"thought": "t", "plan": {"finished": false}}), "must be true"),
        (
            json!({"thought": "t", "plan": {"direction": "Left", "guidance": [{"action": "stop"}]}}),
            "missing field `target`",
        ),
        (json!({"thought": 3, "plan": {"finished": true}}), "must be a string"),
        (
            json!({"thought": "t", "plan": {"finished": true}, "extra": 1}),
            "unexpected field `extra`",
        ),
    ] {
        let e = planner::parse(&bad.to_string(), true).unwrap_err().to_string();
        assert!(e.contains(why), "{bad}: {e}");
    }
    let cut = planner::parse("{\"thought\": \"I think the kit", true)
        .unwrap_err()
        .to_string();
    assert!(cut.contains("not closed"), "{cut}");
    // Free text still parses as before.
    assert!(matches!(
        planner::parse("Thought: x\nDirection: Front\nGuidance: Go forward.", true),
        Ok(PlannerOutput::Step { .. })
    ));
}

#[test]
fn structured_verdicts_choices_targets_and_positions_parse_strictly() {
    assert_eq!(
        verifier::parse(r#"{"feasible": false, "reason": "a wall"}"#).unwrap(),
        verifier::Verdict {
            feasible: false,
            reason: "a wall".into()
        }
    );
    assert!(verifier::parse(r#"{"feasible": "yes", "reason": "x"}"#).is_err());
    assert!(verifier::parse(r#"{"feasible": true, "why": "x"}"#).is_err());
    let opts: Vec<MoveText> = ["Go forward to the sofa", "Turn left to the door"]
        .iter()
        .map(|t| MoveText {
            to: "x".into(),
            direction: MoveDirection::GoForward,
            turn_deg: 0.0,
            distance_m: 1.0,
            text: (*t).into(),
        })
        .collect();
    assert_eq!(arbiter::parse(r#"{"answer": "B"}"#, &opts).unwrap(), 1);
    assert_eq!(arbiter::parse(r#"{"answer": "a"}"#, &opts).unwrap(), 0);
    for bad in [
        r#"{"answer": "C"}"#,
        r#"{"answer": "AB"}"#,
        r#"{"choice": "A"}"#,
        r#"{"answer": "A", "also": 1}"#,
    ] {
        assert!(arbiter::parse(bad, &opts).is_err(), "{bad}");
    }
    assert_eq!(
        locator::parse(r#"{"target": "the blue vase."}"#).unwrap(),
        "the blue vase"
    );
    assert!(locator::parse(r#"{"target": "  "}"#).is_err());
    assert_eq!(
        flexvln::agents::flexvln::perception::position::parse(r#"{"position": "a kitchen"}"#).unwrap(),
        "a kitchen"
    );
    assert!(flexvln::agents::flexvln::perception::position::parse(r#"{"place": "a kitchen"}"#).is_err());
}

/// One gateway call to the mock with a model of this provider and mode; the body it sent.
async fn body_sent(provider: Provider, mode: StructuredMode, schema: Option<ReplySchema>) -> Value {
    let server = MockServer::spawn(MockConfig {
        responder: Responder::fixed("{}"),
        ..Default::default()
    })
    .unwrap();
    let mut m = ModelConfig::new("mock-model", Some(server.base_url()));
    m.provider = provider;
    m.structured = mode;
    let mut cfg = LlmConfig {
        models: Default::default(),
        roles: Default::default(),
        retry: Default::default(),
        cache: Default::default(),
        max_usd: None,
    };
    cfg.models.insert("m".into(), m);
    let dir = tempfile::tempdir().unwrap();
    let gw = Gateway::build(
        &cfg,
        Arc::new(ResponseCache::new(CacheMode::Off, dir.path())),
        Arc::new(Ledger::open("t", None).unwrap()),
        &GatewayOptions::default(),
    )
    .unwrap();
    let mut req = ChatRequest::new("m", "verifier", vec![Message::system("s"), Message::user("u")]);
    req.schema = schema;
    gw.chat(req).await.unwrap();
    server.requests()[0].body.clone()
}

#[tokio::test]
async fn each_structured_mode_writes_the_schema_the_way_its_backend_reads_it() {
    let schema = || Some(verifier::schema());
    // OpenAI: response_format json_schema, strict, without length bounds; no llama extras.
    let b = body_sent(Provider::Openai, StructuredMode::JsonSchema, schema()).await;
    assert_eq!(b["response_format"]["type"], "json_schema");
    assert_eq!(b["response_format"]["json_schema"]["name"], "verdict");
    assert_eq!(b["response_format"]["json_schema"]["strict"], true);
    assert_eq!(
        b["response_format"]["json_schema"]["schema"]["properties"]["feasible"]["type"],
        "boolean"
    );
    assert!(
        !b.to_string().contains("maxLength") && b.get("cache_prompt").is_none() && b.get("guided_json").is_none(),
        "{b}"
    );
    // llama-server: the same form (it compiles the schema to a grammar), bounds kept, prompt cache on.
    let b = body_sent(Provider::LlamaServer, StructuredMode::JsonSchema, schema()).await;
    assert_eq!(b["response_format"]["json_schema"]["schema"], verifier::schema().schema);
    assert_eq!(b["cache_prompt"], true);
    // vLLM's own extension.
    let b = body_sent(Provider::Vllm, StructuredMode::VllmGuided, schema()).await;
    assert_eq!(b["guided_json"], verifier::schema().schema);
    assert!(b.get("response_format").is_none());
    // Off: the schema is not sent (the prompt alone asks for the format).
    let b = body_sent(Provider::Openai, StructuredMode::Off, schema()).await;
    assert!(
        b.get("response_format").is_none() && b.get("guided_json").is_none(),
        "{b}"
    );
}

#[test]
fn structured_and_spawn_settings_are_validated_naming_the_field() {
    use flexvln::run::ExperimentConfig;
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("exp.toml");
    let load = |text: &str| {
        std::fs::write(&p, text).unwrap();
        ExperimentConfig::load(&p).map_err(|e| e.to_string())
    };
    let m = "[llm.models.m]\nmodel = \"x\"\n";
    let err = load(&format!("{m}structured = \"grammar\"\n")).unwrap_err();
    assert!(err.contains("structured") && err.contains("json_schema"), "{err}");
    let err = load(&format!("{m}structured = \"vllm_guided\"\n")).unwrap_err();
    assert!(
        err.contains("llm.models.m.structured") && err.contains("provider = \"openai\""),
        "{err}"
    );
    let err = load(&format!("{m}spawn = true\nmodel_path = \"a.gguf\"\n")).unwrap_err();
    assert!(
        err.contains("llm.models.m.spawn") && err.contains("llama-server"),
        "{err}"
    );
    let err = load(&format!("{m}provider = \"llama-server\"\nspawn = true\n")).unwrap_err();
    assert!(err.contains("llm.models.m.model_path"), "{err}");
    let err = load(&format!(
        "{m}provider = \"llama-server\"\nspawn = true\nmodel_path = \"a.gguf\"\nbase_url = \"http://127.0.0.1:1/v1\"\n"
    ))
    .unwrap_err();
    assert!(err.contains("llm.models.m.base_url") && err.contains("spawn"), "{err}");
    let err = load(&format!(
        "{m}provider = \"llama-server\"\nspawn = true\nmodel_path = \"a.gguf\"\n[llm.models.m.engine]\nparallel = 0\n"
    ))
    .unwrap_err();
    assert!(err.contains("llm.models.m.engine.parallel"), "{err}");
    let err = load(&format!(
        "{m}provider = \"llama-server\"\nspawn = true\nmodel_path = \"a.gguf\"\n[llm.models.m.engine]\nslots = 2\n"
    ))
    .unwrap_err();
    assert!(err.contains("slots"), "{err}");
    let err = load(&format!("{m}provider = \"lama\"\n")).unwrap_err();
    assert!(err.contains("provider"), "{err}");
    // A spawned engine needs no key.
    let ok = load(&format!(
        "{m}provider = \"llama-server\"\nspawn = true\nmodel_path = \"a.gguf\"\n"
    ))
    .unwrap();
    assert_eq!(ok.llm.models["m"].resolved_key_env(), None);
    let local =
        ExperimentConfig::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/reverie_local_smollm2.toml"))
            .unwrap();
    let smol = &local.llm.models["smollm2"];
    assert!(
        smol.spawn
            && smol.structured == StructuredMode::JsonSchema
            && smol.max_in_flight == smol.engine.parallel as usize
    );
}

#[ignore = "needs the shared data and the models (ONNX Runtime, MiniLM): run scripts/test.sh"]
#[test]
fn a_pipeline_run_in_structured_mode_sends_each_roles_schema_and_reads_json_replies() {
    let data = shared_data();
    let server = MockServer::spawn(MockConfig {
        responder: Responder::from_fn(flexvln::agents::flexvln::scripted::reply),
        ..Default::default()
    })
    .unwrap();
    let dir = tempfile::tempdir().unwrap();
    let config = dir.path().join("exp.toml");
    std::fs::write(
        &config,
        format!(
            "[llm.models.m]\nprovider = \"llama-server\"\nbase_url = \"{}\"\nmodel = \"mock-model\"\nstructured = \"json_schema\"\n\
             [llm.roles]\nplanner = \"m\"\nverifier = \"m\"\narbiter = \"m\"\nlocator = \"m\"\nperception = \"m\"\n\
             [llm.cache]\nmode = \"off\"\n[run]\ndataset = \"reverie\"\nsplit = \"val_unseen\"\nconcurrency = 2\n",
            server.base_url()
        ),
    )
    .unwrap();
    let opts = flexvln::run::EvalOptions {
        config,
        out: dir.path().join("run"),
        limit: Some(2),
        ..Default::default()
    };
    let s = flexvln::run::eval(&flexvln::datadir::DataRoot::at(&data), &opts).unwrap();
    assert_eq!(s.end_reasons.get("finished"), Some(&2), "{:?}", s.end_reasons);
    let recs: Vec<flexvln::agents::EpisodeRecord> = std::fs::read_to_string(dir.path().join("run/episodes.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    for r in &recs {
        assert!(!r.plans.is_empty());
        // The JSON steps were rendered into the guidance text.
        assert!(
            r.plans
                .iter()
                .all(|p| p.guidance.starts_with("Go to ") && p.guidance.ends_with(", stop.")),
            "{:?}",
            r.plans
        );
        assert!(r.target_phrase.is_some());
    }
    let mut names = std::collections::BTreeSet::new();
    for q in server.requests() {
        let rf = &q.body["response_format"];
        assert_eq!(rf["type"], "json_schema", "every call is structured: {}", q.body);
        names.insert(rf["json_schema"]["name"].as_str().unwrap().to_string());
        // The structured prompts ask for JSON in words (llama.cpp does not show the schema).
        assert!(q.body["messages"][0]["content"]
            .as_str()
            .unwrap()
            .contains("JSON object"));
    }
    for n in ["planner", "verdict", "target", "position"] {
        assert!(names.contains(n), "{names:?}");
    }
    assert_eq!(s.ledger.total.calls as usize, server.request_count());
}
