//! Rate limits across shards: the static split, keys that share a provider model, and the
//! Redis-shared limiter (real `redis-server` processes started here on free ports, real
//! `flexvln llm bench` processes sharing one limit against the loopback mock).

use serde_json::Value;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::Arc;
use std::time::{Duration, Instant};

use flexvln::llm::cache::ResponseCache;
use flexvln::llm::config::{CacheMode, LlmConfig, ModelConfig};
use flexvln::llm::mock::{MockConfig, MockServer, Responder};
use flexvln::llm::{ChatRequest, Gateway, GatewayOptions, Ledger, Message};

use crate::support::stderr;

#[tokio::test]
async fn a_shard_gets_its_static_share_and_keys_of_one_model_share_one_limiter() {
    let server = MockServer::spawn(MockConfig::default()).unwrap();
    let two_keys = |rpm: u32, tpm: u64| {
        let mut llm = LlmConfig {
            models: Default::default(),
            roles: Default::default(),
            retry: Default::default(),
            cache: Default::default(),
            max_usd: None,
        };
        for key in ["planner", "arbiter"] {
            let mut m = ModelConfig::new("mock-model", Some(server.base_url()));
            m.rpm = Some(rpm);
            m.tpm = Some(tpm);
            llm.models.insert(key.into(), m);
        }
        llm.validate(Path::new("t.toml")).unwrap();
        llm
    };
    let build = |llm: &LlmConfig, share: Option<u32>| {
        let ledger = Arc::new(Ledger::open("t", None).unwrap());
        Gateway::build(
            llm,
            Arc::new(ResponseCache::new(CacheMode::Off, "unused")),
            ledger,
            &GatewayOptions {
                limit_share: share,
                ..Default::default()
            },
        )
        .unwrap()
    };
    // One second's worth: 10 requests and 1,000 tokens; a shard of four gets a quarter.
    let llm = two_keys(600, 60_000);
    assert_eq!(
        build(&llm, None).limiter("planner").unwrap().levels(),
        (Some(10.0), Some(1000.0))
    );
    let (r, t) = build(&llm, Some(4)).limiter("planner").unwrap().levels();
    assert!(
        (r.unwrap() - 2.5).abs() < 0.01 && (t.unwrap() - 250.0).abs() < 0.5,
        "{r:?} {t:?}"
    );
    // Two keys calling the same model at the same endpoint draw from one bucket (here of one
    // request, refilled at 0.1 per second): a call through one empties the other's.
    let gw = build(&two_keys(6, 1_000_000), None);
    gw.chat(ChatRequest::new("planner", "planner", vec![Message::user("hi")]))
        .await
        .unwrap();
    let (r, _) = gw.limiter("arbiter").unwrap().levels();
    assert!(
        r.unwrap() < 0.5,
        "the planner's call was counted in the arbiter's bucket: {r:?}"
    );
    // ... so they must agree on it.
    let mut llm = two_keys(600, 60_000);
    llm.models.get_mut("planner").unwrap().rpm = Some(100);
    let err = llm.validate(Path::new("t.toml")).unwrap_err().to_string();
    assert!(
        err.contains("llm.models.planner.rpm") && err.contains("llm.models.arbiter") && err.contains("same endpoint"),
        "{err}"
    );
}

/// A `redis-server` on a free loopback port, killed when dropped.
struct Redis {
    child: Child,
    port: u16,
}

impl Drop for Redis {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// Start one, or `None` (with a notice) where `redis-server` is not installed; CI installs it
/// (scripts/test.sh), so there it must be present.
fn redis() -> Redis {
    let found = Command::new("redis-server")
        .arg("--version")
        .stdout(Stdio::null())
        .status()
        .is_ok_and(|s| s.success());
    assert!(
        found,
        "no redis-server on PATH: install it (`apt-get install redis-server`; scripts/test.sh does)"
    );
    let port = free_port();
    let child = Command::new("redis-server")
        .args([
            "--port",
            &port.to_string(),
            "--bind",
            "127.0.0.1",
            "--save",
            "",
            "--appendonly",
            "no",
        ])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .expect("start redis-server");
    let r = Redis { child, port };
    let t = Instant::now();
    while std::net::TcpStream::connect(("127.0.0.1", port)).is_err() {
        assert!(
            t.elapsed() < Duration::from_secs(10),
            "redis-server did not start on port {port}"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    r
}

fn config(dir: &Path, name: &str, url: &str, rpm: u32, limiter: &str) -> PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, format!("[llm.models.m]\nbase_url = \"{url}\"\nmodel = \"mock-model\"\nrpm = {rpm}\nmax_in_flight = 8\n{limiter}\n[llm.cache]\nmode = \"off\"\n")).unwrap();
    p
}

fn bench(config: &Path, requests: usize) -> Child {
    Command::new(env!("CARGO_BIN_EXE_flexvln"))
        .args([
            "llm",
            "bench",
            "--config",
            config.to_str().unwrap(),
            "--requests",
            &requests.to_string(),
            "--concurrency",
            "8",
            "--max-tokens",
            "16",
            "--prompt-tokens",
            "20",
            "--json",
        ])
        .env("RUST_LOG", "warn")
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap()
}

/// The most requests the mock received in any window of `w`.
fn max_in_window(at: &[Instant], w: Duration) -> usize {
    let mut best = 0;
    let mut start = 0;
    for end in 0..at.len() {
        while at[end].duration_since(at[start]) >= w {
            start += 1;
        }
        best = best.max(end - start + 1);
    }
    best
}

fn arrivals(server: &MockServer) -> Vec<Instant> {
    let mut at: Vec<Instant> = server.requests().iter().map(|r| r.at).collect();
    at.sort();
    at
}

#[ignore = "needs redis-server: run scripts/test.sh"]
#[test]
fn three_processes_sharing_a_redis_limit_stay_under_it_together_and_near_it() {
    let redis = redis();
    let server = MockServer::spawn(MockConfig {
        responder: Responder::fixed("ok"),
        ..Default::default()
    })
    .unwrap();
    let dir = tempfile::tempdir().unwrap();
    // 1,200 rpm: a bucket of 20 requests refilled at 19.67 per second, shared by three processes.
    let (rpm, per_process) = (1200u32, 40usize);
    let (cap, rate) = (f64::from(rpm) / 60.0, f64::from(rpm) * 59.0 / 3600.0);
    let key = format!("t{}", std::process::id());
    let shared = config(
        dir.path(),
        "shared.toml",
        &server.base_url(),
        rpm,
        &format!(
            "limiter = {{ backend = \"redis\", url = \"redis://127.0.0.1:{}/\", key = \"{key}\" }}",
            redis.port
        ),
    );
    let children: Vec<Child> = (0..3).map(|_| bench(&shared, per_process)).collect();
    for c in children {
        let o = c.wait_with_output().unwrap();
        assert!(o.status.success(), "{}", stderr(&o));
        let r: Value = serde_json::from_slice(&o.stdout).unwrap();
        assert_eq!(r["ok"], per_process as u64, "{r}");
    }
    let at = arrivals(&server);
    assert_eq!(at.len(), 3 * per_process);
    // Under the limit together: no window of w holds more than the bucket plus w of refill
    // (one request of slack for the trip from Redis to the mock).
    for w in [0.5, 1.0, 2.0, 4.0] {
        let most = max_in_window(&at, Duration::from_secs_f64(w));
        assert!(
            most as f64 <= cap + rate * w + 1.0,
            "{most} requests in {w} s against a shared limit of {rpm} rpm"
        );
    }
    // And near it: after the first bucketful the three went at the limit's pace.
    let span = at[at.len() - 1].duration_since(at[0]).as_secs_f64();
    let ideal = (at.len() as f64 - cap) / rate;
    assert!(
        span < ideal * 1.15 + 0.3,
        "{span:.2} s for what the limit allows in {ideal:.2} s"
    );

    // The same three processes each counting alone go three times over the limit: what the
    // checks above would catch.
    server.reset_stats();
    let alone = config(dir.path(), "alone.toml", &server.base_url(), rpm, "");
    let children: Vec<Child> = (0..3).map(|_| bench(&alone, per_process)).collect();
    for c in children {
        assert!(c.wait_with_output().unwrap().status.success());
    }
    let most = max_in_window(&arrivals(&server), Duration::from_secs(1));
    assert!(most as f64 > cap + rate + 1.0, "local limiters: {most} requests in 1 s");

    // A process with other limits on the same key is refused at start, naming both.
    let other = config(
        dir.path(),
        "other.toml",
        &server.base_url(),
        600,
        &format!(
            "limiter = {{ backend = \"redis\", url = \"redis://127.0.0.1:{}/\", key = \"{key}\" }}",
            redis.port
        ),
    );
    let o = bench(&other, 1).wait_with_output().unwrap();
    assert!(
        !o.status.success() && stderr(&o).contains("rpm=1200") && stderr(&o).contains("rpm=600"),
        "{}",
        stderr(&o)
    );
}

#[ignore = "needs redis-server: run scripts/test.sh"]
#[test]
fn an_unreachable_redis_is_an_error_at_start_and_an_outage_mid_run_stops_the_calls() {
    let redis = redis();
    let server = MockServer::spawn(MockConfig {
        responder: Responder::fixed("ok"),
        ..Default::default()
    })
    .unwrap();
    let dir = tempfile::tempdir().unwrap();
    // Nobody listens there: a clear error before any call, naming the field and the URL.
    let closed = free_port();
    let cfg = config(
        dir.path(),
        "closed.toml",
        &server.base_url(),
        600,
        &format!("limiter = {{ backend = \"redis\", url = \"redis://127.0.0.1:{closed}/\" }}"),
    );
    let t = Instant::now();
    let o = bench(&cfg, 5).wait_with_output().unwrap();
    assert!(!o.status.success());
    let err = stderr(&o);
    assert!(
        err.contains("llm.models.m.limiter")
            && err.contains(&format!("cannot reach Redis at redis://127.0.0.1:{closed}/")),
        "{err}"
    );
    // Refused by the start-up check, long before one call's outage allowance (the default
    // max_outage_s, 30 s) could have run out: relative to the configured allowance, not a
    // wall-clock bound.
    assert!(t.elapsed() < Duration::from_secs(30), "{:?}", t.elapsed());
    assert_eq!(server.request_count(), 0);
    // A password never shows: refused in the file, masked when it comes from the environment.
    let cfg = config(
        dir.path(),
        "pw.toml",
        &server.base_url(),
        600,
        "limiter = { backend = \"redis\", url = \"redis://:hunter2@127.0.0.1:6379/\" }",
    );
    let o = bench(&cfg, 1).wait_with_output().unwrap();
    assert!(
        !o.status.success() && stderr(&o).contains("without a password") && !stderr(&o).contains("hunter2"),
        "{}",
        stderr(&o)
    );
    let cfg = config(
        dir.path(),
        "env.toml",
        &server.base_url(),
        600,
        "limiter = { backend = \"redis\", url_env = \"FLEXVLN_TEST_REDIS_URL\" }",
    );
    let o = Command::new(env!("CARGO_BIN_EXE_flexvln"))
        .args([
            "llm",
            "bench",
            "--config",
            cfg.to_str().unwrap(),
            "--requests",
            "1",
            "--concurrency",
            "1",
        ])
        .env(
            "FLEXVLN_TEST_REDIS_URL",
            format!("redis://:hunter2@127.0.0.1:{closed}/"),
        )
        .output()
        .unwrap();
    assert!(
        !o.status.success() && stderr(&o).contains("***") && !stderr(&o).contains("hunter2"),
        "{}",
        stderr(&o)
    );

    // Redis goes away mid-run: the limiter fails closed (nothing is sent uncounted beyond the
    // slots already granted), and after max_outage_s the calls fail with the reason.
    let cfg = config(
        dir.path(),
        "outage.toml",
        &server.base_url(),
        1200,
        &format!(
            "limiter = {{ backend = \"redis\", url = \"redis://127.0.0.1:{}/\", max_outage_s = 1.0 }}",
            redis.port
        ),
    );
    let child = bench(&cfg, 400);
    let t = Instant::now();
    while server.request_count() < 30 {
        assert!(t.elapsed() < Duration::from_secs(10), "the bench did not start");
        std::thread::sleep(Duration::from_millis(5));
    }
    drop(redis); // SIGKILL
    let killed_at = Instant::now();
    let o = child.wait_with_output().unwrap();
    // Within a few outage allowances (max_outage_s = 1.0 above), relative to the setting.
    let allowance = Duration::from_secs_f64(1.0);
    assert!(
        killed_at.elapsed() < allowance * 6,
        "the calls stopped within the outage allowance: {:?}",
        killed_at.elapsed()
    );
    assert!(!o.status.success());
    let r: Value = serde_json::from_slice(&o.stdout).unwrap();
    assert!(r["failed"].as_u64().unwrap() > 300, "{r}");
    assert!(
        r["errors"]
            .as_object()
            .unwrap()
            .keys()
            .any(|k| k.contains("unreachable for")),
        "{r}"
    );
    let after = server
        .requests()
        .iter()
        .filter(|q| q.at > killed_at + Duration::from_millis(200))
        .count();
    assert!(
        after <= 8,
        "{after} calls went out after Redis went away (at most the 8 slots granted before)"
    );
}
