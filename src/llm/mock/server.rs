//! The HTTP/1.1 layer and the chat endpoint of the mock server.

use std::net::SocketAddr;
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use serde_json::{json, Value};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::{TcpSocket, TcpStream};
use tokio::sync::watch;

use super::{
    estimate_completion_tokens, estimate_prompt_tokens, format_openai_duration, format_retry_after, Behaviour,
    InFlight, LimitHit, Shared,
};

/// Largest request head (request line + headers) accepted.
const MAX_HEAD: usize = 64 * 1024;
/// Largest request body accepted (images travel base64-encoded in the body).
const MAX_BODY: usize = 256 * 1024 * 1024;
/// Listen backlog: enough for thousands of simultaneous connects.
const BACKLOG: u32 = 4096;

/// The server thread: own runtime, bind, report the address, accept until told to stop, then
/// drop the runtime (which drops every connection task and so closes every socket).
pub(super) fn run(
    shared: Arc<Shared>,
    port: u16,
    mut stop: watch::Receiver<bool>,
    ready: std::sync::mpsc::Sender<std::io::Result<SocketAddr>>,
) {
    let workers = std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(2)
        .clamp(2, 4);
    let rt = match tokio::runtime::Builder::new_multi_thread()
        .worker_threads(workers)
        .thread_name("llm-mock-worker")
        .enable_io()
        .enable_time()
        .build()
    {
        Ok(rt) => rt,
        Err(e) => {
            let _ = ready.send(Err(e));
            return;
        }
    };
    rt.block_on(async move {
        let listener = match bind(port) {
            Ok(l) => l,
            Err(e) => {
                let _ = ready.send(Err(e));
                return;
            }
        };
        match listener.local_addr() {
            Ok(a) => {
                let _ = ready.send(Ok(a));
            }
            Err(e) => {
                let _ = ready.send(Err(e));
                return;
            }
        }
        loop {
            tokio::select! {
                r = stop.changed() => {
                    if r.is_err() || *stop.borrow() {
                        break;
                    }
                }
                r = listener.accept() => match r {
                    Ok((stream, _)) => {
                        let _ = stream.set_nodelay(true);
                        tokio::spawn(serve_conn(shared.clone(), stream));
                    }
                    Err(e) => {
                        // e.g. out of file descriptors: back off instead of spinning
                        tracing::debug!(error = %e, "llm mock: accept failed");
                        tokio::time::sleep(Duration::from_millis(10)).await;
                    }
                },
            }
        }
    });
    drop(rt);
}

fn bind(port: u16) -> std::io::Result<tokio::net::TcpListener> {
    let sock = TcpSocket::new_v4()?;
    sock.set_reuseaddr(true)?;
    sock.bind(SocketAddr::from(([127, 0, 0, 1], port)))?;
    sock.listen(BACKLOG)
}

// ---------------------------------------------------------------------------------------
// HTTP/1.1

pub(super) struct HttpRequest {
    pub method: String,
    pub target: String,
    pub http10: bool,
    /// Lower-case names.
    pub headers: Vec<(String, String)>,
    pub body: Vec<u8>,
}

impl HttpRequest {
    fn header(&self, name: &str) -> Option<&str> {
        self.headers.iter().find(|(k, _)| k == name).map(|(_, v)| v.as_str())
    }

    fn has_token(&self, name: &str, token: &str) -> bool {
        self.headers
            .iter()
            .filter(|(k, _)| k == name)
            .flat_map(|(_, v)| v.split(','))
            .any(|t| t.trim().eq_ignore_ascii_case(token))
    }

    fn keep_alive(&self) -> bool {
        if self.has_token("connection", "close") {
            false
        } else if self.http10 {
            self.has_token("connection", "keep-alive")
        } else {
            true
        }
    }

    fn path(&self) -> &str {
        self.target.split('?').next().unwrap_or("")
    }
}

enum ReadError {
    /// The connection broke (or closed mid-request): just drop it.
    Io,
    /// A malformed request: answer with this status and close.
    Bad(u16, &'static str),
}

impl From<std::io::Error> for ReadError {
    fn from(_: std::io::Error) -> Self {
        ReadError::Io
    }
}

async fn read_more(stream: &mut TcpStream, buf: &mut Vec<u8>) -> std::io::Result<usize> {
    buf.reserve(16 * 1024);
    stream.read_buf(buf).await
}

fn find(hay: &[u8], needle: &[u8]) -> Option<usize> {
    hay.windows(needle.len()).position(|w| w == needle)
}

/// Read one request from `stream`; bytes past its end stay in `buf` for the next one.
/// `Ok(None)`: the client closed the connection between requests.
async fn read_request(stream: &mut TcpStream, buf: &mut Vec<u8>) -> Result<Option<HttpRequest>, ReadError> {
    let mut scanned = 0;
    let head_end = loop {
        // RFC 9112 §2.2: ignore empty lines before a request line
        let blank = buf.iter().take_while(|&&b| b == b'\r' || b == b'\n').count();
        if blank > 0 {
            buf.drain(..blank);
            scanned = 0;
        }
        if let Some(p) = find(&buf[scanned..], b"\r\n\r\n") {
            break scanned + p + 4;
        }
        scanned = buf.len().saturating_sub(3);
        if buf.len() > MAX_HEAD {
            return Err(ReadError::Bad(431, "request header fields too large"));
        }
        if read_more(stream, buf).await? == 0 {
            return if buf.is_empty() { Ok(None) } else { Err(ReadError::Io) };
        }
    };
    let head =
        std::str::from_utf8(&buf[..head_end - 4]).map_err(|_| ReadError::Bad(400, "request head is not UTF-8"))?;
    let mut lines = head.split("\r\n");
    let mut parts = lines.next().unwrap_or("").split(' ');
    let (Some(method), Some(target), Some(version), None) = (parts.next(), parts.next(), parts.next(), parts.next())
    else {
        return Err(ReadError::Bad(400, "malformed request line"));
    };
    let http10 = match version {
        "HTTP/1.1" => false,
        "HTTP/1.0" => true,
        _ => return Err(ReadError::Bad(505, "HTTP version not supported")),
    };
    let mut headers = Vec::new();
    for line in lines {
        let Some((k, v)) = line.split_once(':') else {
            return Err(ReadError::Bad(400, "malformed header line"));
        };
        headers.push((k.trim().to_ascii_lowercase(), v.trim().to_string()));
    }
    let mut req = HttpRequest {
        method: method.to_string(),
        target: target.to_string(),
        http10,
        headers,
        body: Vec::new(),
    };
    if req
        .header("transfer-encoding")
        .is_some_and(|te| !te.eq_ignore_ascii_case("identity"))
    {
        return Err(ReadError::Bad(501, "chunked request bodies are not supported"));
    }
    let len = match req.header("content-length") {
        None => 0,
        Some(v) => v
            .parse::<usize>()
            .map_err(|_| ReadError::Bad(400, "invalid content-length"))?,
    };
    if len > MAX_BODY {
        return Err(ReadError::Bad(413, "request body too large"));
    }
    let total = head_end + len;
    if buf.len() < total && req.has_token("expect", "100-continue") {
        stream.write_all(b"HTTP/1.1 100 Continue\r\n\r\n").await?;
    }
    while buf.len() < total {
        if read_more(stream, buf).await? == 0 {
            return Err(ReadError::Io);
        }
    }
    req.body = buf[head_end..total].to_vec();
    buf.drain(..total);
    Ok(Some(req))
}

pub(super) struct Response {
    pub status: u16,
    pub headers: Vec<(String, String)>,
    pub body: Vec<u8>,
}

impl Response {
    fn json(status: u16, body: &Value) -> Response {
        Response {
            status,
            headers: Vec::new(),
            body: body.to_string().into_bytes(),
        }
    }

    fn with_header(mut self, k: &str, v: impl Into<String>) -> Response {
        self.headers.push((k.to_string(), v.into()));
        self
    }

    fn head(&self, close: bool) -> Vec<u8> {
        let has = |name: &str| self.headers.iter().any(|(k, _)| k.eq_ignore_ascii_case(name));
        let mut h = format!("HTTP/1.1 {} {}\r\n", self.status, reason(self.status));
        if !has("content-type") {
            h.push_str("content-type: application/json\r\n");
        }
        if !has("content-length") {
            h.push_str(&format!("content-length: {}\r\n", self.body.len()));
        }
        for (k, v) in &self.headers {
            h.push_str(&format!("{k}: {v}\r\n"));
        }
        if close {
            h.push_str("connection: close\r\n");
        }
        h.push_str("\r\n");
        h.into_bytes()
    }
}

fn reason(code: u16) -> &'static str {
    match code {
        100 => "Continue",
        200 => "OK",
        201 => "Created",
        204 => "No Content",
        400 => "Bad Request",
        401 => "Unauthorized",
        402 => "Payment Required",
        403 => "Forbidden",
        404 => "Not Found",
        405 => "Method Not Allowed",
        408 => "Request Timeout",
        409 => "Conflict",
        413 => "Payload Too Large",
        422 => "Unprocessable Entity",
        429 => "Too Many Requests",
        431 => "Request Header Fields Too Large",
        500 => "Internal Server Error",
        501 => "Not Implemented",
        502 => "Bad Gateway",
        503 => "Service Unavailable",
        504 => "Gateway Timeout",
        505 => "HTTP Version Not Supported",
        _ => "Unknown",
    }
}

/// What to do with the connection after a request.
pub(super) enum Outcome {
    Reply(Response),
    Hang,
    Drop,
    Truncated(Response),
}

async fn serve_conn(shared: Arc<Shared>, mut stream: TcpStream) {
    let mut buf = Vec::with_capacity(16 * 1024);
    loop {
        let req = match read_request(&mut stream, &mut buf).await {
            Ok(Some(r)) => r,
            Ok(None) | Err(ReadError::Io) => return,
            Err(ReadError::Bad(code, msg)) => {
                let resp = Response::json(code, &error_json(msg, "invalid_request_error", None));
                let _ = stream.write_all(&[resp.head(true), resp.body].concat()).await;
                let _ = stream.shutdown().await;
                return;
            }
        };
        let keep_alive = req.keep_alive();
        let _in_flight = is_chat_path(req.path()).then(|| InFlight::enter(&shared));
        match route(&shared, req).await {
            Outcome::Reply(resp) => {
                let resp = add_limit_headers(&shared, resp);
                let mut out = resp.head(!keep_alive);
                out.extend_from_slice(&resp.body);
                if stream.write_all(&out).await.is_err() {
                    return;
                }
                if !keep_alive {
                    let _ = stream.shutdown().await;
                    return;
                }
            }
            Outcome::Hang => {
                // Never answer; discard whatever comes until the client goes away (or the
                // runtime is dropped at shutdown).
                let mut sink = vec![0u8; 4096];
                while let Ok(n) = stream.read(&mut sink).await {
                    if n == 0 {
                        break;
                    }
                }
                return;
            }
            Outcome::Drop => return,
            Outcome::Truncated(resp) => {
                let resp = add_limit_headers(&shared, resp);
                let mut out = resp.head(true);
                out.extend_from_slice(&resp.body[..resp.body.len() / 2]);
                let _ = stream.write_all(&out).await;
                let _ = stream.flush().await;
                let _ = stream.shutdown().await;
                return;
            }
        }
    }
}

fn add_limit_headers(shared: &Shared, mut resp: Response) -> Response {
    if shared.rate_limit_headers {
        let s = shared.limit_snapshot(Instant::now());
        let generated = [
            ("x-ratelimit-limit-requests".to_string(), s.limit_requests.to_string()),
            (
                "x-ratelimit-remaining-requests".to_string(),
                s.remaining_requests.to_string(),
            ),
            (
                "x-ratelimit-reset-requests".to_string(),
                format_openai_duration(s.reset_requests),
            ),
            ("x-ratelimit-limit-tokens".to_string(), s.limit_tokens.to_string()),
            (
                "x-ratelimit-remaining-tokens".to_string(),
                s.remaining_tokens.to_string(),
            ),
            (
                "x-ratelimit-reset-tokens".to_string(),
                format_openai_duration(s.reset_tokens),
            ),
        ];
        // headers a `Status` behaviour sets itself win over the generated ones
        for (k, v) in generated {
            if !resp.headers.iter().any(|(h, _)| h.eq_ignore_ascii_case(&k)) {
                resp.headers.push((k, v));
            }
        }
    }
    resp
}

fn is_chat_path(path: &str) -> bool {
    matches!(path, "/v1/chat/completions" | "/chat/completions")
}

async fn route(shared: &Shared, req: HttpRequest) -> Outcome {
    let path = req.path().to_string();
    match (req.method.as_str(), path.as_str()) {
        ("POST", p) if is_chat_path(p) => chat(shared, req).await,
        ("GET", "/v1/models" | "/models") => {
            let ids: Vec<String> = shared
                .known_models
                .clone()
                .unwrap_or_else(|| vec!["mock-model".to_string()]);
            let data: Vec<Value> = ids
                .iter()
                .map(|id| json!({"id": id, "object": "model", "created": 0, "owned_by": "mock"}))
                .collect();
            Outcome::Reply(Response::json(200, &json!({"object": "list", "data": data})))
        }
        ("GET", "/health" | "/v1/health") => Outcome::Reply(Response::json(200, &json!({"status": "ok"}))),
        (_, p) if is_chat_path(p) || matches!(p, "/v1/models" | "/models" | "/health" | "/v1/health") => {
            let msg = format!("Method {} not allowed on {p}", req.method);
            Outcome::Reply(Response::json(405, &error_json(&msg, "invalid_request_error", None)))
        }
        (m, p) => {
            let msg = format!("Invalid URL ({m} {p})");
            Outcome::Reply(Response::json(
                404,
                &error_json(&msg, "invalid_request_error", Some("unknown_url")),
            ))
        }
    }
}

fn error_json(message: &str, typ: &str, code: Option<&str>) -> Value {
    json!({"error": {"message": message, "type": typ, "param": null, "code": code}})
}

fn error_reply(status: u16, message: &str, typ: &str, code: &str) -> Outcome {
    Outcome::Reply(Response::json(status, &error_json(message, typ, Some(code))))
}

fn model_of(body: &Value) -> &str {
    body.get("model").and_then(Value::as_str).unwrap_or("unknown")
}

async fn chat(shared: &Shared, req: HttpRequest) -> Outcome {
    let body: Value = serde_json::from_slice(&req.body).unwrap_or(Value::Null);
    let rec = super::RecordedRequest {
        at: Instant::now(),
        path: req.target,
        headers: req.headers,
        body,
    };
    let body = rec.body.clone();
    let mut b = shared.take_behaviour(rec);
    while let Behaviour::Delay(d, inner) = b {
        tokio::time::sleep(d).await;
        b = *inner;
    }
    match b {
        Behaviour::Ok | Behaviour::Content(_) | Behaviour::WrongUsage { .. } => success(shared, &body, b).await,
        Behaviour::Status { code, body, headers } => Outcome::Reply(Response {
            status: code,
            headers,
            body: body.into_bytes(),
        }),
        Behaviour::RateLimited { retry_after } => rate_limited(model_of(&body), retry_after),
        Behaviour::InsufficientQuota => error_reply(
            429,
            "You exceeded your current quota, please check your plan and billing details.",
            "insufficient_quota",
            "insufficient_quota",
        ),
        Behaviour::Unauthorized => error_reply(
            401,
            "Incorrect API key provided. You can find your API key at https://platform.openai.com/account/api-keys.",
            "invalid_request_error",
            "invalid_api_key",
        ),
        Behaviour::Forbidden => error_reply(
            403,
            "Country, region, or territory not supported",
            "request_forbidden",
            "unsupported_country_region_territory",
        ),
        Behaviour::UnknownModel => unknown_model(model_of(&body)),
        Behaviour::BadRequest => error_reply(
            400,
            "Invalid request (mock): the server was told to reject it.",
            "invalid_request_error",
            "invalid_request_error",
        ),
        Behaviour::ServerError(code) => error_reply(
            code,
            "The server had an error while processing your request. Sorry about that!",
            "server_error",
            "server_error",
        ),
        Behaviour::Hang => Outcome::Hang,
        Behaviour::Drop => Outcome::Drop,
        Behaviour::Truncated => {
            let content = if body.is_object() {
                shared.responder.respond(&body)
            } else {
                String::new()
            };
            let p = estimate_prompt_tokens(&body);
            let c = estimate_completion_tokens(&content);
            Outcome::Truncated(Response::json(200, &completion(shared, &body, &content, p, c, 0)))
        }
        Behaviour::MalformedJson => Outcome::Reply(Response {
            status: 200,
            headers: Vec::new(),
            body: b"{\"choices\": [".to_vec(),
        }),
        Behaviour::Delay(..) => unreachable!("Delay unwrapped above"),
    }
}

/// 429 `rate_limit_exceeded`, with `retry-after: <value>` verbatim if Some.
fn rate_limited(model: &str, retry_after: Option<String>) -> Outcome {
    let msg = format!(
        "Rate limit reached for {model} in organization org-mock on requests per min (RPM). Please try again later."
    );
    let mut r = Response::json(429, &error_json(&msg, "requests", Some("rate_limit_exceeded")));
    if let Some(v) = retry_after {
        r = r.with_header("retry-after", v);
    }
    Outcome::Reply(r)
}

fn unknown_model(model: &str) -> Outcome {
    error_reply(
        404,
        &format!("The model `{model}` does not exist or you do not have access to it."),
        "invalid_request_error",
        "model_not_found",
    )
}

/// `Ok` / `Content` / `WrongUsage`: validate, check the model and the limits, sleep the
/// latency, reply.
async fn success(shared: &Shared, body: &Value, b: Behaviour) -> Outcome {
    let model = body.get("model").and_then(Value::as_str);
    let has_messages = body.get("messages").is_some_and(Value::is_array);
    let Some(model) = model.filter(|_| has_messages) else {
        let msg = if body.is_null() {
            "We could not parse the JSON body of your request. (HINT: This likely means you aren't using your HTTP library correctly. The OpenAI API expects a JSON payload.)"
        } else if model.is_none() {
            "you must provide a model parameter"
        } else {
            "'messages' is a required property"
        };
        return error_reply(400, msg, "invalid_request_error", "invalid_request_error");
    };
    if let Some(known) = &shared.known_models {
        if !known.iter().any(|m| m == model) {
            return unknown_model(model);
        }
    }
    let content = match &b {
        Behaviour::Content(s) => s.clone(),
        _ => shared.responder.respond(body),
    };
    let p = estimate_prompt_tokens(body);
    let c = estimate_completion_tokens(&content);
    let max_tokens = body
        .get("max_tokens")
        .or_else(|| body.get("max_completion_tokens"))
        .and_then(Value::as_u64);
    let cost = p + max_tokens.unwrap_or(c);
    if let Err(hit) = shared.admit(cost, Instant::now()) {
        return limit_reply(model, &hit);
    }
    if let Some(retry_after) = shared.draw_random_429() {
        return rate_limited(model, retry_after);
    }
    let latency = shared.sample_latency();
    if !latency.is_zero() {
        tokio::time::sleep(latency).await;
    }
    let (p, c, cached) = match b {
        Behaviour::WrongUsage {
            prompt_tokens,
            completion_tokens,
            cached_tokens,
        } => (prompt_tokens, completion_tokens, cached_tokens),
        _ => (p, c, 0),
    };
    Outcome::Reply(Response::json(200, &completion(shared, body, &content, p, c, cached)))
}

fn limit_reply(model: &str, hit: &LimitHit) -> Outcome {
    let (kind, unit) = if hit.tokens {
        ("tokens", "tokens per min (TPM)")
    } else {
        ("requests", "requests per min (RPM)")
    };
    let msg = match hit.retry_after {
        Some(d) => format!(
            "Rate limit reached for {model} in organization org-mock on {unit}: Limit {}, Used {}, Requested {}. Please try again in {}.",
            hit.limit,
            hit.used,
            hit.requested,
            format_openai_duration(d)
        ),
        None => format!(
            "Request too large for {model} in organization org-mock on {unit}: Limit {}, Requested {}.",
            hit.limit, hit.requested
        ),
    };
    let mut r = Response::json(429, &error_json(&msg, kind, Some("rate_limit_exceeded")));
    if let Some(d) = hit.retry_after {
        r = r.with_header("retry-after", format_retry_after(d));
    }
    Outcome::Reply(r)
}

fn completion(shared: &Shared, body: &Value, content: &str, p: u64, c: u64, cached: u64) -> Value {
    let id = shared.next_id.fetch_add(1, Ordering::Relaxed);
    let created = SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_secs())
        .unwrap_or(0);
    json!({
        "id": format!("chatcmpl-mock-{id}"),
        "object": "chat.completion",
        "created": created,
        "model": model_of(body),
        "choices": [{
            "index": 0,
            "message": {"role": "assistant", "content": content},
            "finish_reason": "stop"
        }],
        "usage": {
            "prompt_tokens": p,
            "completion_tokens": c,
            "total_tokens": p + c,
            "prompt_tokens_details": {"cached_tokens": cached}
        }
    })
}
