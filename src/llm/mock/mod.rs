//! A loopback OpenAI-compatible chat-completions server for tests, benches and dry runs.
//!
//! [`MockServer::spawn`] binds `127.0.0.1:0` and serves real HTTP/1.1 (keep-alive,
//! pipelining, `Connection: close`, one tokio task per connection) on its own multi-thread
//! tokio runtime in a background thread, so it works under actix, tokio or plain sync code.
//! The HTTP layer is hand-written on [`tokio::net::TcpListener`] to keep byte-level control
//! over the failure modes: hung requests, dropped connections, truncated bodies, invalid JSON.
//!
//! # Endpoints
//!
//! - `POST /v1/chat/completions` (and `/chat/completions`): the chat API, see [`Behaviour`].
//! - `GET /v1/models` (and `/models`): `{"object":"list","data":[{"id":..,"object":"model"}]}`.
//! - `GET /health`: `{"status":"ok"}`. Anything else: 404 with an OpenAI error body.
//!
//! # What a chat request gets
//!
//! Every chat request is recorded ([`MockServer::requests`]) and takes one [`Behaviour`]: the
//! next one of the script ([`MockServer::push_script`]) if any, else the default
//! ([`MockServer::set_default`], initially [`Behaviour::Ok`]). `Delay` wrappers are slept
//! first. A *success* behaviour (`Ok`, `Content`, `WrongUsage`) then goes through the checks
//! a real server makes, in this order: a body that is not JSON or lacks `model`/`messages` →
//! 400; a model outside [`MockConfig::known_models`] → 404; over the server-side
//! `rpm`/`tpm` limits → 429 with `retry-after`; a random [`MockConfig::rate_limit_fraction`]
//! of them → 429 (with [`MockConfig::rate_limit_retry_after`], or without the header); then
//! [`MockConfig::latency`] is slept and the reply sent. Failure behaviours are carried out as they are, without those checks (and
//! without consuming rate-limit budget).
//!
//! The server never logs request headers (the `authorization` value only ends up in
//! [`RecordedRequest::headers`]).

mod server;
#[cfg(test)]
mod tests;

use std::collections::VecDeque;
use std::fmt;
use std::net::SocketAddr;
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use rand::rngs::StdRng;
use rand::SeedableRng;
use serde_json::Value;

/// Length of the server-side rate-limit window unless changed by
/// [`MockServer::set_rate_window`].
pub const RATE_WINDOW: Duration = Duration::from_secs(60);

/// The request limit reported in `x-ratelimit-*-requests` headers when `rpm` is `None`
/// (reported only, never enforced).
pub const NOMINAL_RPM: u32 = 10_000;
/// The token limit reported in `x-ratelimit-*-tokens` headers when `tpm` is `None`
/// (reported only, never enforced).
pub const NOMINAL_TPM: u64 = 10_000_000;

/// What the server does with one chat request.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Behaviour {
    /// 200 with a reply from the [`Responder`].
    Ok,
    /// 200 with this assistant content.
    Content(String),
    /// 200, responder content, these usage numbers.
    WrongUsage {
        prompt_tokens: u64,
        completion_tokens: u64,
        cached_tokens: u64,
    },
    /// Any status with this raw body. `headers` are added to the response; a `content-type`
    /// or `content-length` among them replaces the server's own.
    Status {
        code: u16,
        body: String,
        headers: Vec<(String, String)>,
    },
    /// 429 `rate_limit_exceeded` (type `requests`), with `retry-after: <value>` verbatim if Some.
    RateLimited { retry_after: Option<String> },
    /// 429 `insufficient_quota`.
    InsufficientQuota,
    /// 401 `invalid_api_key`.
    Unauthorized,
    /// 403 `unsupported_country_region_territory`-style permission error.
    Forbidden,
    /// 404 `model_not_found`.
    UnknownModel,
    /// 400 `invalid_request_error`.
    BadRequest,
    /// This status (500/502/503/...) with an OpenAI `server_error` body.
    ServerError(u16),
    /// Read the request, never answer, until the client closes or the server shuts down.
    Hang,
    /// Read the request, close the connection without a response.
    Drop,
    /// 200 headers with the `Content-Length` of the full reply, half the body, then close.
    Truncated,
    /// 200, `application/json`, body `{"choices": [` (invalid JSON).
    MalformedJson,
    /// Wait, then behave.
    Delay(Duration, Box<Behaviour>),
}

impl Behaviour {
    /// `Delay(d, Box::new(b))`.
    pub fn delayed(d: Duration, b: Behaviour) -> Behaviour {
        Behaviour::Delay(d, Box::new(b))
    }
}

/// Latency applied before every success reply (`Ok`, `Content`, `WrongUsage`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Latency {
    #[default]
    None,
    Fixed(Duration),
    /// Uniform in `[min, max]`, drawn from an rng seeded with [`MockConfig::seed`].
    Uniform {
        min: Duration,
        max: Duration,
    },
}

/// Produces the assistant content of a success reply from the request body.
#[derive(Clone)]
pub struct Responder(Arc<dyn Fn(&Value) -> String + Send + Sync>);

impl Responder {
    /// Content = `"echo: "` + the text of the last user message (text parts joined by `\n`).
    pub fn echo() -> Responder {
        Responder::from_fn(|body| format!("echo: {}", last_user_text(body)))
    }

    /// Always this content.
    pub fn fixed(s: impl Into<String>) -> Responder {
        let s: String = s.into();
        Responder::from_fn(move |_| s.clone())
    }

    /// Any function of the request body.
    pub fn from_fn(f: impl Fn(&Value) -> String + Send + Sync + 'static) -> Responder {
        Responder(Arc::new(f))
    }

    /// Apply the responder to a request body.
    pub fn respond(&self, body: &Value) -> String {
        (self.0)(body)
    }
}

impl Default for Responder {
    fn default() -> Self {
        Responder::echo()
    }
}

impl fmt::Debug for Responder {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("Responder(..)")
    }
}

/// How the server is set up. `Default`: no latency, no limits, headers off, echo responder.
#[derive(Debug, Clone, Default)]
pub struct MockConfig {
    pub latency: Latency,
    /// Requests per sliding window (60 s); over it → 429 with `retry-after`.
    pub rpm: Option<u32>,
    /// Tokens (P + `max_tokens`, or P + C without `max_tokens`) per sliding window.
    pub tpm: Option<u64>,
    /// Send the six `x-ratelimit-*` headers on every response.
    pub rate_limit_headers: bool,
    /// If Some, a request for another model gets 404 `model_not_found`; also what
    /// `GET /v1/models` lists.
    pub known_models: Option<Vec<String>>,
    pub responder: Responder,
    /// Seeds the latency rng (and the draws of `rate_limit_fraction`).
    pub seed: u64,
    /// Answer this fraction (0..=1) of success requests 429 `rate_limit_exceeded`, drawn at
    /// random: a provider that is busy for reasons of its own.
    pub rate_limit_fraction: f64,
    /// The `retry-after` value of those 429s, verbatim; `None`: no `retry-after` header.
    pub rate_limit_retry_after: Option<String>,
}

/// One chat request as received.
#[derive(Debug, Clone)]
pub struct RecordedRequest {
    pub at: Instant,
    /// The request target as sent (`/v1/chat/completions`, query string included if any).
    pub path: String,
    /// Header names lower-cased, in the order received.
    pub headers: Vec<(String, String)>,
    /// The body parsed as JSON; `Null` if it is not JSON.
    pub body: Value,
}

impl RecordedRequest {
    /// The first value of header `name` (case-insensitive).
    pub fn header(&self, name: &str) -> Option<&str> {
        let name = name.to_ascii_lowercase();
        self.headers.iter().find(|(k, _)| *k == name).map(|(_, v)| v.as_str())
    }
}

/// A running mock server. Dropping it (or [`MockServer::shutdown`]) stops accepting, closes
/// every connection and joins the background thread.
pub struct MockServer {
    addr: SocketAddr,
    shared: Arc<Shared>,
    stop: Option<tokio::sync::watch::Sender<bool>>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl fmt::Debug for MockServer {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("MockServer")
            .field("addr", &self.addr)
            .finish_non_exhaustive()
    }
}

impl MockServer {
    /// Bind `127.0.0.1:0` and serve on a dedicated multi-thread tokio runtime in a background
    /// thread (independent of the caller's runtime).
    pub fn spawn(config: MockConfig) -> std::io::Result<MockServer> {
        MockServer::spawn_on(config, 0)
    }

    /// Like [`MockServer::spawn`], on `127.0.0.1:port` (0: any free port).
    pub fn spawn_on(config: MockConfig, port: u16) -> std::io::Result<MockServer> {
        let shared = Arc::new(Shared::new(config));
        let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
        let (ready_tx, ready_rx) = std::sync::mpsc::channel::<std::io::Result<SocketAddr>>();
        let thread_shared = shared.clone();
        let thread = std::thread::Builder::new()
            .name("llm-mock".into())
            .spawn(move || server::run(thread_shared, port, stop_rx, ready_tx))?;
        let addr = match ready_rx.recv() {
            Ok(Ok(addr)) => addr,
            Ok(Err(e)) => {
                let _ = thread.join();
                return Err(e);
            }
            Err(_) => {
                let _ = thread.join();
                return Err(std::io::Error::other("mock server thread exited before binding"));
            }
        };
        Ok(MockServer {
            addr,
            shared,
            stop: Some(stop_tx),
            thread: Some(thread),
        })
    }

    pub fn addr(&self) -> SocketAddr {
        self.addr
    }

    /// `http://127.0.0.1:PORT/v1`
    pub fn base_url(&self) -> String {
        format!("http://{}/v1", self.addr)
    }

    /// Append behaviours to the script, consumed FIFO, one per chat request, before the default.
    pub fn push_script(&self, b: impl IntoIterator<Item = Behaviour>) {
        self.shared.state().script.extend(b);
    }

    /// Drop whatever is left of the script.
    pub fn clear_script(&self) {
        self.shared.state().script.clear();
    }

    /// How many scripted behaviours are not consumed yet.
    pub fn script_len(&self) -> usize {
        self.shared.state().script.len()
    }

    /// The behaviour of chat requests once the script is exhausted (initially `Ok`).
    pub fn set_default(&self, b: Behaviour) {
        self.shared.state().default = b;
    }

    /// Every chat request received (since the last [`MockServer::reset_stats`]), in arrival order.
    pub fn requests(&self) -> Vec<RecordedRequest> {
        self.shared.state().requests.clone()
    }

    /// Number of chat requests received (since the last [`MockServer::reset_stats`]).
    pub fn request_count(&self) -> usize {
        self.shared.state().requests.len()
    }

    /// Peak number of chat requests being handled at once (from the end of reading the
    /// request to the end of writing the answer; a `Hang` counts until the client goes).
    pub fn max_concurrent(&self) -> usize {
        self.shared.max_in_flight.load(Ordering::SeqCst)
    }

    /// Chat requests being handled right now.
    pub fn in_flight(&self) -> usize {
        self.shared.in_flight.load(Ordering::SeqCst)
    }

    /// Forget recorded requests and reset the peak concurrency to the current one. The
    /// rate-limit window is kept (see [`MockServer::reset_rate_limits`]).
    pub fn reset_stats(&self) {
        let mut st = self.shared.state();
        st.requests.clear();
        let now = self.shared.in_flight.load(Ordering::SeqCst);
        self.shared.max_in_flight.store(now, Ordering::SeqCst);
    }

    /// Empty the rate-limit window (as if no request had been made).
    pub fn reset_rate_limits(&self) {
        let mut st = self.shared.state();
        st.window.clear();
        st.window_tokens = 0;
    }

    /// Change the server-side limits at run time.
    pub fn set_rate_limits(&self, rpm: Option<u32>, tpm: Option<u64>) {
        let mut st = self.shared.state();
        st.rpm = rpm;
        st.tpm = tpm;
    }

    /// Change the random 429s at run time: `fraction` of success requests answered 429, with
    /// `retry-after: <retry_after>` or without the header.
    pub fn set_rate_limit_fraction(&self, fraction: f64, retry_after: Option<String>) {
        let mut st = self.shared.state();
        st.rate_limit_fraction = fraction;
        st.rate_limit_retry_after = retry_after;
    }

    /// How many chat requests the random 429s answered (since the start).
    pub fn random_429s(&self) -> u64 {
        self.shared.random_429s.load(Ordering::SeqCst)
    }

    /// Change the length of the sliding rate-limit window (default 60 s), e.g. to test
    /// recovery without waiting a minute.
    pub fn set_rate_window(&self, window: Duration) {
        self.shared.state().rate_window = window;
    }

    /// Stop accepting, close all connections, join the server thread.
    pub fn shutdown(self) {
        drop(self)
    }
}

impl Drop for MockServer {
    fn drop(&mut self) {
        if let Some(stop) = self.stop.take() {
            let _ = stop.send(true);
        }
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

// ---------------------------------------------------------------------------------------
// Shared state

pub(crate) struct Shared {
    latency: Latency,
    rate_limit_headers: bool,
    known_models: Option<Vec<String>>,
    responder: Responder,
    state: Mutex<State>,
    in_flight: AtomicUsize,
    max_in_flight: AtomicUsize,
    next_id: AtomicU64,
    random_429s: AtomicU64,
}

pub(crate) struct State {
    script: VecDeque<Behaviour>,
    default: Behaviour,
    requests: Vec<RecordedRequest>,
    rpm: Option<u32>,
    tpm: Option<u64>,
    rate_window: Duration,
    /// (admitted at, tokens) of the requests admitted within the window, oldest first.
    window: VecDeque<(Instant, u64)>,
    window_tokens: u64,
    rng: StdRng,
    rate_limit_fraction: f64,
    rate_limit_retry_after: Option<String>,
}

/// Why a request was refused by the server-side limits.
pub(crate) struct LimitHit {
    pub tokens: bool,
    pub limit: u64,
    pub used: u64,
    pub requested: u64,
    pub retry_after: Option<Duration>,
}

/// A snapshot of the window for the `x-ratelimit-*` headers.
pub(crate) struct LimitSnapshot {
    pub limit_requests: u64,
    pub remaining_requests: u64,
    pub reset_requests: Duration,
    pub limit_tokens: u64,
    pub remaining_tokens: u64,
    pub reset_tokens: Duration,
}

impl Shared {
    fn new(c: MockConfig) -> Shared {
        Shared {
            latency: c.latency,
            rate_limit_headers: c.rate_limit_headers,
            known_models: c.known_models,
            responder: c.responder,
            state: Mutex::new(State {
                script: VecDeque::new(),
                default: Behaviour::Ok,
                requests: Vec::new(),
                rpm: c.rpm,
                tpm: c.tpm,
                rate_window: RATE_WINDOW,
                window: VecDeque::new(),
                window_tokens: 0,
                rng: StdRng::seed_from_u64(c.seed),
                rate_limit_fraction: c.rate_limit_fraction,
                rate_limit_retry_after: c.rate_limit_retry_after,
            }),
            in_flight: AtomicUsize::new(0),
            max_in_flight: AtomicUsize::new(0),
            next_id: AtomicU64::new(1),
            random_429s: AtomicU64::new(0),
        }
    }

    /// Whether this request draws a random 429, and its `retry-after` if so.
    pub(crate) fn draw_random_429(&self) -> Option<Option<String>> {
        use rand::Rng;
        let mut st = self.state();
        let f = st.rate_limit_fraction;
        if f <= 0.0 || st.rng.gen::<f64>() >= f {
            return None;
        }
        self.random_429s.fetch_add(1, Ordering::SeqCst);
        Some(st.rate_limit_retry_after.clone())
    }

    pub(crate) fn state(&self) -> MutexGuard<'_, State> {
        // A panic while holding the lock leaves the state usable: recover it.
        self.state.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Record a chat request and take its behaviour.
    pub(crate) fn take_behaviour(&self, rec: RecordedRequest) -> Behaviour {
        let mut st = self.state();
        st.requests.push(rec);
        match st.script.pop_front() {
            Some(b) => b,
            None => st.default.clone(),
        }
    }

    pub(crate) fn sample_latency(&self) -> Duration {
        use rand::Rng;
        match self.latency {
            Latency::None => Duration::ZERO,
            Latency::Fixed(d) => d,
            Latency::Uniform { min, max } => {
                if max <= min {
                    min
                } else {
                    let mut st = self.state();
                    let ns = st.rng.gen_range(min.as_nanos() as u64..=max.as_nanos() as u64);
                    Duration::from_nanos(ns)
                }
            }
        }
    }

    /// Admit a request costing `tokens` into the window, or say why not.
    pub(crate) fn admit(&self, tokens: u64, now: Instant) -> Result<(), LimitHit> {
        let mut st = self.state();
        st.prune(now);
        let window = st.rate_window;
        if let Some(rpm) = st.rpm {
            let used = st.window.len();
            if used >= rpm as usize {
                let retry_after =
                    (rpm > 0).then(|| (st.window[used - rpm as usize].0 + window).saturating_duration_since(now));
                return Err(LimitHit {
                    tokens: false,
                    limit: rpm as u64,
                    used: used as u64,
                    requested: 1,
                    retry_after: retry_after.map(|d| d.max(Duration::from_millis(1))),
                });
            }
        }
        if let Some(tpm) = st.tpm {
            let used = st.window_tokens;
            if used + tokens > tpm {
                let retry_after = if tokens > tpm {
                    None // can never fit
                } else {
                    let mut freed = 0;
                    let mut at = None;
                    for &(t, n) in &st.window {
                        freed += n;
                        if used - freed + tokens <= tpm {
                            at = Some((t + window).saturating_duration_since(now));
                            break;
                        }
                    }
                    at.map(|d| d.max(Duration::from_millis(1)))
                };
                return Err(LimitHit {
                    tokens: true,
                    limit: tpm,
                    used,
                    requested: tokens,
                    retry_after,
                });
            }
        }
        st.window.push_back((now, tokens));
        st.window_tokens += tokens;
        Ok(())
    }

    pub(crate) fn limit_snapshot(&self, now: Instant) -> LimitSnapshot {
        let mut st = self.state();
        st.prune(now);
        let window = st.rate_window;
        let limit_requests = st.rpm.map(u64::from).unwrap_or(NOMINAL_RPM as u64);
        let limit_tokens = st.tpm.unwrap_or(NOMINAL_TPM);
        let reset = st
            .window
            .front()
            .map(|&(t, _)| (t + window).saturating_duration_since(now))
            .unwrap_or(Duration::ZERO);
        LimitSnapshot {
            limit_requests,
            remaining_requests: limit_requests.saturating_sub(st.window.len() as u64),
            reset_requests: reset,
            limit_tokens,
            remaining_tokens: limit_tokens.saturating_sub(st.window_tokens),
            reset_tokens: reset,
        }
    }
}

impl State {
    fn prune(&mut self, now: Instant) {
        while let Some(&(t, n)) = self.window.front() {
            if now.saturating_duration_since(t) >= self.rate_window {
                self.window.pop_front();
                self.window_tokens -= n;
            } else {
                break;
            }
        }
    }
}

/// Counts a chat request as in flight while alive.
pub(crate) struct InFlight<'a>(&'a Shared);

impl<'a> InFlight<'a> {
    pub(crate) fn enter(s: &'a Shared) -> InFlight<'a> {
        let n = s.in_flight.fetch_add(1, Ordering::SeqCst) + 1;
        s.max_in_flight.fetch_max(n, Ordering::SeqCst);
        InFlight(s)
    }
}

impl Drop for InFlight<'_> {
    fn drop(&mut self) {
        self.0.in_flight.fetch_sub(1, Ordering::SeqCst);
    }
}

// ---------------------------------------------------------------------------------------
// Helpers shared with the gateway's tests

/// The text of the last `user` message: a string content, or its text parts joined by `\n`.
pub fn last_user_text(body: &Value) -> String {
    let Some(msgs) = body.get("messages").and_then(Value::as_array) else {
        return String::new();
    };
    msgs.iter()
        .rev()
        .find(|m| m.get("role").and_then(Value::as_str) == Some("user"))
        .map(|m| match m.get("content") {
            Some(Value::String(s)) => s.clone(),
            Some(Value::Array(parts)) => parts
                .iter()
                .filter_map(|p| p.get("text").and_then(Value::as_str))
                .collect::<Vec<_>>()
                .join("\n"),
            _ => String::new(),
        })
        .unwrap_or_default()
}

/// The mock's prompt-token estimate: ceil(characters of all text parts / 4) + 85 per image
/// part + 4 per message.
pub fn estimate_prompt_tokens(body: &Value) -> u64 {
    let Some(msgs) = body.get("messages").and_then(Value::as_array) else {
        return 0;
    };
    let mut chars = 0u64;
    let mut images = 0u64;
    for m in msgs {
        match m.get("content") {
            Some(Value::String(s)) => chars += s.chars().count() as u64,
            Some(Value::Array(parts)) => {
                for p in parts {
                    match p.get("type").and_then(Value::as_str) {
                        Some("image_url") => images += 1,
                        _ => {
                            if let Some(t) = p.get("text").and_then(Value::as_str) {
                                chars += t.chars().count() as u64;
                            }
                        }
                    }
                }
            }
            _ => {}
        }
    }
    chars.div_ceil(4) + 85 * images + 4 * msgs.len() as u64
}

/// The mock's completion-token estimate: ceil(characters / 4).
pub fn estimate_completion_tokens(content: &str) -> u64 {
    (content.chars().count() as u64).div_ceil(4)
}

/// A duration in OpenAI's `x-ratelimit-reset-*` format: `"20ms"`, `"1s"`, `"1.5s"`,
/// `"6m0s"`, `"1m30.5s"` (millisecond precision).
pub fn format_openai_duration(d: Duration) -> String {
    let ms = d.as_millis();
    if ms < 1000 {
        return format!("{ms}ms");
    }
    let m = ms / 60_000;
    let s = fmt_secs((ms % 60_000) as u64);
    if m > 0 {
        format!("{m}m{s}s")
    } else {
        format!("{s}s")
    }
}

/// A duration as fractional seconds for `retry-after`: `"0.25"`, `"2"`, `"59.873"`.
pub fn format_retry_after(d: Duration) -> String {
    fmt_secs(d.as_millis() as u64)
}

fn fmt_secs(ms: u64) -> String {
    let (s, frac) = (ms / 1000, ms % 1000);
    if frac == 0 {
        s.to_string()
    } else {
        let f = format!("{frac:03}");
        format!("{s}.{}", f.trim_end_matches('0'))
    }
}
