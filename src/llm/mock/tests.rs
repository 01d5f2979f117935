use std::io::{BufRead, BufReader, Read, Write};
use std::net::TcpStream;
use std::time::{Duration, Instant};

use serde_json::{json, Value};

use super::*;

fn chat_body(text: &str) -> Value {
    json!({"model": "gpt-4o-mini", "messages": [{"role": "user", "content": text}]})
}

fn client() -> reqwest::Client {
    reqwest::Client::builder().pool_max_idle_per_host(1024).build().unwrap()
}

async fn post(c: &reqwest::Client, s: &MockServer, body: &Value) -> reqwest::Response {
    c.post(format!("{}/chat/completions", s.base_url()))
        .json(body)
        .send()
        .await
        .unwrap()
}

async fn post_json(c: &reqwest::Client, s: &MockServer, body: &Value) -> (u16, reqwest::header::HeaderMap, Value) {
    let r = post(c, s, body).await;
    let status = r.status().as_u16();
    let headers = r.headers().clone();
    (status, headers, r.json().await.unwrap())
}

fn content_of(v: &Value) -> &str {
    v["choices"][0]["message"]["content"].as_str().unwrap()
}

// --- raw HTTP helpers --------------------------------------------------------------------

fn raw_req(method: &str, path: &str, body: &str, extra: &str) -> String {
    format!(
        "{method} {path} HTTP/1.1\r\nhost: localhost\r\ncontent-type: application/json\r\ncontent-length: {}\r\n{extra}\r\n{body}",
        body.len()
    )
}

/// (status, lower-case headers, body) of one response read off `r`.
fn read_resp(r: &mut BufReader<TcpStream>) -> (u16, Vec<(String, String)>, String) {
    let mut line = String::new();
    r.read_line(&mut line).unwrap();
    let status: u16 = line.split(' ').nth(1).unwrap().parse().unwrap();
    let mut headers = Vec::new();
    loop {
        let mut l = String::new();
        r.read_line(&mut l).unwrap();
        let l = l.trim_end();
        if l.is_empty() {
            break;
        }
        let (k, v) = l.split_once(':').unwrap();
        headers.push((k.trim().to_ascii_lowercase(), v.trim().to_string()));
    }
    let len: usize = headers
        .iter()
        .find(|(k, _)| k == "content-length")
        .unwrap()
        .1
        .parse()
        .unwrap();
    let mut body = vec![0; len];
    r.read_exact(&mut body).unwrap();
    (status, headers, String::from_utf8(body).unwrap())
}

// --- tests ---------------------------------------------------------------------------------

#[tokio::test]
async fn ok_reply_shape_and_usage() {
    let s = MockServer::spawn(MockConfig::default()).unwrap();
    assert!(s.base_url().starts_with("http://127.0.0.1:") && s.base_url().ends_with("/v1"));
    let body = json!({
        "model": "gpt-4o",
        "temperature": 0.0,
        "messages": [
            {"role": "system", "content": "You are x"},
            {"role": "user", "content": [
                {"type": "text", "text": "hello world"},
                {"type": "image_url", "image_url": {"url": "data:image/png;base64,AAAA"}}
            ]}
        ]
    });
    let r = client()
        .post(format!("{}/chat/completions", s.base_url()))
        .bearer_auth("sk-secret")
        .json(&body)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    assert_eq!(r.headers()["content-type"], "application/json");
    let v: Value = r.json().await.unwrap();
    assert_eq!(v["id"], "chatcmpl-mock-1");
    assert_eq!(v["object"], "chat.completion");
    assert_eq!(v["model"], "gpt-4o");
    assert!(v["created"].as_u64().unwrap() > 1_600_000_000);
    assert_eq!(v["choices"][0]["index"], 0);
    assert_eq!(v["choices"][0]["message"]["role"], "assistant");
    assert_eq!(content_of(&v), "echo: hello world");
    assert_eq!(v["choices"][0]["finish_reason"], "stop");
    // P = ceil((9 + 11) / 4) + 85 + 2 * 4 = 98; C = ceil(17 / 4) = 5
    assert_eq!(v["usage"]["prompt_tokens"], 98);
    assert_eq!(v["usage"]["completion_tokens"], 5);
    assert_eq!(v["usage"]["total_tokens"], 103);
    assert_eq!(v["usage"]["prompt_tokens_details"]["cached_tokens"], 0);
    assert_eq!(estimate_prompt_tokens(&body), 98);

    let reqs = s.requests();
    assert_eq!(reqs.len(), 1);
    assert_eq!(s.request_count(), 1);
    assert_eq!(reqs[0].path, "/v1/chat/completions");
    assert_eq!(reqs[0].body, body);
    assert_eq!(reqs[0].header("Authorization"), Some("Bearer sk-secret"));
    assert!(reqs[0].headers.iter().all(|(k, _)| *k == k.to_ascii_lowercase()));

    // second id increments; WrongUsage numbers pass through; fixed responder
    s.push_script([Behaviour::WrongUsage {
        prompt_tokens: 7,
        completion_tokens: 3,
        cached_tokens: 2,
    }]);
    let (_, _, v) = post_json(&client(), &s, &chat_body("hi")).await;
    assert_eq!(v["id"], "chatcmpl-mock-2");
    assert_eq!(content_of(&v), "echo: hi");
    assert_eq!(
        v["usage"],
        json!({"prompt_tokens": 7, "completion_tokens": 3, "total_tokens": 10, "prompt_tokens_details": {"cached_tokens": 2}})
    );

    s.reset_stats();
    assert_eq!(s.request_count(), 0);
    s.shutdown();

    let s = MockServer::spawn(MockConfig {
        responder: Responder::fixed("FORWARD"),
        ..Default::default()
    })
    .unwrap();
    let (_, _, v) = post_json(&client(), &s, &chat_body("hi")).await;
    assert_eq!(content_of(&v), "FORWARD");
}

#[tokio::test]
async fn script_fifo_then_default() {
    let s = MockServer::spawn(MockConfig::default()).unwrap();
    let c = client();
    s.push_script([Behaviour::Content("a".into()), Behaviour::ServerError(503)]);
    s.push_script([Behaviour::Content("b".into())]);
    assert_eq!(s.script_len(), 3);
    s.set_default(Behaviour::Content("z".into()));
    let (st, _, v) = post_json(&c, &s, &chat_body("1")).await;
    assert_eq!((st, content_of(&v)), (200, "a"));
    assert_eq!(post(&c, &s, &chat_body("2")).await.status(), 503);
    for want in ["b", "z", "z"] {
        let (_, _, v) = post_json(&c, &s, &chat_body("x")).await;
        assert_eq!(content_of(&v), want);
    }
    let texts: Vec<String> = s.requests().iter().map(|r| last_user_text(&r.body)).collect();
    assert_eq!(texts, ["1", "2", "x", "x", "x"]);
    s.push_script([Behaviour::Ok, Behaviour::Ok]);
    s.clear_script();
    let (_, _, v) = post_json(&c, &s, &chat_body("x")).await;
    assert_eq!(content_of(&v), "z");
}

#[tokio::test]
async fn error_behaviours() {
    let s = MockServer::spawn(MockConfig::default()).unwrap();
    let c = client();
    let cases: Vec<(Behaviour, u16, &str)> = vec![
        (
            Behaviour::RateLimited {
                retry_after: Some("1m30s".into()),
            },
            429,
            "rate_limit_exceeded",
        ),
        (Behaviour::RateLimited { retry_after: None }, 429, "rate_limit_exceeded"),
        (Behaviour::InsufficientQuota, 429, "insufficient_quota"),
        (Behaviour::Unauthorized, 401, "invalid_api_key"),
        (Behaviour::Forbidden, 403, "unsupported_country_region_territory"),
        (Behaviour::UnknownModel, 404, "model_not_found"),
        (Behaviour::BadRequest, 400, "invalid_request_error"),
        (Behaviour::ServerError(500), 500, "server_error"),
        (Behaviour::ServerError(502), 502, "server_error"),
        (Behaviour::ServerError(503), 503, "server_error"),
    ];
    s.push_script(cases.iter().map(|c| c.0.clone()));
    for (b, status, code) in &cases {
        let (st, h, v) = post_json(&c, &s, &chat_body("x")).await;
        assert_eq!(st, *status, "{b:?}");
        assert_eq!(v["error"]["code"], *code, "{b:?}");
        assert!(v["error"]["message"].as_str().is_some_and(|m| !m.is_empty()));
        assert_eq!(h["content-type"], "application/json");
        match b {
            Behaviour::RateLimited { retry_after: Some(_) } => {
                assert_eq!(h["retry-after"], "1m30s");
                assert_eq!(v["error"]["type"], "requests");
            }
            Behaviour::RateLimited { retry_after: None } => assert!(h.get("retry-after").is_none()),
            Behaviour::InsufficientQuota => assert_eq!(v["error"]["type"], "insufficient_quota"),
            Behaviour::UnknownModel => {
                assert!(v["error"]["message"].as_str().unwrap().contains("gpt-4o-mini"))
            }
            _ => {}
        }
    }
    // raw status with custom headers and body
    s.push_script([Behaviour::Status {
        code: 418,
        body: "teapot".into(),
        headers: vec![
            ("content-type".into(), "text/plain".into()),
            ("x-custom".into(), "1".into()),
        ],
    }]);
    let r = post(&c, &s, &chat_body("x")).await;
    assert_eq!(r.status(), 418);
    assert_eq!(r.headers()["content-type"], "text/plain");
    assert_eq!(r.headers()["x-custom"], "1");
    assert_eq!(r.text().await.unwrap(), "teapot");
    // the connection is still usable after all of these
    let (st, _, _) = post_json(&c, &s, &chat_body("x")).await;
    assert_eq!(st, 200);
}

#[tokio::test]
async fn validation_models_health_and_routing() {
    let s = MockServer::spawn(MockConfig {
        known_models: Some(vec!["gpt-4o".into(), "gpt-4o-mini".into()]),
        ..Default::default()
    })
    .unwrap();
    let c = client();
    let url = format!("{}/chat/completions", s.base_url());
    // not JSON
    let r = c.post(&url).body("not json").send().await.unwrap();
    assert_eq!(r.status(), 400);
    let v: Value = r.json().await.unwrap();
    assert_eq!(v["error"]["type"], "invalid_request_error");
    // lacks messages / model
    for body in [json!({"model": "gpt-4o"}), json!({"messages": []})] {
        let (st, _, v) = post_json(&c, &s, &body).await;
        assert_eq!(st, 400);
        assert_eq!(v["error"]["code"], "invalid_request_error");
    }
    // unknown model
    let (st, _, v) = post_json(&c, &s, &json!({"model": "gpt-5", "messages": []})).await;
    assert_eq!(st, 404);
    assert_eq!(v["error"]["code"], "model_not_found");
    // known model, and the path without /v1
    let r = c
        .post(format!("http://{}/chat/completions", s.addr()))
        .json(&chat_body("x"))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    assert_eq!(s.request_count(), 5);
    assert_eq!(s.requests()[0].body, Value::Null);
    assert_eq!(s.requests()[4].path, "/chat/completions");

    let v: Value = c
        .get(format!("{}/models", s.base_url()))
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    assert_eq!(v["object"], "list");
    let ids: Vec<&str> = v["data"]
        .as_array()
        .unwrap()
        .iter()
        .map(|m| m["id"].as_str().unwrap())
        .collect();
    assert_eq!(ids, ["gpt-4o", "gpt-4o-mini"]);
    assert_eq!(v["data"][0]["object"], "model");

    let r = c.get(format!("http://{}/health", s.addr())).send().await.unwrap();
    assert_eq!(r.status(), 200);
    assert_eq!(r.json::<Value>().await.unwrap(), json!({"status": "ok"}));

    let r = c.get(format!("{}/nope", s.base_url())).send().await.unwrap();
    assert_eq!(r.status(), 404);
    assert!(r.json::<Value>().await.unwrap()["error"].is_object());
    let r = c.get(&url).send().await.unwrap();
    assert_eq!(r.status(), 405);
    assert_eq!(s.request_count(), 5, "non-chat requests are not recorded");
}

#[tokio::test]
async fn hang_times_out_and_shutdown_closes_it() {
    let s = MockServer::spawn(MockConfig::default()).unwrap();
    s.set_default(Behaviour::Hang);
    let c = reqwest::Client::builder()
        .timeout(Duration::from_millis(300))
        .build()
        .unwrap();
    let t0 = Instant::now();
    let e = c
        .post(format!("{}/chat/completions", s.base_url()))
        .json(&chat_body("x"))
        .send()
        .await
        .unwrap_err();
    assert!(e.is_timeout(), "{e:?}");
    assert!(t0.elapsed() >= Duration::from_millis(300));
    assert_eq!(s.request_count(), 1);
    assert_eq!(s.max_concurrent(), 1);
    // the client went away: the server notices and stops counting it in flight
    let deadline = Instant::now() + Duration::from_secs(2);
    while s.in_flight() > 0 && Instant::now() < deadline {
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    assert_eq!(s.in_flight(), 0);

    // a request hanging when the server shuts down sees its connection closed
    let c = client();
    let url = format!("{}/chat/completions", s.base_url());
    let pending = tokio::spawn(async move { c.post(url).json(&chat_body("x")).send().await });
    while s.request_count() < 2 {
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    let addr = s.addr();
    s.shutdown();
    let r = tokio::time::timeout(Duration::from_secs(2), pending)
        .await
        .expect("not closed")
        .unwrap();
    assert!(r.is_err());
    assert!(
        std::net::TcpStream::connect(addr).is_err(),
        "still accepting after shutdown"
    );
}

#[tokio::test]
async fn drop_truncated_malformed() {
    let s = MockServer::spawn(MockConfig::default()).unwrap();
    let url = format!("{}/chat/completions", s.base_url());
    // Drop: connection error, no response
    s.push_script([Behaviour::Drop]);
    let e = client().post(&url).json(&chat_body("x")).send().await.unwrap_err();
    assert!(!e.is_timeout() && e.status().is_none(), "{e:?}");

    // Truncated: headers arrive, body fails
    s.push_script([Behaviour::Truncated]);
    let r = client().post(&url).json(&chat_body("x")).send().await.unwrap();
    assert_eq!(r.status(), 200);
    let full: usize = r.headers()["content-length"].to_str().unwrap().parse().unwrap();
    assert!(full > 100);
    assert!(r.bytes().await.is_err());

    // MalformedJson: 200 application/json, invalid body
    s.push_script([Behaviour::MalformedJson]);
    let r = client().post(&url).json(&chat_body("x")).send().await.unwrap();
    assert_eq!(r.status(), 200);
    assert_eq!(r.headers()["content-type"], "application/json");
    assert_eq!(r.text().await.unwrap(), "{\"choices\": [");
    s.push_script([Behaviour::MalformedJson]);
    let e = client()
        .post(&url)
        .json(&chat_body("x"))
        .send()
        .await
        .unwrap()
        .json::<Value>()
        .await
        .unwrap_err();
    assert!(e.is_decode(), "{e:?}");

    // Delay wraps any behaviour
    s.push_script([Behaviour::delayed(
        Duration::from_millis(150),
        Behaviour::ServerError(502),
    )]);
    let t0 = Instant::now();
    let r = client().post(&url).json(&chat_body("x")).send().await.unwrap();
    assert_eq!(r.status(), 502);
    assert!(t0.elapsed() >= Duration::from_millis(150));
    assert_eq!(s.request_count(), 5);
}

#[test]
fn keep_alive_pipelining_and_connection_close() {
    // plain sync caller: no runtime of its own
    let s = MockServer::spawn(MockConfig::default()).unwrap();
    let stream = TcpStream::connect(s.addr()).unwrap();
    stream.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
    let mut w = stream.try_clone().unwrap();
    let mut r = BufReader::new(stream);
    let body = chat_body("one").to_string();
    // sequential requests on one connection
    for i in 0..3 {
        w.write_all(raw_req("POST", "/v1/chat/completions", &body, "").as_bytes())
            .unwrap();
        let (st, h, b) = read_resp(&mut r);
        assert_eq!(st, 200, "request {i}");
        assert!(h.iter().all(|(k, _)| k != "connection"));
        let v: Value = serde_json::from_str(&b).unwrap();
        assert_eq!(content_of(&v), "echo: one");
    }
    // pipelined: three requests in one write, including a GET without body
    let two = chat_body("two").to_string();
    let all = [
        raw_req("POST", "/v1/chat/completions", &two, ""),
        raw_req("GET", "/health", "", ""),
        raw_req("POST", "/chat/completions", &two, ""),
    ]
    .concat();
    w.write_all(all.as_bytes()).unwrap();
    for want in ["echo: two", "", "echo: two"] {
        let (st, _, b) = read_resp(&mut r);
        assert_eq!(st, 200);
        let v: Value = serde_json::from_str(&b).unwrap();
        if want.is_empty() {
            assert_eq!(v["status"], "ok");
        } else {
            assert_eq!(content_of(&v), want);
        }
    }
    // Connection: close → answered with connection: close, then EOF
    w.write_all(raw_req("POST", "/v1/chat/completions", &body, "connection: close\r\n").as_bytes())
        .unwrap();
    let (st, h, _) = read_resp(&mut r);
    assert_eq!(st, 200);
    assert!(h.contains(&("connection".into(), "close".into())));
    let mut rest = Vec::new();
    assert_eq!(r.read_to_end(&mut rest).unwrap(), 0);
    assert_eq!(s.request_count(), 6);

    // a malformed request line gets a 400 and a close
    let mut stream = TcpStream::connect(s.addr()).unwrap();
    stream.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
    stream.write_all(b"garbage\r\n\r\n").unwrap();
    let mut r = BufReader::new(stream);
    assert_eq!(read_resp(&mut r).0, 400);
}

#[tokio::test]
async fn rpm_limit_and_recovery() {
    let s = MockServer::spawn(MockConfig {
        rpm: Some(3),
        ..Default::default()
    })
    .unwrap();
    let c = client();
    for _ in 0..3 {
        assert_eq!(post(&c, &s, &chat_body("x")).await.status(), 200);
    }
    let (st, h, v) = post_json(&c, &s, &chat_body("x")).await;
    assert_eq!(st, 429);
    assert_eq!(v["error"]["code"], "rate_limit_exceeded");
    assert_eq!(v["error"]["type"], "requests");
    let ra: f64 = h["retry-after"].to_str().unwrap().parse().unwrap();
    assert!(ra > 55.0 && ra <= 60.0, "{ra}");
    // failure behaviours bypass the limit; 429s don't consume it
    s.push_script([Behaviour::ServerError(500)]);
    assert_eq!(post(&c, &s, &chat_body("x")).await.status(), 500);
    assert_eq!(post(&c, &s, &chat_body("x")).await.status(), 429);
    assert_eq!(s.request_count(), 6);

    // a short window frees the slots
    s.reset_rate_limits();
    s.set_rate_window(Duration::from_millis(400));
    for _ in 0..3 {
        assert_eq!(post(&c, &s, &chat_body("x")).await.status(), 200);
    }
    let r = post(&c, &s, &chat_body("x")).await;
    assert_eq!(r.status(), 429);
    let ra: f64 = r.headers()["retry-after"].to_str().unwrap().parse().unwrap();
    assert!(ra > 0.0 && ra <= 0.4, "{ra}");
    tokio::time::sleep(Duration::from_secs_f64(ra) + Duration::from_millis(20)).await;
    assert_eq!(post(&c, &s, &chat_body("x")).await.status(), 200);
}

#[tokio::test]
async fn tpm_limit() {
    // each request: P = ceil(1/4) + 4 = 5, plus max_tokens 45 → 50 tokens
    let s = MockServer::spawn(MockConfig {
        tpm: Some(120),
        ..Default::default()
    })
    .unwrap();
    let c = client();
    let mut body = chat_body("x");
    body["max_tokens"] = json!(45);
    assert_eq!(post(&c, &s, &body).await.status(), 200);
    assert_eq!(post(&c, &s, &body).await.status(), 200);
    let (st, h, v) = post_json(&c, &s, &body).await;
    assert_eq!(st, 429);
    assert_eq!(v["error"]["type"], "tokens");
    assert!(h.contains_key("retry-after"));
    // a small request still fits: P 5 + C ceil(7/4) = 2 → 7 tokens
    assert_eq!(post(&c, &s, &chat_body("x")).await.status(), 200);
    // one that can never fit: 429 without retry-after
    body["max_tokens"] = json!(1000);
    let r = post(&c, &s, &body).await;
    assert_eq!(r.status(), 429);
    assert!(r.headers().get("retry-after").is_none());
}

#[tokio::test]
async fn rate_limit_headers_decrease() {
    let s = MockServer::spawn(MockConfig {
        rpm: Some(10),
        tpm: Some(10_000),
        rate_limit_headers: true,
        ..Default::default()
    })
    .unwrap();
    let c = client();
    let mut last_tokens = u64::MAX;
    for i in 0..3u64 {
        let r = post(&c, &s, &chat_body("hello there")).await;
        let h = r.headers();
        let get = |k: &str| h[k].to_str().unwrap().to_string();
        assert_eq!(get("x-ratelimit-limit-requests"), "10");
        assert_eq!(get("x-ratelimit-remaining-requests"), (9 - i).to_string());
        assert_eq!(get("x-ratelimit-limit-tokens"), "10000");
        let tokens: u64 = get("x-ratelimit-remaining-tokens").parse().unwrap();
        assert!(tokens < last_tokens);
        last_tokens = tokens;
        for k in ["x-ratelimit-reset-requests", "x-ratelimit-reset-tokens"] {
            let v = get(k);
            assert!(
                v.ends_with('s') && v.starts_with(|c: char| c.is_ascii_digit()),
                "{k}: {v}"
            );
        }
    }
    assert_eq!(last_tokens, 10_000 - 3 * (3 + 4 + 5)); // P = ceil(11/4)+4 = 7, C = ceil(17/4) = 5
                                                       // also on error responses and other endpoints
    s.push_script([Behaviour::ServerError(503)]);
    let r = post(&c, &s, &chat_body("x")).await;
    assert_eq!(r.headers()["x-ratelimit-remaining-requests"], "7");
    let r = c.get(format!("http://{}/health", s.addr())).send().await.unwrap();
    assert!(r.headers().contains_key("x-ratelimit-limit-tokens"));
    // a Status behaviour's own x-ratelimit headers replace the generated ones
    s.push_script([Behaviour::Status {
        code: 200,
        body: "{}".into(),
        headers: vec![("x-ratelimit-remaining-requests".into(), "0".into())],
    }]);
    let r = post(&c, &s, &chat_body("x")).await;
    let all: Vec<_> = r.headers().get_all("x-ratelimit-remaining-requests").iter().collect();
    assert_eq!(all, ["0"]);
    assert_eq!(r.headers()["x-ratelimit-limit-requests"], "10");
}

#[test]
fn spawn_on_a_given_port() {
    let port = MockServer::spawn(MockConfig::default()).unwrap().addr().port();
    let s = MockServer::spawn_on(MockConfig::default(), port).unwrap();
    assert_eq!(s.addr().port(), port);
    assert_eq!(s.base_url(), format!("http://127.0.0.1:{port}/v1"));
    // the port is taken now
    assert!(MockServer::spawn_on(MockConfig::default(), port).is_err());
}

#[tokio::test]
async fn latency_fixed_and_uniform() {
    let s = MockServer::spawn(MockConfig {
        latency: Latency::Fixed(Duration::from_millis(150)),
        ..Default::default()
    })
    .unwrap();
    let c = client();
    let mut delayed = Duration::MAX;
    for _ in 0..2 {
        let t0 = Instant::now();
        assert_eq!(post(&c, &s, &chat_body("x")).await.status(), 200);
        assert!(t0.elapsed() >= Duration::from_millis(150));
        delayed = delayed.min(t0.elapsed());
    }
    // failure behaviours don't get the latency: faster than a delayed reply of the same
    // server (a comparison in one run, not a wall-clock bound).
    s.push_script([Behaviour::ServerError(500)]);
    let t0 = Instant::now();
    assert_eq!(post(&c, &s, &chat_body("x")).await.status(), 500);
    assert!(t0.elapsed() < delayed, "{:?} vs {delayed:?}", t0.elapsed());

    let (min, max) = (Duration::from_millis(20), Duration::from_millis(60));
    let s = MockServer::spawn(MockConfig {
        latency: Latency::Uniform { min, max },
        seed: 7,
        ..Default::default()
    })
    .unwrap();
    let draws: Vec<Duration> = (0..20).map(|_| s.shared.sample_latency()).collect();
    assert!(draws.iter().all(|d| *d >= min && *d <= max));
    assert!(draws.iter().any(|d| *d != draws[0]));
    let s2 = MockServer::spawn(MockConfig {
        latency: Latency::Uniform { min, max },
        seed: 7,
        ..Default::default()
    })
    .unwrap();
    let again: Vec<Duration> = (0..20).map(|_| s2.shared.sample_latency()).collect();
    assert_eq!(draws, again, "seeded");
    let t0 = Instant::now();
    assert_eq!(post(&c, &s, &chat_body("x")).await.status(), 200);
    assert!(t0.elapsed() >= min);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn many_concurrent_requests() {
    let s = MockServer::spawn(MockConfig {
        latency: Latency::Fixed(Duration::from_millis(100)),
        ..Default::default()
    })
    .unwrap();
    let c = client();
    let url = format!("{}/chat/completions", s.base_url());
    // One request alone, to compare with (a ratio, not a wall-clock bound).
    let t1 = Instant::now();
    assert_eq!(post(&c, &s, &chat_body("one")).await.status(), 200);
    let one = t1.elapsed();
    s.reset_stats();
    let t0 = Instant::now();
    let futs = (0..1000).map(|i| {
        let c = c.clone();
        let url = url.clone();
        async move {
            let r = c.post(url).json(&chat_body(&i.to_string())).send().await.unwrap();
            assert_eq!(r.status(), 200);
            let v: Value = r.json().await.unwrap();
            assert_eq!(content_of(&v), format!("echo: {i}"));
        }
    });
    futures::future::join_all(futs).await;
    let took = t0.elapsed();
    assert_eq!(s.request_count(), 1000);
    assert!(s.max_concurrent() >= 400, "max_concurrent {}", s.max_concurrent());
    // Served concurrently: 1000 requests take a few times one request, not 1000 times.
    assert!(took < one * 50, "{took:?} for 1000 vs {one:?} for one");
    s.reset_stats();
    assert_eq!(s.max_concurrent(), 0);
}

#[test]
fn duration_formats() {
    let ms = Duration::from_millis;
    assert_eq!(format_openai_duration(ms(20)), "20ms");
    assert_eq!(format_openai_duration(ms(0)), "0ms");
    assert_eq!(format_openai_duration(ms(1000)), "1s");
    assert_eq!(format_openai_duration(ms(1500)), "1.5s");
    assert_eq!(format_openai_duration(ms(360_000)), "6m0s");
    assert_eq!(format_openai_duration(ms(90_500)), "1m30.5s");
    assert_eq!(format_retry_after(ms(250)), "0.25");
    assert_eq!(format_retry_after(ms(2000)), "2");
    assert_eq!(format_retry_after(ms(59_873)), "59.873");
    assert_eq!(format_retry_after(ms(1)), "0.001");
}

#[test]
fn responders_and_text() {
    let body = json!({"model": "m", "messages": [
        {"role": "user", "content": "first"},
        {"role": "assistant", "content": "a"},
        {"role": "user", "content": [{"type": "text", "text": "l1"}, {"type": "image_url", "image_url": {"url": "x"}}, {"type": "text", "text": "l2"}]}
    ]});
    assert_eq!(Responder::echo().respond(&body), "echo: l1\nl2");
    assert_eq!(Responder::fixed("F").respond(&body), "F");
    let f = Responder::from_fn(|b| b["model"].as_str().unwrap().to_uppercase());
    assert_eq!(f.respond(&body), "M");
    assert_eq!(Responder::echo().respond(&json!({})), "echo: ");
    // P = ceil((5 + 1 + 4) / 4) + 85 + 12 = 100
    assert_eq!(estimate_prompt_tokens(&body), 100);
    assert_eq!(estimate_completion_tokens("12345"), 2);
    assert_eq!(estimate_completion_tokens(""), 0);
}
