//! The LLM gateway against the loopback mock server: every error class, rate limits, the
//! cache, the ledger, the budget, secrets, and the supervised actor.

use std::path::Path;
use std::sync::Arc;
use std::time::{Duration, Instant};

use flexvln::actors::gateway::{Chat, GatewayFactory, InjectPanic, LlmGatewayActor, Status};
use flexvln::llm::cache::ResponseCache;
use flexvln::llm::config::{CacheMode, LlmConfig, ModelConfig, RetryConfig};
use flexvln::llm::gateway::parse_duration;
use flexvln::llm::limiter::RateLimiter;
use flexvln::llm::mock::{Behaviour, Latency, MockConfig, MockServer, Responder};
use flexvln::llm::{ChatRequest, Gateway, GatewayOptions, Ledger, LlmError, Message, Part};

use crate::support::{flexvln, stderr, stdout};

/// A config with one model key `m` pointing at the mock, fast retries, no cache.
fn config(server: &MockServer, tweak: impl FnOnce(&mut ModelConfig)) -> LlmConfig {
    let mut m = ModelConfig::new("mock-model", Some(server.base_url()));
    m.timeout_s = 2.0;
    m.price_input_per_mtok = 1.0;
    m.price_cached_input_per_mtok = 0.5;
    m.price_output_per_mtok = 2.0;
    tweak(&mut m);
    let mut cfg = LlmConfig {
        models: Default::default(),
        roles: Default::default(),
        retry: RetryConfig {
            max_attempts: 6,
            base_delay_ms: 1,
            max_delay_ms: 20,
            ..Default::default()
        },
        cache: Default::default(),
        max_usd: None,
    };
    cfg.models.insert("m".into(), m);
    cfg
}

struct Rig {
    gw: Gateway,
    ledger: Arc<Ledger>,
    _dir: tempfile::TempDir,
}

fn rig(cfg: &LlmConfig, mode: CacheMode, cache_dir: Option<&Path>, opts: GatewayOptions) -> Rig {
    let dir = tempfile::tempdir().unwrap();
    let ledger = Arc::new(Ledger::open("test-run", Some(&dir.path().join("ledger.jsonl"))).unwrap());
    let cache = Arc::new(ResponseCache::new(
        mode,
        cache_dir
            .map(Path::to_path_buf)
            .unwrap_or_else(|| dir.path().join("cache")),
    ));
    let gw = Gateway::build(cfg, cache, ledger.clone(), &opts).unwrap();
    Rig { gw, ledger, _dir: dir }
}

fn ask(text: &str) -> ChatRequest {
    ChatRequest::new("m", "planner", vec![Message::system("be brief"), Message::user(text)]).with_episode("ep1")
}

#[tokio::test]
async fn a_call_returns_content_and_records_usage_and_cost() {
    let server = MockServer::spawn(MockConfig::default()).unwrap();
    server.push_script([Behaviour::WrongUsage {
        prompt_tokens: 1000,
        completion_tokens: 10,
        cached_tokens: 400,
    }]);
    let r = rig(
        &config(&server, |_| {}),
        CacheMode::Off,
        None,
        GatewayOptions::default(),
    );
    let reply = r.gw.chat(ask("hello there")).await.unwrap();
    assert_eq!(reply.content, "echo: hello there");
    assert_eq!(
        (
            reply.usage.prompt_tokens,
            reply.usage.completion_tokens,
            reply.usage.cached_tokens
        ),
        (1000, 10, 400)
    );
    // 600 uncached at $1/M + 400 cached at $0.5/M + 10 out at $2/M.
    let want = (600.0 * 1.0 + 400.0 * 0.5 + 10.0 * 2.0) / 1e6;
    assert!((reply.cost_usd - want).abs() < 1e-15);
    assert_eq!(reply.attempts, 1);
    r.ledger.flush().unwrap();
    let recs = Ledger::read(r.ledger.path().unwrap()).unwrap();
    assert_eq!(recs.len(), 1);
    let rec = &recs[0];
    assert_eq!(
        (
            rec.run_id.as_str(),
            rec.role.as_str(),
            rec.model.as_str(),
            rec.provider_model.as_str()
        ),
        ("test-run", "planner", "m", "mock-model")
    );
    assert_eq!(rec.episode_id.as_deref(), Some("ep1"));
    assert_eq!(
        (
            rec.prompt_tokens,
            rec.completion_tokens,
            rec.cached_tokens,
            rec.http_status
        ),
        (1000, 10, 400, Some(200))
    );
    assert!(!rec.cache_hit && rec.error.is_none() && rec.latency_ms > 0.0);
    // The wire request is OpenAI's.
    let body = &server.requests()[0].body;
    assert_eq!(body["model"], "mock-model");
    assert_eq!(body["messages"][1]["content"], "hello there");
    assert_eq!(body["max_tokens"], 512);
}

#[tokio::test]
async fn transient_failures_are_retried_until_success() {
    let server = MockServer::spawn(MockConfig::default()).unwrap();
    server.push_script([
        Behaviour::ServerError(500),
        Behaviour::Drop,
        Behaviour::Truncated,
        Behaviour::MalformedJson,
        Behaviour::Hang,
        Behaviour::Ok,
    ]);
    let r = rig(
        &config(&server, |m| m.timeout_s = 0.3),
        CacheMode::Off,
        None,
        GatewayOptions::default(),
    );
    let reply = r.gw.chat(ask("persist")).await.unwrap();
    assert_eq!(reply.attempts, 6);
    assert_eq!(server.request_count(), 6);
    let s = r.ledger.summary().total;
    assert_eq!((s.calls, s.attempts, s.failed), (1, 6, 0));
}

#[tokio::test]
async fn retries_are_bounded_and_other_4xx_fail_at_once() {
    let server = MockServer::spawn(MockConfig::default()).unwrap();
    server.set_default(Behaviour::ServerError(503));
    let mut cfg = config(&server, |_| {});
    cfg.retry.max_attempts = 3;
    let r = rig(&cfg, CacheMode::Off, None, GatewayOptions::default());
    match r.gw.chat(ask("x")).await {
        Err(LlmError::Failed {
            attempts: 3,
            status: Some(503),
            ..
        }) => {}
        other => panic!("expected a failed call after 3 attempts, got {other:?}"),
    }
    assert_eq!(server.request_count(), 3);
    server.reset_stats();
    server.set_default(Behaviour::BadRequest);
    match r.gw.chat(ask("y")).await {
        Err(
            e @ LlmError::Failed {
                attempts: 1,
                status: Some(400),
                ..
            },
        ) => assert!(!e.is_fatal()),
        other => panic!("expected one attempt for a 400, got {other:?}"),
    }
    assert_eq!(server.request_count(), 1);
    // A plain 4xx does not halt the gateway.
    server.set_default(Behaviour::Ok);
    assert!(r.gw.chat(ask("z")).await.is_ok());
    assert_eq!(r.ledger.summary().total.failed, 2);
}

#[tokio::test]
async fn fatal_answers_halt_the_gateway_with_one_message() {
    for (b, status, words) in [
        (Behaviour::Unauthorized, 401, "unauthorized"),
        (Behaviour::Forbidden, 403, "forbidden"),
        (Behaviour::UnknownModel, 404, "unknown model"),
        (Behaviour::InsufficientQuota, 429, "insufficient quota"),
    ] {
        let server = MockServer::spawn(MockConfig::default()).unwrap();
        server.set_default(b);
        let r = rig(
            &config(&server, |_| {}),
            CacheMode::Off,
            None,
            GatewayOptions::default(),
        );
        let e = r.gw.chat(ask("x")).await.unwrap_err();
        assert!(e.is_fatal(), "{e}");
        assert!(
            matches!(e, LlmError::Fatal { status: Some(s), .. } if s == status),
            "{e:?}"
        );
        let msg = e.to_string();
        assert!(
            msg.contains("model `m`") && msg.contains(words) && msg.contains("run is stopped"),
            "{msg}"
        );
        // Later calls fail with the same error without touching the network.
        let again = r.gw.chat(ask("y")).await.unwrap_err();
        assert_eq!(again, e);
        assert_eq!(server.request_count(), 1, "{words}");
        assert_eq!(r.gw.halted(), Some(e));
    }
}

#[test]
fn retry_after_and_reset_durations_parse() {
    let d = |s: &str| parse_duration(s).map(|d| d.as_millis());
    assert_eq!(d("2"), Some(2000));
    assert_eq!(d("0.5"), Some(500));
    assert_eq!(d("1m30s"), Some(90_000));
    assert_eq!(d("250ms"), Some(250));
    assert_eq!(d("6m0s"), Some(360_000));
    assert_eq!(d("1h2m"), Some(3_720_000));
    assert_eq!(d("1.5s"), Some(1500));
    assert_eq!(d(""), None);
    assert_eq!(d("soon"), None);
    assert_eq!(d("-3"), None);
    assert_eq!(d("5 parsecs"), None);
}

#[tokio::test]
async fn a_429_pauses_the_model_for_retry_after_then_resumes() {
    let server = MockServer::spawn(MockConfig::default()).unwrap();
    server.push_script([Behaviour::RateLimited {
        retry_after: Some("400ms".into()),
    }]);
    let r = rig(
        &config(&server, |_| {}),
        CacheMode::Off,
        None,
        GatewayOptions::default(),
    );
    let gw = r.gw.clone();
    let t0 = Instant::now();
    let first = tokio::spawn(async move { gw.chat(ask("first")).await });
    // Wait until the 429 has been answered, then issue a second call.
    while server.request_count() < 1 {
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    tokio::time::sleep(Duration::from_millis(30)).await;
    let second = r.gw.chat(ask("second")).await.unwrap();
    let first = first.await.unwrap().unwrap();
    assert_eq!((first.attempts, second.attempts), (2, 1));
    let reqs = server.requests();
    assert_eq!(reqs.len(), 3);
    // Nothing reached the server during the pause: every later request came >= 400 ms after t0.
    for q in &reqs[1..] {
        assert!(
            q.at.duration_since(t0) >= Duration::from_millis(390),
            "{:?}",
            q.at.duration_since(t0)
        );
    }
    assert_eq!(r.ledger.summary().total.rate_limited, 1);
}

#[tokio::test]
async fn exhausted_headers_pause_dispatch_and_resync_the_buckets() {
    let server = MockServer::spawn(MockConfig {
        rate_limit_headers: true,
        rpm: Some(1000),
        ..Default::default()
    })
    .unwrap();
    let r = rig(
        &config(&server, |m| m.rpm = Some(600_000)),
        CacheMode::Off,
        None,
        GatewayOptions::default(),
    );
    r.gw.chat(ask("a")).await.unwrap();
    let (level, _) = r.gw.limiter("m").unwrap().levels();
    // The server said 999 remain (its limit is 1000); our bucket holds 10,000. Allow for refill.
    let refill = server.requests()[0].at.elapsed().as_secs_f64() * 600_000.0 / 60.0;
    assert!(
        level.unwrap() <= 999.0 + refill + 1e-6,
        "bucket {level:?} not resynced to the server's 999 remaining"
    );
    // A success that says nothing remains for 300 ms holds the next call back.
    let ok_body = r#"{"id":"x","object":"chat.completion","choices":[{"index":0,"message":{"role":"assistant","content":"ok"},"finish_reason":"stop"}],"usage":{"prompt_tokens":5,"completion_tokens":1,"total_tokens":6}}"#;
    server.push_script([Behaviour::Status {
        code: 200,
        body: ok_body.into(),
        headers: vec![
            ("x-ratelimit-remaining-requests".into(), "0".into()),
            ("x-ratelimit-reset-requests".into(), "300ms".into()),
        ],
    }]);
    let t = Instant::now();
    assert_eq!(r.gw.chat(ask("b")).await.unwrap().content, "ok");
    r.gw.chat(ask("c")).await.unwrap();
    let last = server.requests().last().unwrap().at;
    assert!(
        last.duration_since(t) >= Duration::from_millis(290),
        "not paused: {:?}",
        last.duration_since(t)
    );
}

#[tokio::test]
async fn the_limiter_serves_fifo_so_a_large_request_is_not_starved() {
    let limiter = RateLimiter::new(None, Some(60_000)); // holds 1,000 tokens, refills ~983 per second
    assert!(limiter.acquire(1_000).await); // drain the bucket
    let order = Arc::new(std::sync::Mutex::new(Vec::new()));
    let mut tasks = Vec::new();
    for (name, tokens) in [("large", 800u64), ("small1", 10), ("small2", 10), ("small3", 10)] {
        let (l, o) = (limiter.clone(), order.clone());
        tasks.push(tokio::spawn(async move {
            assert!(l.acquire(tokens).await);
            o.lock().unwrap().push(name);
        }));
        tokio::time::sleep(Duration::from_millis(5)).await; // queue in this order
    }
    for t in tasks {
        t.await.unwrap();
    }
    // The small ones would fit long before the large one; FIFO makes them wait for it.
    assert_eq!(*order.lock().unwrap(), vec!["large", "small1", "small2", "small3"]);
    // Settling refunds an over-estimate.
    let (_, before) = limiter.levels();
    limiter.settle(500, 100);
    let (_, after) = limiter.levels();
    assert!(after.unwrap() - before.unwrap() >= 399.0, "{before:?} -> {after:?}");
    limiter.close();
    assert!(!limiter.acquire(1).await);
}

#[tokio::test]
async fn the_rpm_bucket_spaces_requests_after_the_burst() {
    let limiter = RateLimiter::new(Some(6_000), None); // burst of 100 (one second's worth), then ~98 per second
    let t = Instant::now();
    for _ in 0..100 {
        assert!(limiter.acquire(1).await);
    }
    let burst = t.elapsed();
    for _ in 0..50 {
        assert!(limiter.acquire(1).await);
    }
    let took = t.elapsed();
    assert!(
        took >= Duration::from_millis(480),
        "50 requests past the burst need ~0.51 s, took {took:?}"
    );
    // A ratio, not a wall-clock bound (the machine may be busy): the 100 of the burst take
    // far less than the 50 paced after it.
    assert!(
        burst * 4 < took - burst,
        "the burst is immediate: {burst:?} vs {took:?}"
    );
    limiter.close();
}

#[tokio::test]
async fn the_cache_replays_a_finished_run_without_network_calls() {
    let server = MockServer::spawn(MockConfig::default()).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let cfg = config(&server, |_| {});
    let prompts: Vec<String> = (0..5).map(|i| format!("question {i}")).collect();
    let first: Vec<String> = {
        let r = rig(&cfg, CacheMode::ReadWrite, Some(dir.path()), GatewayOptions::default());
        let mut out = Vec::new();
        for p in &prompts {
            out.push(r.gw.chat(ask(p)).await.unwrap().content);
        }
        // A repeat within the run is a hit that costs nothing.
        let again = r.gw.chat(ask(&prompts[0])).await.unwrap();
        assert!(again.cache_hit && again.cost_usd == 0.0 && again.attempts == 0);
        let t = r.ledger.summary().total;
        assert_eq!((t.calls, t.cache_hits), (6, 1));
        out
    };
    assert_eq!(server.request_count(), 5);
    // A new run in read mode: zero network calls, byte-identical replies.
    server.set_default(Behaviour::ServerError(500));
    let r = rig(&cfg, CacheMode::Read, Some(dir.path()), GatewayOptions::default());
    for (p, want) in prompts.iter().zip(&first) {
        let reply = r.gw.chat(ask(p)).await.unwrap();
        assert!(reply.cache_hit);
        assert_eq!(&reply.content, want);
    }
    assert_eq!(server.request_count(), 5);
    assert_eq!(r.ledger.summary().total.cost_usd, 0.0);
    // Read mode never writes; off mode never reads.
    server.set_default(Behaviour::Ok);
    r.gw.chat(ask("new in read mode")).await.unwrap();
    let off = rig(&cfg, CacheMode::Off, Some(dir.path()), GatewayOptions::default());
    assert!(!off.gw.chat(ask(&prompts[0])).await.unwrap().cache_hit);
    let files = walk(dir.path());
    assert_eq!(files.len(), 5, "{files:?}");
    // Errors are never cached.
    server.set_default(Behaviour::BadRequest);
    let rw = rig(&cfg, CacheMode::ReadWrite, Some(dir.path()), GatewayOptions::default());
    assert!(rw.gw.chat(ask("will fail")).await.is_err());
    assert_eq!(walk(dir.path()).len(), 5);
}

fn walk(dir: &Path) -> Vec<std::path::PathBuf> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        if p.is_dir() {
            out.extend(walk(&p));
        } else {
            out.push(p);
        }
    }
    out
}

#[tokio::test]
async fn cache_keys_cover_decoding_samples_and_image_content() {
    let server = MockServer::spawn(MockConfig::default()).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let r = rig(
        &config(&server, |_| {}),
        CacheMode::ReadWrite,
        Some(dir.path()),
        GatewayOptions::default(),
    );
    let img = |bytes: &[u8]| {
        ChatRequest::new(
            "m",
            "verifier",
            vec![Message {
                role: "user".into(),
                content: vec![
                    Part::Text("feasible?".into()),
                    Part::Image {
                        mime: "image/png".into(),
                        data: Arc::new(bytes.to_vec()),
                    },
                ],
            }],
        )
    };
    r.gw.chat(img(b"image-one")).await.unwrap();
    assert!(r.gw.chat(img(b"image-one")).await.unwrap().cache_hit);
    assert!(!r.gw.chat(img(b"image-two")).await.unwrap().cache_hit);
    let mut hot = ask("sample me");
    hot.temperature = Some(0.7);
    r.gw.chat(hot.clone()).await.unwrap();
    assert!(r.gw.chat(hot.clone()).await.unwrap().cache_hit);
    hot.sample_index = 1;
    assert!(
        !r.gw.chat(hot.clone()).await.unwrap().cache_hit,
        "another sample is another key"
    );
    let mut tmpl = ask("sample me");
    tmpl.temperature = Some(0.7);
    tmpl.prompt_hash = Some("other-template".into());
    assert!(
        !r.gw.chat(tmpl).await.unwrap().cache_hit,
        "the template hash is part of the key"
    );
    // The image travelled as a data URL, but the cache stores no image bytes.
    let url = server.requests()[0].body["messages"][0]["content"][1]["image_url"]["url"]
        .as_str()
        .unwrap()
        .to_string();
    assert!(url.starts_with("data:image/png;base64,"));
    for f in walk(dir.path()) {
        let text = std::fs::read_to_string(&f).unwrap();
        assert!(!text.contains("aW1hZ2Utb25l"), "base64 of the image in {}", f.display());
    }
}

#[test]
fn concurrent_cache_writers_of_one_key_leave_one_valid_entry() {
    use flexvln::llm::cache::CacheEntry;
    let dir = tempfile::tempdir().unwrap();
    let cache = Arc::new(ResponseCache::new(CacheMode::ReadWrite, dir.path()));
    let key = "ab".repeat(32);
    let entry = CacheEntry {
        key: key.clone(),
        model: "m".into(),
        content: "x".repeat(100_000),
        usage: Default::default(),
    };
    std::thread::scope(|s| {
        for _ in 0..8 {
            let (c, e) = (cache.clone(), entry.clone());
            s.spawn(move || {
                for _ in 0..20 {
                    c.put(&e).unwrap();
                }
            });
        }
    });
    assert_eq!(cache.get(&key).unwrap(), entry);
    let files = walk(dir.path());
    assert_eq!(files.len(), 1, "no temporary files are left: {files:?}");
    // A torn entry (as after a crash without atomic writes) is a miss, not an error.
    std::fs::write(&files[0], "{\"key\": \"ab").unwrap();
    assert!(cache.get(&key).is_none());
}

/// Two processes that share a cache directory (two gateways here, each with its own claims)
/// ask one request at the same time, and the endpoint answers each differently, as a batched
/// local engine or a provider may: both must use the reply stored first, so that a run
/// replays from the cache exactly as it ran. (Found on two SmolLM2 shards sharing a working
/// directory: with "the last rename wins", a replayed episode's third prompt differed by a
/// token from the one it had sent.)
#[tokio::test]
async fn two_processes_sharing_a_cache_use_the_reply_stored_first() {
    use std::sync::atomic::{AtomicUsize, Ordering};
    let served = Arc::new(AtomicUsize::new(0));
    let n = served.clone();
    let server = MockServer::spawn(MockConfig {
        latency: Latency::Fixed(Duration::from_millis(300)),
        responder: Responder::from_fn(move |_| format!("reply number {}", n.fetch_add(1, Ordering::SeqCst))),
        ..Default::default()
    })
    .unwrap();
    let shared = tempfile::tempdir().unwrap();
    let cfg = config(&server, |_| {});
    let process = || {
        rig(
            &cfg,
            CacheMode::ReadWrite,
            Some(shared.path()),
            GatewayOptions::default(),
        )
    };
    let (a, b) = (process(), process());
    let (ra, rb) = tokio::join!(a.gw.chat(ask("the same question")), b.gw.chat(ask("the same question")));
    let (ra, rb) = (ra.unwrap(), rb.unwrap());
    assert_eq!(server.request_count(), 2, "both asked: processes share no claims");
    assert!(!ra.cache_hit && !rb.cache_hit);
    assert_eq!(ra.content, rb.content, "both use the reply stored first");
    assert!(ra.content.starts_with("reply number "), "{}", ra.content);
    // Both calls were made and are in each process's ledger.
    assert_eq!(a.ledger.summary().total.calls + b.ledger.summary().total.calls, 2);
    // A third process replays that reply without a call.
    let c = process();
    let rc = c.gw.chat(ask("the same question")).await.unwrap();
    assert!(rc.cache_hit);
    assert_eq!(rc.content, ra.content);
    assert_eq!(server.request_count(), 2);
}

#[test]
fn a_cache_entry_once_stored_is_never_replaced_and_a_damaged_one_is() {
    use flexvln::llm::cache::{CacheEntry, Stored};
    let dir = tempfile::tempdir().unwrap();
    let (one, other) = (
        ResponseCache::new(CacheMode::ReadWrite, dir.path()),
        ResponseCache::new(CacheMode::ReadWrite, dir.path()),
    );
    let entry = |content: &str| CacheEntry {
        key: "cd".repeat(32),
        model: "m".into(),
        content: content.into(),
        usage: Default::default(),
    };
    assert_eq!(one.put(&entry("first")).unwrap(), Stored::Ours);
    assert_eq!(other.put(&entry("first")).unwrap(), Stored::Ours, "the same reply");
    assert_eq!(other.put(&entry("second")).unwrap(), Stored::Theirs(entry("first")));
    assert_eq!(one.get(&"cd".repeat(32)).unwrap().content, "first");
    let files = walk(dir.path());
    assert_eq!(files.len(), 1, "no temporary files are left: {files:?}");
    std::fs::write(&files[0], "{\"key\": \"cd").unwrap();
    assert_eq!(other.put(&entry("third")).unwrap(), Stored::Ours);
    assert_eq!(one.get(&"cd".repeat(32)).unwrap().content, "third");
}

#[tokio::test]
async fn the_budget_stops_new_calls_and_lets_in_flight_ones_finish() {
    let server = MockServer::spawn(MockConfig {
        latency: Latency::Fixed(Duration::from_millis(100)),
        ..Default::default()
    })
    .unwrap();
    server.set_default(Behaviour::WrongUsage {
        prompt_tokens: 10_000,
        completion_tokens: 0,
        cached_tokens: 0,
    });
    // $1 per million input tokens: each call costs $0.01.
    let in_flight = Arc::new(std::sync::atomic::AtomicUsize::new(0));
    let r = rig(
        &config(&server, |_| {}),
        CacheMode::Off,
        None,
        GatewayOptions {
            max_usd: Some(0.025),
            in_flight: Some(in_flight.clone()),
            ..Default::default()
        },
    );
    let calls: Vec<_> = (0..6)
        .map(|i| {
            let gw = r.gw.clone();
            tokio::spawn(async move { gw.chat(ask(&format!("q{i}"))).await })
        })
        .collect();
    tokio::time::sleep(Duration::from_millis(50)).await;
    assert_eq!(
        in_flight.load(std::sync::atomic::Ordering::Relaxed),
        6,
        "all six are at the provider"
    );
    let mut ok = 0;
    for c in calls {
        ok += usize::from(c.await.unwrap().is_ok());
    }
    assert_eq!(ok, 6, "calls already admitted when the budget was crossed still finish");
    assert_eq!(r.ledger.summary().total.calls, 6, "nothing is lost from the ledger");
    assert_eq!(in_flight.load(std::sync::atomic::Ordering::Relaxed), 0);
    match r.gw.chat(ask("one more")).await {
        Err(e @ LlmError::BudgetExhausted { .. }) => assert!(e.is_fatal() && e.to_string().contains("budget")),
        other => panic!("expected the budget to stop the call, got {other:?}"),
    }
    assert_eq!(server.request_count(), 6);
}

#[test]
fn the_api_key_never_reaches_logs_cache_ledger_or_errors() {
    const SECRET: &str = "sk-test-5ecret-never-logged";
    std::env::set_var("FLEXVLN_TEST_SECRET_KEY", SECRET);
    let server = MockServer::spawn(MockConfig::default()).unwrap();
    server.push_script([
        Behaviour::ServerError(500),
        Behaviour::Ok,
        Behaviour::BadRequest,
        Behaviour::Unauthorized,
    ]);
    let dir = tempfile::tempdir().unwrap();
    let logs = Arc::new(std::sync::Mutex::new(Vec::<u8>::new()));
    let sink = logs.clone();
    let subscriber = tracing_subscriber::fmt()
        .with_max_level(tracing::Level::TRACE)
        .with_writer(move || LogSink(sink.clone()))
        .finish();
    let errors = tracing::subscriber::with_default(subscriber, || {
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .unwrap();
        rt.block_on(async {
            let cfg = config(&server, |m| m.api_key_env = Some("FLEXVLN_TEST_SECRET_KEY".into()));
            let r = rig(
                &cfg,
                CacheMode::ReadWrite,
                Some(&dir.path().join("cache")),
                GatewayOptions::default(),
            );
            let mut errors = Vec::new();
            for q in ["a", "b", "c"] {
                if let Err(e) = r.gw.chat(ask(q)).await {
                    errors.push(format!("{e} {e:?}"));
                }
            }
            r.ledger.flush().unwrap();
            std::fs::copy(r.ledger.path().unwrap(), dir.path().join("ledger.jsonl")).unwrap();
            errors
        })
    });
    assert_eq!(errors.len(), 2);
    // The key was used...
    let auth = server.requests()[0].header("authorization").map(str::to_string);
    assert_eq!(auth.as_deref(), Some(&*format!("Bearer {SECRET}")));
    // ...and is nowhere else.
    let logs = String::from_utf8(logs.lock().unwrap().clone()).unwrap();
    assert!(!logs.is_empty(), "trace logs were captured");
    assert!(!logs.contains(SECRET), "key in logs");
    for e in &errors {
        assert!(!e.contains(SECRET), "key in an error: {e}");
    }
    for f in walk(dir.path()) {
        assert!(
            !std::fs::read_to_string(&f).unwrap().contains(SECRET),
            "key in {}",
            f.display()
        );
    }
}

struct LogSink(Arc<std::sync::Mutex<Vec<u8>>>);
impl std::io::Write for LogSink {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        self.0.lock().unwrap().extend_from_slice(buf);
        Ok(buf.len())
    }
    fn flush(&mut self) -> std::io::Result<()> {
        Ok(())
    }
}

#[actix::test]
async fn the_gateway_actor_is_restarted_after_a_crash_and_callers_do_not_hang() {
    let server = MockServer::spawn(MockConfig {
        latency: Latency::Fixed(Duration::from_millis(300)),
        ..Default::default()
    })
    .unwrap();
    let dir = tempfile::tempdir().unwrap();
    let cfg = config(&server, |_| {});
    let ledger = Arc::new(Ledger::open("actor", None).unwrap());
    let cache = Arc::new(ResponseCache::new(CacheMode::Off, dir.path()));
    let l = ledger.clone();
    let factory: GatewayFactory =
        Arc::new(move || Gateway::build(&cfg, cache.clone(), l.clone(), &GatewayOptions::default()));
    let addr = LlmGatewayActor::start_supervised(factory);
    assert!(addr.send(Chat(ask("before"))).await.unwrap().is_ok());
    // A call in flight while the actor crashes, and calls queued behind the crash.
    let in_flight = addr.send(Chat(ask("in flight")));
    let in_flight = actix::spawn(in_flight);
    tokio::time::sleep(Duration::from_millis(50)).await;
    addr.send(InjectPanic).await.unwrap();
    let after = tokio::time::timeout(Duration::from_secs(5), addr.send(Chat(ask("after"))))
        .await
        .expect("no hang");
    assert_eq!(after.unwrap().unwrap().content, "echo: after");
    let r = tokio::time::timeout(Duration::from_secs(5), in_flight)
        .await
        .expect("the in-flight caller does not hang");
    match r.unwrap() {
        Ok(Ok(_)) | Ok(Err(LlmError::Unavailable)) | Err(_) => {}
        other => panic!("unexpected in-flight outcome {other:?}"),
    }
    let status = addr.send(Status).await.unwrap();
    assert_eq!(status.restarts, 1);
    assert!(status.ready);
    // The ledger outlives the restart.
    assert!(ledger.summary().total.calls >= 2);
}

#[actix::test]
async fn hundreds_of_calls_overlap_through_the_actor() {
    let server = MockServer::spawn(MockConfig {
        latency: Latency::Fixed(Duration::from_millis(200)),
        ..Default::default()
    })
    .unwrap();
    let cfg = config(&server, |m| m.max_in_flight = 1000);
    let ledger = Arc::new(Ledger::open("overlap", None).unwrap());
    let cache = Arc::new(ResponseCache::new(CacheMode::Off, "."));
    let l = ledger.clone();
    let factory: GatewayFactory =
        Arc::new(move || Gateway::build(&cfg, cache.clone(), l.clone(), &GatewayOptions::default()));
    let addr = LlmGatewayActor::start_supervised(factory);
    let calls: Vec<_> = (0..400).map(|i| addr.send(Chat(ask(&format!("q{i}"))))).collect();
    let results = futures::future::join_all(calls).await;
    assert!(results.into_iter().all(|r| r.unwrap().is_ok()));
    assert!(
        server.max_concurrent() >= 200,
        "only {} calls overlapped",
        server.max_concurrent()
    );
}

#[test]
fn experiment_files_are_parsed_strictly_and_validated() {
    use flexvln::run::ExperimentConfig;
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("exp.toml");
    let load = |text: &str| {
        std::fs::write(&p, text).unwrap();
        ExperimentConfig::load(&p).map_err(|e| e.to_string())
    };
    let ok = "[llm.models.planner]\nmodel = \"gpt-4o-mini\"\nrpm = 500\n[llm.roles]\nplanner = \"planner\"\n";
    let cfg = load(ok).unwrap();
    assert_eq!(cfg.llm.models["planner"].max_tokens, 512);
    assert_eq!(cfg.llm.model_for_role("planner"), Some("planner"));
    let err = load("[llm.models.planner]\nmodel = \"x\"\nrmp = 5\n").unwrap_err();
    assert!(err.contains("exp.toml") && err.contains("rmp"), "{err}");
    let err = load("[llm.models.planner]\nmodel = \"x\"\nrpm = 0\n").unwrap_err();
    assert!(
        err.contains("llm.models.planner.rpm") && err.contains("positive"),
        "{err}"
    );
    let err = load("[llm.models.planner]\nmodel = \"x\"\napi_key_env = \"sk-abc\"\n").unwrap_err();
    assert!(err.contains("api_key_env") && err.contains("never the key"), "{err}");
    let err = load("[llm.models.planner]\nmodel = \"x\"\nbase_url = \"ftp://x\"\n").unwrap_err();
    assert!(err.contains("base_url"), "{err}");
    let err = load("[llm.models.a]\nmodel = \"x\"\n[llm.roles]\nplanner = \"b\"\n").unwrap_err();
    assert!(err.contains("llm.roles.planner") && err.contains("[a]"), "{err}");
    let err = load("[llm.models.planner]\nmodel = \"x\"\ntemperature = \"hot\"\n").unwrap_err();
    assert!(err.contains("exp.toml") && err.contains("temperature"), "{err}");
    // The shipped examples all parse.
    for f in [
        "llm_openai.toml",
        "llm_vllm.toml",
        "llm_llamacpp.toml",
        "llm_ollama.toml",
    ] {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("configs").join(f);
        ExperimentConfig::load(&path).unwrap_or_else(|e| panic!("{e}"));
    }
}

#[test]
fn llm_bench_reports_against_the_mock_and_never_prints_the_key() {
    let server = MockServer::spawn(MockConfig {
        latency: Latency::Fixed(Duration::from_millis(20)),
        ..Default::default()
    })
    .unwrap();
    server.push_script([
        Behaviour::ServerError(502),
        Behaviour::RateLimited {
            retry_after: Some("50ms".into()),
        },
    ]);
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_flexvln"))
        .args([
            "llm",
            "bench",
            "--base-url",
            &server.base_url(),
            "--model",
            "mock-model",
            "--api-key-env",
            "FLEXVLN_BENCH_KEY",
            "--requests",
            "40",
            "--concurrency",
            "8",
            "--json",
        ])
        .env("FLEXVLN_BENCH_KEY", "sk-bench-secret")
        .env("RUST_LOG", "trace")
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", stderr(&out));
    let v: serde_json::Value = serde_json::from_str(stdout(&out).trim()).unwrap();
    for k in [
        "ok",
        "failed",
        "attempts",
        "rate_limited",
        "retries",
        "wall_s",
        "achieved_rpm",
        "p50_ms",
        "p95_ms",
        "p99_ms",
        "tokens",
        "cost_usd",
    ] {
        assert!(!v[k].is_null(), "missing {k} in {v}");
    }
    assert_eq!((v["ok"].as_u64(), v["failed"].as_u64()), (Some(40), Some(0)));
    assert_eq!(
        (
            v["attempts"].as_u64(),
            v["retries"].as_u64(),
            v["rate_limited"].as_u64()
        ),
        (Some(42), Some(2), Some(1))
    );
    assert!(v["p50_ms"].as_f64().unwrap() >= 20.0);
    assert!(!stderr(&out).contains("sk-bench-secret") && !stdout(&out).contains("sk-bench-secret"));
    // A missing key variable is one clear error.
    let out = flexvln(&[
        "llm",
        "bench",
        "--base-url",
        &server.base_url(),
        "--api-key-env",
        "FLEXVLN_NOT_SET_ANYWHERE",
        "--requests",
        "1",
        "--concurrency",
        "1",
    ]);
    assert!(!out.status.success());
    assert!(
        stderr(&out).contains("FLEXVLN_NOT_SET_ANYWHERE") && stderr(&out).contains("not set"),
        "{}",
        stderr(&out)
    );
}

#[test]
fn responder_controls_reply_content() {
    let server = MockServer::spawn(MockConfig {
        responder: Responder::fixed("Finished!"),
        ..Default::default()
    })
    .unwrap();
    let rt = tokio::runtime::Runtime::new().unwrap();
    let reply = rt.block_on(async {
        let r = rig(
            &config(&server, |_| {}),
            CacheMode::Off,
            None,
            GatewayOptions::default(),
        );
        r.gw.chat(ask("anything")).await.unwrap()
    });
    assert_eq!(reply.content, "Finished!");
}

#[tokio::test]
async fn unparseable_replies_are_reasked_a_bounded_number_of_times() {
    use flexvln::llm::reask::{ask_parsed, AskError};
    let server = MockServer::spawn(MockConfig::default()).unwrap();
    server.push_script([
        Behaviour::Content("no idea".into()),
        Behaviour::Content("Direction: 3".into()),
    ]);
    let r = rig(
        &config(&server, |_| {}),
        CacheMode::Off,
        None,
        GatewayOptions::default(),
    );
    let parse = |s: &str| {
        s.strip_prefix("Direction: ")
            .and_then(|d| d.parse::<u32>().ok())
            .ok_or_else(|| "expected `Direction: <n>`".to_string())
    };
    let gw = r.gw.clone();
    let (dir, reply) = ask_parsed(
        |q| {
            let gw = gw.clone();
            async move { gw.chat(q).await }
        },
        ask("where?"),
        2,
        parse,
    )
    .await
    .unwrap();
    assert_eq!((dir, reply.content.as_str()), (3, "Direction: 3"));
    // The second ask carried the bad reply and the error back to the model.
    let second = &server.requests()[1].body["messages"];
    assert_eq!(second[2]["content"], "no idea");
    assert!(second[3]["content"]
        .as_str()
        .unwrap()
        .contains("expected `Direction: <n>`"));
    // Every ask is in the ledger with its re-ask index.
    r.ledger.flush().unwrap();
    let reasks: Vec<u32> = Ledger::read(r.ledger.path().unwrap())
        .unwrap()
        .iter()
        .map(|c| c.reask)
        .collect();
    assert_eq!(reasks, vec![0, 1]);
    // The bound holds.
    server.set_default(Behaviour::Content("still no idea".into()));
    let gw = r.gw.clone();
    let err = ask_parsed(
        |q| {
            let gw = gw.clone();
            async move { gw.chat(q).await }
        },
        ask("again?"),
        2,
        parse,
    )
    .await
    .unwrap_err();
    assert!(matches!(err, AskError::Unparseable { asks: 3, .. }), "{err:?}");
    assert_eq!(server.request_count(), 5);
}

#[test]
fn openai_defaults_come_from_the_environment_like_the_sdks() {
    let server = MockServer::spawn(MockConfig::default()).unwrap();
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_flexvln"))
        .args([
            "llm",
            "bench",
            "--model",
            "gpt-4o-mini",
            "--requests",
            "3",
            "--concurrency",
            "2",
            "--json",
        ])
        .env("OPENAI_BASE_URL", server.base_url())
        .env("OPENAI_API_KEY", "sk-from-env")
        .env("RUST_LOG", "warn")
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", stderr(&out));
    assert_eq!(server.request_count(), 3);
    let req = &server.requests()[0];
    assert_eq!(req.header("authorization"), Some("Bearer sk-from-env"));
    assert_eq!(req.body["model"], "gpt-4o-mini");
}

#[test]
fn token_estimates_use_tiktoken_for_openai_models_and_chars_otherwise() {
    use flexvln::llm::config::Tokenizer;
    use flexvln::llm::tokens;
    assert_eq!(tokens::resolve(Tokenizer::Auto, "gpt-4o-mini"), Tokenizer::O200kBase);
    assert_eq!(tokens::resolve(Tokenizer::Auto, "openai/gpt-4.1"), Tokenizer::O200kBase);
    assert_eq!(tokens::resolve(Tokenizer::Auto, "gpt-4-turbo"), Tokenizer::Cl100kBase);
    assert_eq!(tokens::resolve(Tokenizer::Auto, "llama3.2:3b"), Tokenizer::Estimate);
    assert_eq!(tokens::count_text(Tokenizer::O200kBase, "hello world"), 2);
    assert_eq!(tokens::count_text(Tokenizer::Estimate, "hello world"), 3); // ceil(11 / 4)
    let mut m = ModelConfig::new("local", None);
    m.tokenizer = Tokenizer::Estimate;
    m.image_tokens = 100;
    let msgs = vec![
        Message::system("abcd"),
        Message {
            role: "user".into(),
            content: vec![
                Part::Text("abcdefgh".into()),
                Part::Image {
                    mime: "image/png".into(),
                    data: Arc::new(vec![0; 10]),
                },
            ],
        },
    ];
    // (4 + 1) + (4 + 2 + 100)
    assert_eq!(tokens::estimate_prompt(&m, &msgs), 111);
}

#[tokio::test]
async fn a_model_named_by_an_environment_variable_calls_its_url_and_an_unset_one_is_named() {
    let server = MockServer::spawn(MockConfig::default()).unwrap();
    // A variable name of this test's own: no other test reads it.
    let var = "FLEXVLN_TEST_VLLM_URL_BASE_URL_ENV";
    let cfg = config(&server, |m| {
        m.base_url = None;
        m.base_url_env = Some(var.into());
    });
    cfg.validate(Path::new("exp.toml")).unwrap();
    std::env::remove_var(var);
    let dir = tempfile::tempdir().unwrap();
    let ledger = Arc::new(Ledger::open("t", None).unwrap());
    let cache = Arc::new(ResponseCache::new(CacheMode::Off, dir.path().join("cache")));
    let e = Gateway::build(&cfg, cache.clone(), ledger.clone(), &GatewayOptions::default())
        .err()
        .expect("an unset variable is an error")
        .to_string();
    assert!(
        e.contains(var) && e.contains("llm.models.m.base_url_env") && e.contains("is not set"),
        "{e}"
    );
    std::env::set_var(var, "not a url");
    let e = Gateway::build(&cfg, cache.clone(), ledger.clone(), &GatewayOptions::default())
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains(var) && e.contains("not an http(s) URL"), "{e}");
    // Set: the calls go there, and no OpenAI key is asked for.
    std::env::set_var(var, server.base_url());
    let gw = Gateway::build(&cfg, cache, ledger, &GatewayOptions::default()).unwrap();
    assert_eq!(gw.chat(ask("hi")).await.unwrap().content, "echo: hi");
    assert_eq!(server.request_count(), 1);
    std::env::remove_var(var);
    // Not together with base_url; a URL in place of the name is refused.
    let mut both = cfg.clone();
    both.models.get_mut("m").unwrap().base_url = Some(server.base_url());
    let e = both.validate(Path::new("exp.toml")).unwrap_err().to_string();
    assert!(e.contains("llm.models.m.base_url_env"), "{e}");
    let mut url = cfg.clone();
    url.models.get_mut("m").unwrap().base_url_env = Some("http://127.0.0.1:8000/v1".into());
    let e = url.validate(Path::new("exp.toml")).unwrap_err().to_string();
    assert!(e.contains("the NAME of an environment variable"), "{e}");
}
