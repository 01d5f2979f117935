//! "A 429 means later, not never": answers 429 are retried within a time budget per call and
//! do not count against `max_attempts`; other failures stay count-bounded; a model without
//! rpm/tpm adapts its in-flight limit to the 429s. Real loopback HTTP against the mock; the
//! waits of minutes run on tokio's paused clock.

use std::path::Path;
use std::sync::Arc;
use std::time::Duration;

use flexvln::llm::cache::ResponseCache;
use flexvln::llm::config::{CacheMode, LlmConfig, ModelConfig, RetryConfig};
use flexvln::llm::mock::{Behaviour, Latency, MockConfig, MockServer};
use flexvln::llm::{ChatRequest, Gateway, GatewayOptions, Ledger, LlmError, Message};

use crate::support::stderr;

fn config(server: &MockServer, retry: RetryConfig, tweak: impl FnOnce(&mut ModelConfig)) -> LlmConfig {
    let mut m = ModelConfig::new("mock-model", Some(server.base_url()));
    m.timeout_s = 5.0;
    tweak(&mut m);
    let mut cfg = LlmConfig {
        models: Default::default(),
        roles: Default::default(),
        retry,
        cache: Default::default(),
        max_usd: None,
    };
    cfg.models.insert("m".into(), m);
    cfg
}

/// Fast count-bounded retries (as the other gateway tests), the default 429 budget.
fn fast() -> RetryConfig {
    RetryConfig {
        max_attempts: 6,
        base_delay_ms: 1,
        max_delay_ms: 20,
        ..Default::default()
    }
}

fn gateway(cfg: &LlmConfig, dir: &Path) -> (Gateway, Arc<Ledger>) {
    let ledger = Arc::new(Ledger::open("retries", Some(&dir.join("ledger.jsonl"))).unwrap());
    let cache = Arc::new(ResponseCache::new(CacheMode::Off, dir.join("cache")));
    let gw = Gateway::build(cfg, cache, ledger.clone(), &GatewayOptions::default()).unwrap();
    (gw, ledger)
}

fn ask(text: &str) -> ChatRequest {
    ChatRequest::new("m", "planner", vec![Message::user(text)])
}

fn rate_limited(retry_after: Option<&str>) -> Behaviour {
    Behaviour::RateLimited {
        retry_after: retry_after.map(str::to_string),
    }
}

#[tokio::test]
async fn twenty_429s_in_a_row_then_success_succeed_with_max_attempts_6() {
    // With Retry-After (the model pauses for it) and without (the call backs off with jitter).
    for retry_after in [Some("0.01"), None] {
        let server = MockServer::spawn(MockConfig::default()).unwrap();
        server.push_script(std::iter::repeat_n(rate_limited(retry_after), 20));
        let dir = tempfile::tempdir().unwrap();
        let (gw, ledger) = gateway(&config(&server, fast(), |_| {}), dir.path());
        let reply = gw
            .chat(ask("later"))
            .await
            .unwrap_or_else(|e| panic!("{retry_after:?}: {e}"));
        assert_eq!(reply.content, "echo: later");
        assert_eq!(reply.attempts, 21, "{retry_after:?}");
        assert_eq!(server.request_count(), 21);
        // The ledger keeps counting attempts and 429s.
        ledger.flush().unwrap();
        let recs = Ledger::read(ledger.path().unwrap()).unwrap();
        assert_eq!(recs.len(), 1);
        assert_eq!(
            (
                recs[0].attempts,
                recs[0].rate_limited,
                recs[0].http_status,
                recs[0].error.as_deref()
            ),
            (21, 20, Some(200), None),
            "{retry_after:?}"
        );
    }
}

#[tokio::test]
async fn without_retry_after_the_call_backs_off_instead_of_hammering() {
    let server = MockServer::spawn(MockConfig::default()).unwrap();
    server.push_script(std::iter::repeat_n(rate_limited(None), 5));
    let dir = tempfile::tempdir().unwrap();
    let retry = RetryConfig {
        base_delay_ms: 40,
        max_delay_ms: 80,
        ..fast()
    };
    let (gw, _ledger) = gateway(&config(&server, retry, |_| {}), dir.path());
    gw.chat(ask("x")).await.unwrap();
    let at: Vec<_> = server.requests().iter().map(|r| r.at).collect();
    // Waits of at least half the capped exponential: 20, 40, 40, 40, 40 ms.
    for (k, w) in at.windows(2).enumerate() {
        let gap = w[1].duration_since(w[0]);
        let floor = Duration::from_millis(if k == 0 { 20 } else { 40 });
        assert!(gap >= floor, "retry {k} came after {gap:?}, before {floor:?}");
    }
}

#[tokio::test]
async fn rate_limits_that_outlast_the_budget_fail_with_an_error_naming_it() {
    for retry_after in [Some("0.1"), None] {
        let server = MockServer::spawn(MockConfig::default()).unwrap();
        server.set_default(rate_limited(retry_after));
        let dir = tempfile::tempdir().unwrap();
        let retry = RetryConfig {
            rate_limit_budget_s: 0.5,
            base_delay_ms: 50,
            max_delay_ms: 100,
            max_attempts: 2,
        };
        let (gw, ledger) = gateway(&config(&server, retry, |_| {}), dir.path());
        let t = std::time::Instant::now();
        let e = gw.chat(ask("never")).await.unwrap_err();
        let waited = t.elapsed();
        let LlmError::Failed {
            status: Some(429),
            attempts,
            ref message,
            ..
        } = e
        else {
            panic!("expected a failed call with status 429, got {e:?}");
        };
        let text = e.to_string();
        assert!(
            text.contains("llm.retry.rate_limit_budget_s = 0.5 s") && text.contains("429"),
            "{text}"
        );
        assert!(!e.is_fatal(), "a 429 budget is this call's failure, not the run's");
        // Retried past max_attempts = 2, for about the budget, never past it.
        assert!(attempts > 2, "{retry_after:?}: {attempts} attempts: {message}");
        assert!(
            waited >= Duration::from_millis(350),
            "{retry_after:?}: gave up after {waited:?}"
        );
        assert_eq!(server.request_count() as u32, attempts);
        ledger.flush().unwrap();
        let rec = &Ledger::read(ledger.path().unwrap()).unwrap()[0];
        assert_eq!((rec.attempts, rec.rate_limited), (attempts, attempts));
        assert!(rec.error.as_deref().is_some_and(|m| m.contains("rate_limit_budget_s")));
    }
}

#[tokio::test]
async fn server_errors_stay_count_bounded_and_429s_between_them_do_not_count() {
    let server = MockServer::spawn(MockConfig::default()).unwrap();
    server.push_script([
        rate_limited(Some("0.01")),
        Behaviour::ServerError(503),
        rate_limited(None),
        rate_limited(Some("0.01")),
        Behaviour::ServerError(502),
        rate_limited(None),
        Behaviour::ServerError(500),
        Behaviour::Ok,
    ]);
    let dir = tempfile::tempdir().unwrap();
    let retry = RetryConfig {
        max_attempts: 3,
        ..fast()
    };
    let (gw, ledger) = gateway(&config(&server, retry, |_| {}), dir.path());
    match gw.chat(ask("x")).await {
        Err(LlmError::Failed {
            attempts: 7,
            status: Some(500),
            ..
        }) => {}
        other => panic!("expected a failure at the third 5xx (7 attempts, 4 of them 429), got {other:?}"),
    }
    assert_eq!(server.request_count(), 7);
    let t = ledger.summary().total;
    assert_eq!((t.attempts, t.rate_limited, t.failed), (7, 4, 1));
    // Without 429s the count is max_attempts, as before.
    server.clear_script();
    server.reset_stats();
    server.set_default(Behaviour::ServerError(503));
    assert!(matches!(
        gw.chat(ask("y")).await,
        Err(LlmError::Failed { attempts: 3, .. })
    ));
    assert_eq!(server.request_count(), 3);
}

#[tokio::test]
async fn insufficient_quota_stays_fatal() {
    let server = MockServer::spawn(MockConfig::default()).unwrap();
    server.push_script([rate_limited(Some("0.01")), Behaviour::InsufficientQuota]);
    let dir = tempfile::tempdir().unwrap();
    let (gw, _l) = gateway(&config(&server, fast(), |_| {}), dir.path());
    let e = gw.chat(ask("x")).await.unwrap_err();
    assert!(
        e.is_fatal() && matches!(e, LlmError::Fatal { status: Some(429), .. }),
        "{e:?}"
    );
    assert_eq!(server.request_count(), 2);
    assert_eq!(gw.halted(), Some(e));
}

#[tokio::test]
async fn a_429_with_exhausted_reset_headers_waits_for_the_reset() {
    let server = MockServer::spawn(MockConfig::default()).unwrap();
    let body = r#"{"error":{"message":"Rate limit reached","type":"requests","code":"rate_limit_exceeded"}}"#;
    server.push_script([Behaviour::Status {
        code: 429,
        body: body.into(),
        headers: vec![
            ("x-ratelimit-remaining-requests".into(), "0".into()),
            ("x-ratelimit-reset-requests".into(), "300ms".into()),
        ],
    }]);
    let dir = tempfile::tempdir().unwrap();
    // A long own backoff: if the reset were ignored, the call would wait 5 s or more, not 0.3.
    let retry = RetryConfig {
        base_delay_ms: 10_000,
        max_delay_ms: 10_000,
        ..fast()
    };
    let (gw, _l) = gateway(&config(&server, retry, |_| {}), dir.path());
    let reply = gw.chat(ask("x")).await.unwrap();
    assert_eq!((reply.attempts, server.request_count()), (2, 2));
    let r = server.requests();
    let gap = r[1].at.duration_since(r[0].at);
    assert!(
        gap >= Duration::from_millis(290),
        "retried after {gap:?}, before the reset"
    );
    assert!(
        gap < Duration::from_millis(4_500),
        "waited {gap:?}: the reset was not used"
    );
}

#[tokio::test]
async fn the_adaptive_limit_goes_down_under_429s_and_back_up_after() {
    let server = MockServer::spawn(MockConfig {
        latency: Latency::Fixed(Duration::from_millis(5)),
        ..Default::default()
    })
    .unwrap();
    let dir = tempfile::tempdir().unwrap();
    let cfg = config(&server, fast(), |m| m.max_in_flight = 16);
    let (gw, _l) = gateway(&cfg, dir.path());
    let start = gw.in_flight()["m"].clone();
    assert!(start.adaptive && start.limit == 16 && start.ceiling == 16, "{start:?}");
    let burst = |n: usize, tag: &'static str| {
        let gw = gw.clone();
        async move {
            let calls = (0..n).map(|i| {
                let gw = gw.clone();
                async move { gw.chat(ask(&format!("{tag} {i}"))).await }
            });
            futures::future::join_all(calls).await
        }
    };
    // A busy provider: half the requests answered 429.
    server.set_rate_limit_fraction(0.5, Some("0.005".into()));
    for r in burst(200, "busy").await {
        r.unwrap();
    }
    let busy = gw.in_flight()["m"].clone();
    assert!(busy.cuts >= 3 && busy.min <= 4, "the limit did not come down: {busy:?}");
    assert!(server.random_429s() > 50);
    // Calm again: it grows back, one step per round of successes, to the ceiling.
    server.set_rate_limit_fraction(0.0, None);
    for r in burst(400, "calm").await {
        r.unwrap();
    }
    let calm = gw.in_flight()["m"].clone();
    assert_eq!(calm.limit, 16, "the limit did not grow back: {calm:?} (after {busy:?})");
    assert!(calm.increases > busy.increases);
    // Under the limit the provider never saw more calls at once than it allowed.
    assert!(server.max_concurrent() <= 16);
    // With rpm configured the limit is fixed.
    let fixed = config(&server, fast(), |m| m.rpm = Some(60_000));
    let dir2 = tempfile::tempdir().unwrap();
    let (gw, _l) = gateway(&fixed, dir2.path());
    server.set_rate_limit_fraction(0.5, Some("0.005".into()));
    for i in 0..20 {
        gw.chat(ask(&format!("fixed {i}"))).await.unwrap();
    }
    let f = gw.in_flight()["m"].clone();
    assert!(!f.adaptive && f.limit == 64 && f.cuts == 0, "{f:?}");
}

/// Keep tokio's paused clock moving in small steps while the test waits for the mock's
/// answers: the mock runs on its own thread, and without a near timer the paused runtime
/// would jump straight to the next far one (a request timeout) whenever it waits for I/O.
fn tick() -> tokio::task::JoinHandle<()> {
    tokio::spawn(async {
        loop {
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
    })
}

#[tokio::test(start_paused = true)]
async fn the_default_budget_rides_out_minutes_of_429s() {
    let _tick = tick();
    let server = MockServer::spawn(MockConfig::default()).unwrap();
    let dir = tempfile::tempdir().unwrap();
    // The shipped defaults: 6 attempts, 250 ms .. 20 s backoff, 600 s for 429s.
    let cfg = config(&server, RetryConfig::default(), |m| m.timeout_s = 1e6);
    assert_eq!(cfg.retry.rate_limit_budget_s, 600.0);
    assert_eq!(cfg.retry.max_attempts, 6);
    let (gw, _l) = gateway(&cfg, dir.path());
    // 20 429s without Retry-After back off up to 20 s each: minutes, inside the budget.
    server.push_script(std::iter::repeat_n(rate_limited(None), 20));
    let t = tokio::time::Instant::now();
    let reply = gw.chat(ask("twenty")).await.unwrap();
    let took = t.elapsed();
    assert_eq!(reply.attempts, 21);
    assert!(
        took >= Duration::from_secs(100),
        "20 backed-off 429s took only {took:?}"
    );
    // Eight 429s asking for 30 s each: four minutes, then the answer.
    server.push_script(std::iter::repeat_n(rate_limited(Some("30")), 8));
    let t = tokio::time::Instant::now();
    let reply = gw.chat(ask("eight")).await.unwrap();
    assert_eq!(reply.attempts, 9);
    assert!(t.elapsed() >= Duration::from_secs(240), "{:?}", t.elapsed());
    // A provider that keeps asking for two more minutes: given up at the 600 s budget.
    server.set_default(rate_limited(Some("120")));
    let t = tokio::time::Instant::now();
    let e = gw.chat(ask("forever")).await.unwrap_err();
    let took = t.elapsed();
    assert!(e.to_string().contains("rate_limit_budget_s = 600 s"), "{e}");
    // The last wait that fits ends by 600 s (plus the clock's steps while answers travel).
    assert!(
        took >= Duration::from_secs(480) && took <= Duration::from_secs(620),
        "gave up after {took:?}"
    );
    assert!(matches!(e, LlmError::Failed { attempts: 5 | 6, .. }), "{e:?}");
}

/// `flexvln llm bench` against the loopback mock answering 60 % of requests 429: every call
/// succeeds, with and without Retry-After, and the report says where the adaptive limit
/// settled.
#[test]
fn llm_bench_at_60_percent_429s_succeeds_for_every_call() {
    for retry_after in [Some("0.02"), None] {
        let server = MockServer::spawn(MockConfig {
            rate_limit_fraction: 0.6,
            rate_limit_retry_after: retry_after.map(str::to_string),
            seed: 7,
            latency: Latency::Fixed(Duration::from_millis(2)),
            ..Default::default()
        })
        .unwrap();
        let dir = tempfile::tempdir().unwrap();
        let exp = dir.path().join("bench.toml");
        std::fs::write(
            &exp,
            format!(
                "[llm.models.m]\nbase_url = \"{}\"\nmodel = \"mock-model\"\nmax_in_flight = 16\n\
                 [llm.retry]\nbase_delay_ms = 5\nmax_delay_ms = 50\n",
                server.base_url()
            ),
        )
        .unwrap();
        let out = std::process::Command::new(env!("CARGO_BIN_EXE_flexvln"))
            .args(["llm", "bench", "--config", exp.to_str().unwrap()])
            .args(["--requests", "150", "--concurrency", "16", "--json"])
            .env("RUST_LOG", "warn")
            .output()
            .unwrap();
        assert!(out.status.success(), "{retry_after:?}: {}", stderr(&out));
        let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        assert_eq!((v["ok"].as_u64(), v["failed"].as_u64()), (Some(150), Some(0)), "{v}");
        let (attempts, limited) = (v["attempts"].as_u64().unwrap(), v["rate_limited"].as_u64().unwrap());
        // Every attempt beyond the first of a call was a 429 (no other failure here), and
        // the mock drew about 60 % of the attempts as 429s.
        assert_eq!(attempts, 150 + limited, "{v}");
        assert_eq!(limited, server.random_429s(), "{v}");
        let share = limited as f64 / attempts as f64;
        assert!((0.45..0.75).contains(&share), "429 share {share} in {v}");
        let l = &v["in_flight"];
        assert!(l["adaptive"] == true && l["cuts"].as_u64().unwrap() > 0, "{v}");
        assert_eq!(v["in_flight_limit"], l["limit"]);
        assert!(l["limit"].as_u64().unwrap() >= 1 && l["limit"].as_u64().unwrap() <= 16);
        // The text report says it too.
        let out = std::process::Command::new(env!("CARGO_BIN_EXE_flexvln"))
            .args(["llm", "bench", "--config", exp.to_str().unwrap()])
            .args(["--requests", "20", "--concurrency", "4"])
            .env("RUST_LOG", "warn")
            .output()
            .unwrap();
        assert!(out.status.success(), "{}", stderr(&out));
        let text = String::from_utf8_lossy(&out.stdout);
        assert!(
            text.contains("20 ok, 0 failed") && text.contains("adaptive in-flight limit"),
            "{text}"
        );
    }
}
