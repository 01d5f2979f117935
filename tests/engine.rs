//! The local engine: a real `llama-server` with SmolLM2-135M-Instruct, started, killed with
//! SIGKILL mid-call, restarted, asked for structured replies, and stopped without orphans.
//!
//! Needs `bash scripts/setup_llm.sh` (scripts/test.sh runs it): the tests that start the engine
//! are `#[ignore]`d (plain `cargo test` is hermetic) and, run with `--include-ignored`, fail
//! saying so when the files are absent.
//! Calls are few and short (`max_tokens` 8–48) so the module stays a few seconds of CPU.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use flexvln::agents::flexvln::planner::{self, PlanError, PlannerOutput, ACTION_SPACE};
use flexvln::agents::flexvln::{followers::arbiter, locator, verifier};
use flexvln::llm::cache::ResponseCache;
use flexvln::llm::config::{CacheMode, LlmConfig, ModelConfig, Provider, RetryConfig};
use flexvln::llm::engine::{EngineError, EnginePhase, Engines, LocalEngine};
use flexvln::llm::structured::{ReplySchema, StructuredMode};
use flexvln::llm::{ChatRequest, Gateway, GatewayOptions, Ledger, LlmError, Message};
use flexvln::prompts::PromptSet;

const GGUF: &str = "llm/SmolLM2-135M-Instruct.Q4_1.gguf";

/// The SmolLM2 model config, spawned; fails saying how to install the engine when absent.
fn smollm2(_test: &str) -> ModelConfig {
    let mut m = ModelConfig::new("SmolLM2-135M-Instruct", None);
    m.provider = Provider::LlamaServer;
    m.spawn = true;
    m.model_path = Some(PathBuf::from(GGUF));
    m.structured = StructuredMode::JsonSchema;
    m.tokenizer = flexvln::llm::config::Tokenizer::Estimate;
    m.max_tokens = 8;
    m.timeout_s = 120.0;
    m.max_in_flight = 4;
    m.engine.parallel = 4;
    m.engine.ctx_size = 4096;
    m.engine.startup_timeout_s = 60.0;
    let missing: Vec<String> = [
        flexvln::llm::engine::find_binary("smol", &m.engine)
            .err()
            .map(|e| e.to_string()),
        (!flexvln::llm::engine::resolve_model_path(Path::new(GGUF)).is_file())
            .then(|| format!("{GGUF} under the models root")),
    ]
    .into_iter()
    .flatten()
    .collect();
    assert!(
        missing.is_empty(),
        "local engine files missing: {missing:?}. Run `bash scripts/setup_llm.sh` (or set FLEXVLN_MODELS)"
    );
    m
}

fn llm_config(m: ModelConfig) -> LlmConfig {
    let mut cfg = LlmConfig {
        models: Default::default(),
        roles: Default::default(),
        retry: RetryConfig {
            max_attempts: 4,
            base_delay_ms: 10,
            max_delay_ms: 100,
            ..Default::default()
        },
        cache: Default::default(),
        max_usd: None,
    };
    cfg.models.insert("smol".into(), m);
    cfg
}

/// A gateway whose one model runs on `engine`, with no response cache (must be built inside
/// a tokio runtime). `ledger` defaults to an in-memory one.
fn engine_gateway(
    cfg: &LlmConfig,
    dir: &Path,
    engine: &Arc<LocalEngine>,
    ledger: Option<Arc<Ledger>>,
    in_flight: Option<Arc<AtomicUsize>>,
) -> Gateway {
    let ledger = ledger.unwrap_or_else(|| Arc::new(Ledger::open("t", None).unwrap()));
    let options = GatewayOptions {
        in_flight,
        engines: Engines::from_engines([engine.clone()]),
        ..Default::default()
    };
    Gateway::build(
        cfg,
        Arc::new(ResponseCache::new(CacheMode::Off, dir.join("cache"))),
        ledger,
        &options,
    )
    .unwrap()
}

fn alive(pid: u32) -> bool {
    // A reaped process has no /proc entry; a zombie would still show `Z`.
    std::fs::read_to_string(format!("/proc/{pid}/stat"))
        .is_ok_and(|s| !s.rsplit(')').next().unwrap_or("").trim_start().starts_with('Z'))
}

fn wait_dead(pid: u32, within: Duration) -> bool {
    let t = Instant::now();
    while t.elapsed() < within {
        if !alive(pid) {
            return true;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    !alive(pid)
}

fn sigkill(pid: u32) {
    // SAFETY: kill(2) on a process this test started (directly or through flexvln).
    assert_eq!(unsafe { libc::kill(pid as i32, libc::SIGKILL) }, 0, "kill -9 {pid}");
}

/// The processes whose parent is `pid`.
fn children(pid: u32) -> Vec<(u32, String)> {
    let mut out = Vec::new();
    for e in std::fs::read_dir("/proc").unwrap().flatten() {
        let Ok(child) = e.file_name().to_string_lossy().parse::<u32>() else {
            continue;
        };
        let Ok(stat) = std::fs::read_to_string(e.path().join("stat")) else {
            continue;
        };
        let (Some(open), Some(close)) = (stat.find('('), stat.rfind(')')) else {
            continue;
        };
        let comm = stat[open + 1..close].to_string();
        let ppid = stat[close + 1..]
            .split_whitespace()
            .nth(1)
            .and_then(|p| p.parse::<u32>().ok());
        if ppid == Some(pid) {
            out.push((child, comm));
        }
    }
    out
}

#[ignore = "needs llama-server and SmolLM2: run scripts/test.sh"]
#[test]
fn a_killed_engine_is_restarted_and_the_calls_in_flight_are_retried_to_success() {
    let m = smollm2("engine restart");
    let dir = tempfile::tempdir().unwrap();
    let engine = Arc::new(LocalEngine::start("smol", &m, dir.path()).unwrap());
    let first = engine.status();
    assert_eq!(first.phase, EnginePhase::Ready);
    let pid0 = first.pid.unwrap();
    assert!(alive(pid0));
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap();
    let in_flight = Arc::new(AtomicUsize::new(0));
    let ledger_path = dir.path().join("ledger.jsonl");
    let ledger = Arc::new(Ledger::open("engine-test", Some(&ledger_path)).unwrap());
    let cfg = llm_config(m);
    let gw =
        rt.block_on(async { engine_gateway(&cfg, dir.path(), &engine, Some(ledger.clone()), Some(in_flight.clone())) });
    // Four calls with prompts long enough (about 200 tokens each, a few seconds on 2 cores)
    // that they are still being processed when the engine dies.
    let filler = "The hallway leads past a staircase, a closet and two bedrooms to the kitchen. ".repeat(10);
    let calls: Vec<_> = (0..4)
        .map(|i| {
            let gw = gw.clone();
            let text = format!("{filler}\nQuestion {i}: name one room of this house in one word.");
            rt.spawn(async move {
                gw.chat(ChatRequest::new("smol", "test", vec![Message::user(text)]).with_episode(format!("ep{i}")))
                    .await
            })
        })
        .collect();
    let t = Instant::now();
    while in_flight.load(Ordering::SeqCst) < 4 && t.elapsed() < Duration::from_secs(10) {
        std::thread::sleep(Duration::from_millis(5));
    }
    std::thread::sleep(Duration::from_millis(150));
    assert_eq!(in_flight.load(Ordering::SeqCst), 4, "the calls are in flight");
    sigkill(pid0);
    let replies: Vec<Result<_, LlmError>> = rt.block_on(async {
        let mut out = Vec::new();
        for c in calls {
            out.push(c.await.unwrap());
        }
        out
    });
    for r in &replies {
        let r = r.as_ref().unwrap_or_else(|e| panic!("a call failed: {e}"));
        assert!(!r.content.trim().is_empty());
        assert!(r.usage.prompt_tokens > 100, "{:?}", r.usage);
    }
    let after = engine.status();
    assert_eq!(after.phase, EnginePhase::Ready);
    assert_eq!(after.restarts, 1, "{after:?}");
    assert_eq!(after.generation, first.generation + 1);
    assert_ne!(after.pid, Some(pid0));
    assert!(wait_dead(pid0, Duration::from_secs(2)), "the killed engine was reaped");
    // Every call was retried on the new process: more than one attempt each, all recorded.
    ledger.flush().unwrap();
    let records = Ledger::read(&ledger_path).unwrap();
    assert_eq!(records.len(), 4);
    assert!(
        records.iter().all(|r| r.error.is_none() && r.attempts >= 2),
        "{records:?}"
    );
    let log = std::fs::read_to_string(engine.log_path()).unwrap();
    assert!(
        log.contains("SmolLM2") || log.contains("llama"),
        "the engine logs to {}",
        engine.log_path().display()
    );
    // Stopping leaves no process behind.
    let pid1 = after.pid.unwrap();
    drop(gw);
    drop(rt);
    engine.stop();
    assert_eq!(engine.status().phase, EnginePhase::Stopped);
    assert!(
        wait_dead(pid1, Duration::from_secs(3)),
        "engine {pid1} still running after stop"
    );
}

/// One structured call of `role` with `system_prompt` and `user`; the raw reply.
async fn ask(gw: &Gateway, role: &str, system: &str, user: &str, schema: ReplySchema, max_tokens: u32) -> String {
    let mut req = ChatRequest::new("smol", role, vec![Message::system(system), Message::user(user)]);
    req.schema = Some(schema);
    req.max_tokens = Some(max_tokens);
    gw.chat(req).await.unwrap().content
}

#[ignore = "needs llama-server and SmolLM2: run scripts/test.sh"]
#[test]
fn llama_server_constrains_replies_to_each_roles_schema() {
    let m = smollm2("structured outputs");
    let dir = tempfile::tempdir().unwrap();
    let engine = Arc::new(LocalEngine::start("smol", &m, dir.path()).unwrap());
    let p = PromptSet::load(&PromptSet::default_dir()).unwrap();
    let (planner_system, _) = flexvln::agents::flexvln::planner::system_prompt(&Default::default(), &p, true).unwrap();
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    let cfg = llm_config(m);
    rt.block_on(async {
        let gw = engine_gateway(&cfg, dir.path(), &engine, None, None);
        let user = "Instruction: Go to the kitchen and pick up the red cup on the counter.\n\nNavigation History:\n(none)\n\nCurrent Observation:\n\
            Height off ground is 1.2 meters. Front: Objects in 3m: table, chair. Right: Objects in 3m: door. Back: Objects in 3m: sofa. Left: Objects in 3m: counter, sink.";
        // The four roles at once (the engine's slots decode them together).
        let options = "(A) Go forward to the table, facing toward a kitchen.\n(B) Turn left to the sink, facing toward a kitchen.\n(C) Stop here.";
        let arbiter_user = format!("Guidance: Go to the sink.\n\nDone so far for this guidance:\n(nothing yet)\n\nOptions:\n{options}\n\nAnswer with one letter.");
        let (plan, verdict, choice, target) = futures::join!(
            ask(&gw, "planner", &planner_system, user, planner::schema(true), 160),
            ask(&gw, "verifier", &p.get("verifier/system_json").unwrap().text, "The agent faces Left. What it sees in that direction: a counter and a sink.\n\nGuidance: Go to the counter.\n\nCan the agent carry out this guidance from here?", verifier::schema(), 48),
            ask(&gw, "arbiter", &p.get("arbiter/system_json").unwrap().text, &arbiter_user, arbiter::schema(3), 8),
            ask(&gw, "locator", &p.get("locator/system_json").unwrap().text, "Instruction: Go to the kitchen and pick up the red cup on the counter.", locator::schema(), 24),
        );
        // The grammar forces the shape; the parser accepts it or names a target that smuggled
        // in a clause from outside the action space (it cannot be the action itself).
        let v: serde_json::Value = serde_json::from_str(&plan).unwrap_or_else(|e| panic!("not JSON ({e}): {plan}"));
        if let Some(steps) = v["plan"]["guidance"].as_array() {
            assert!((1..=planner::MAX_STEPS).contains(&steps.len()), "{plan}");
            assert!(steps.iter().all(|s| ACTION_SPACE.contains(&s["action"].as_str().unwrap())), "{plan}");
            assert!(["Front", "Right", "Back", "Left"].contains(&v["plan"]["direction"].as_str().unwrap()), "{plan}");
        } else {
            assert_eq!(v["plan"]["finished"], true, "{plan}");
        }
        match planner::parse(&plan, true) {
            Ok(PlannerOutput::Step { guidance, .. }) => planner::check_action_space(&guidance).unwrap(),
            Ok(PlannerOutput::Finished { .. }) | Err(PlanError::OutsideActionSpace { .. }) => {}
            Err(e) => panic!("{e}: {plan}"),
        }
        verifier::parse(&verdict).unwrap_or_else(|e| panic!("{e}: {verdict}"));
        let v: serde_json::Value = serde_json::from_str(&choice).unwrap();
        assert!(["A", "B", "C"].contains(&v["answer"].as_str().unwrap()), "{choice}");
        locator::parse(&target).unwrap_or_else(|e| panic!("{e}: {target}"));
    });
}

#[ignore = "needs llama-server and SmolLM2: run scripts/test.sh"]
#[test]
fn engine_start_failures_and_repeated_crashes_are_clear_errors() {
    let m = smollm2("engine failures");
    let dir = tempfile::tempdir().unwrap();
    // Not a model file: the engine exits during start-up; the error quotes its log.
    let junk = dir.path().join("junk.gguf");
    std::fs::write(&junk, b"not a gguf file at all").unwrap();
    let mut bad = m.clone();
    bad.model_path = Some(junk);
    let e = LocalEngine::start("smol", &bad, dir.path()).unwrap_err();
    assert!(matches!(e, EngineError::Startup { .. }), "{e}");
    let msg = e.to_string();
    assert!(
        msg.contains("exited during start-up") && msg.contains("engine-smol.log") && msg.contains("last lines"),
        "{msg}"
    );
    let mut missing = m.clone();
    missing.model_path = Some(PathBuf::from("llm/nope.gguf"));
    let msg = LocalEngine::start("smol", &missing, dir.path())
        .unwrap_err()
        .to_string();
    assert!(
        msg.contains("model file not found") && msg.contains("nope.gguf") && msg.contains("setup_llm.sh"),
        "{msg}"
    );
    let mut nobin = m.clone();
    nobin.engine.binary = Some(dir.path().join("no-such-llama-server"));
    let msg = LocalEngine::start("smol", &nobin, dir.path()).unwrap_err().to_string();
    assert!(
        msg.contains("llama-server binary not found") && msg.contains("no-such-llama-server"),
        "{msg}"
    );
    // An engine that keeps crashing is given up, and calls then fail fatally (the run stops).
    let mut fragile = m;
    fragile.engine.max_restarts = 0;
    let engine = Arc::new(LocalEngine::start("smol", &fragile, dir.path()).unwrap());
    let st = engine.status();
    sigkill(st.pid.unwrap());
    let after = engine.wait_generation(st.generation, Duration::from_secs(10));
    assert!(
        matches!(&after.phase, EnginePhase::Failed(m) if m.contains("given up")),
        "{after:?}"
    );
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    let cfg = llm_config(fragile);
    let err = rt.block_on(async {
        let gw = engine_gateway(&cfg, dir.path(), &engine, None, None);
        gw.chat(ChatRequest::new("smol", "test", vec![Message::user("hi")]))
            .await
            .unwrap_err()
    });
    assert!(err.is_fatal() && err.to_string().contains("given up"), "{err}");
}

#[ignore = "needs llama-server and SmolLM2: run scripts/test.sh"]
#[test]
fn a_spawned_engine_dies_with_a_flexvln_killed_by_sigkill() {
    let _ = smollm2("engine orphans");
    let dir = tempfile::tempdir().unwrap();
    let config = dir.path().join("local.toml");
    std::fs::write(
        &config,
        format!(
            "[llm.models.smol]\nprovider = \"llama-server\"\nspawn = true\nmodel_path = \"{GGUF}\"\nmodel = \"SmolLM2-135M-Instruct\"\n\
             tokenizer = \"estimate\"\n[llm.models.smol.engine]\nparallel = 1\nctx_size = 2048\nthreads = 1\n"
        ),
    )
    .unwrap();
    let mut bench = std::process::Command::new(env!("CARGO_BIN_EXE_flexvln"))
        .args([
            "llm",
            "bench",
            "--config",
            config.to_str().unwrap(),
            "--requests",
            "1000",
            "--concurrency",
            "1",
            "--max-tokens",
            "4",
        ])
        .args(["--ledger", dir.path().join("ledger.jsonl").to_str().unwrap()])
        .env("RUST_LOG", "warn")
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let t = Instant::now();
    let engine = loop {
        if let Some((pid, _)) = children(bench.id())
            .into_iter()
            .find(|(_, comm)| comm.starts_with("llama-server"))
        {
            break pid;
        }
        assert!(
            t.elapsed() < Duration::from_secs(30),
            "no llama-server child of flexvln appeared"
        );
        std::thread::sleep(Duration::from_millis(20));
    };
    // Let the bench make calls, then kill flexvln without a chance to clean up.
    let t = Instant::now();
    while !std::fs::read_to_string(dir.path().join("ledger.jsonl")).is_ok_and(|l| !l.is_empty())
        && t.elapsed() < Duration::from_secs(30)
    {
        std::thread::sleep(Duration::from_millis(50));
    }
    assert!(alive(engine));
    bench.kill().unwrap();
    bench.wait().unwrap();
    assert!(
        wait_dead(engine, Duration::from_secs(3)),
        "llama-server {engine} outlived the flexvln that started it"
    );
    assert!(
        std::fs::read_to_string(dir.path().join("engine-smol.log")).is_ok(),
        "the engine log sits next to the ledger"
    );
}

fn sha256_of(p: &Path) -> String {
    use sha2::{Digest, Sha256};
    hex::encode(Sha256::digest(std::fs::read(p).unwrap()))
}

/// A copy of the engine binary at `to`; `extra` bytes appended make it another build that
/// still runs (an ELF loader ignores trailing bytes). Written to a temporary file and renamed,
/// as `scripts/setup_llm.sh` installs a build, so a running copy is never written to.
fn engine_copy(m: &ModelConfig, to: &Path, extra: &[u8]) {
    let mut bytes = std::fs::read(flexvln::llm::engine::find_binary("smol", &m.engine).unwrap()).unwrap();
    bytes.extend_from_slice(extra);
    let part = to.with_extension("part");
    std::fs::write(&part, bytes).unwrap();
    std::fs::set_permissions(&part, std::os::unix::fs::PermissionsExt::from_mode(0o755)).unwrap();
    std::fs::rename(&part, to).unwrap();
}

#[ignore = "needs llama-server and SmolLM2: run scripts/test.sh"]
#[test]
fn a_cached_reply_is_served_only_to_the_same_engine_build_and_model_file() {
    let mut m = smollm2("engine identity cache");
    let dir = tempfile::tempdir().unwrap();
    let (bin_a, bin_b) = (dir.path().join("server-a"), dir.path().join("server-b"));
    engine_copy(&m, &bin_a, b"");
    engine_copy(&m, &bin_b, b"\0another build");
    m.engine.parallel = 1;
    m.max_in_flight = 1;
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    let cache_dir = dir.path().join("cache");
    // One call through a gateway on the engine built from `binary`, with a shared read-write cache.
    let ask = |binary: &Path| -> (bool, String) {
        let mut m = m.clone();
        m.engine.binary = Some(binary.to_path_buf());
        let engine = Arc::new(LocalEngine::start("smol", &m, dir.path()).unwrap());
        let cfg = llm_config(m);
        let reply = rt.block_on(async {
            let gw = Gateway::build(
                &cfg,
                Arc::new(ResponseCache::new(CacheMode::ReadWrite, cache_dir.clone())),
                Arc::new(Ledger::open("t", None).unwrap()),
                &GatewayOptions {
                    engines: Engines::from_engines([engine.clone()]),
                    ..Default::default()
                },
            )
            .unwrap();
            gw.chat(ChatRequest::new(
                "smol",
                "test",
                vec![Message::user("Name one room of a house.")],
            ))
            .await
            .unwrap()
        });
        engine.stop();
        (reply.cache_hit, engine.identity().engine_sha256.clone())
    };
    let (hit, id_a) = ask(&bin_a);
    assert!(!hit, "the first call is a miss");
    assert_eq!(id_a, sha256_of(&bin_a));
    assert!(ask(&bin_a).0, "the same build reads its own reply back");
    let (hit, id_b) = ask(&bin_b);
    assert!(
        !hit,
        "another build of the engine is asked, not served the first build's reply"
    );
    assert_ne!(id_a, id_b);
    assert!(ask(&bin_b).0);
}

#[ignore = "needs llama-server and SmolLM2: run scripts/test.sh"]
#[test]
fn an_engine_whose_binary_was_replaced_is_not_restarted_into_the_new_build() {
    let mut m = smollm2("engine replaced");
    let dir = tempfile::tempdir().unwrap();
    let bin = dir.path().join("llama-server");
    engine_copy(&m, &bin, b"");
    m.engine.binary = Some(bin.clone());
    let engine = LocalEngine::start("smol", &m, dir.path()).unwrap();
    let st = engine.status();
    // A rebuild installed while the run goes, then the engine crashes.
    engine_copy(&m, &bin, b"\0rebuilt");
    sigkill(st.pid.unwrap());
    let after = engine.wait_generation(st.generation, Duration::from_secs(10));
    assert!(
        matches!(&after.phase, EnginePhase::Failed(msg) if msg.contains("the llama-server binary changed since it started")),
        "{after:?}"
    );
    assert_eq!(
        after.generation, st.generation,
        "no process of the new build was started"
    );
}

#[ignore = "needs the shared data, the models and llama-server: run scripts/test.sh"]
#[test]
fn a_run_records_its_engine_by_hash_and_a_resume_with_another_build_is_refused() {
    let m = smollm2("engine identity manifest");
    let data = crate::support::shared_data();
    let server = flexvln::llm::mock::MockServer::spawn(flexvln::llm::mock::MockConfig {
        responder: flexvln::llm::mock::Responder::from_fn(crate::pipeline::polite),
        ..Default::default()
    })
    .unwrap();
    let dir = tempfile::tempdir().unwrap();
    let bin = dir.path().join("llama-server");
    engine_copy(&m, &bin, b"");
    // The roles call the mock; the spawned model is started with the run and described in
    // its manifest whether or not a role calls it.
    let config = dir.path().join("exp.toml");
    std::fs::write(
        &config,
        format!(
            "[llm.models.m]\nbase_url = \"{}\"\nmodel = \"mock-model\"\n\
             [llm.models.smol]\nprovider = \"llama-server\"\nspawn = true\nmodel_path = \"{GGUF}\"\nmodel = \"SmolLM2-135M-Instruct\"\ntokenizer = \"estimate\"\n\
             [llm.models.smol.engine]\nparallel = 1\nctx_size = 2048\nthreads = 1\n\
             [llm.roles]\nplanner = \"m\"\nverifier = \"m\"\narbiter = \"m\"\nlocator = \"m\"\nperception = \"m\"\n\
             [llm.cache]\nmode = \"off\"\n[locator]\nranker = \"none\"\n[run]\ndataset = \"reverie\"\nsplit = \"val_unseen\"\nconcurrency = 2\n",
            server.base_url()
        ),
    )
    .unwrap();
    let out = dir.path().join("run");
    let flexvln = |args: &[&str]| {
        std::process::Command::new(env!("CARGO_BIN_EXE_flexvln"))
            .args(["--data-dir", data.to_str().unwrap()])
            .args(args)
            .env("FLEXVLN_LLAMA_SERVER", &bin)
            .env("RUST_LOG", "warn")
            .output()
            .unwrap()
    };
    let o = flexvln(&[
        "eval",
        "--config",
        config.to_str().unwrap(),
        "--limit",
        "2",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let manifest: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("manifest.json")).unwrap()).unwrap();
    let smol = &manifest["models"]["smol"];
    assert_eq!(smol["engine_sha256"], sha256_of(&bin).as_str(), "{smol}");
    assert_eq!(
        smol["model_sha256"],
        sha256_of(&flexvln::llm::engine::resolve_model_path(Path::new(GGUF))).as_str()
    );
    assert!(
        manifest["models"]["m"].get("engine_sha256").is_none(),
        "a remote model has no engine"
    );
    // Another build at the same path: the resume names the field and refuses.
    engine_copy(&m, &bin, b"\0rebuilt");
    let o = flexvln(&["eval", "--resume", out.to_str().unwrap()]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success());
    assert!(
        err.contains("resume refused") && err.contains("smol.engine_sha256"),
        "{err}"
    );
    // The build the run started with resumes (nothing left to run).
    engine_copy(&m, &bin, b"");
    let o = flexvln(&["eval", "--resume", out.to_str().unwrap()]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
}
