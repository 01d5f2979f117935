//! Per-model rate limiting: a requests-per-minute and a tokens-per-minute bucket, served in
//! strict FIFO order, with global pauses (429 `Retry-After`, exhausted headers).
//!
//! [`Limiter`] is what the gateway holds for a model: the in-process [`RateLimiter`] below,
//! or a [`redis::RedisLimiter`] whose buckets live in Redis, so that several processes (the
//! shards of a run, on one machine or many) stay together under the provider's limit.
//!
//! Callers queue a ticket with their token charge; one dispatcher task per model admits the
//! head of the queue as soon as both buckets hold enough, so a large request is never starved
//! by small ones behind it (they wait for it). A charge larger than a bucket's capacity is
//! admitted when the bucket is full (and drives it negative), so it cannot block the queue.
//!
//! Sizing: a bucket holds one second's worth (`limit / 60`) and refills at
//! `limit · 59/60` per minute. Providers enforce limits over short periods as well as per
//! minute, so large bursts are refused; and with these numbers no 60-second window ever sees
//! more than `limit` (burst + refill = limit/60 + 59·limit/60), while the sustained rate is
//! 98.3 % of the limit.

pub mod redis;

use std::collections::VecDeque;
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::Duration;
use tokio::sync::{oneshot, Notify};
// tokio's clock, so that pauses follow a paused test clock as the dispatcher's sleeps do.
use tokio::time::Instant;

#[derive(Debug)]
struct Bucket {
    capacity: f64,
    level: f64,
    per_sec: f64,
    at: Instant,
}

impl Bucket {
    fn new(per_minute: f64, now: Instant) -> Bucket {
        let capacity = (per_minute / 60.0).max(1.0);
        Bucket {
            capacity,
            level: capacity,
            per_sec: per_minute * (59.0 / 60.0) / 60.0,
            at: now,
        }
    }

    fn refill(&mut self, now: Instant) {
        let dt = now.saturating_duration_since(self.at).as_secs_f64();
        self.level = (self.level + dt * self.per_sec).min(self.capacity);
        self.at = now;
    }

    /// Time until `need` is available (zero if it is now).
    fn wait_for(&self, need: f64) -> Duration {
        let need = need.min(self.capacity);
        if self.level >= need {
            Duration::ZERO
        } else {
            Duration::from_secs_f64((need - self.level) / self.per_sec)
        }
    }
}

struct Ticket {
    tokens: u64,
    grant: oneshot::Sender<()>,
}

struct State {
    requests: Option<Bucket>,
    tokens: Option<Bucket>,
    paused_until: Option<Instant>,
    queue: VecDeque<Ticket>,
    closed: bool,
}

/// One model's limiter. Create it inside a tokio runtime (it spawns its dispatcher).
pub struct RateLimiter {
    state: Mutex<State>,
    changed: Notify,
}

impl RateLimiter {
    pub fn new(rpm: Option<u32>, tpm: Option<u64>) -> Arc<RateLimiter> {
        let now = Instant::now();
        let limiter = Arc::new(RateLimiter {
            state: Mutex::new(State {
                requests: rpm.map(|r| Bucket::new(f64::from(r), now)),
                tokens: tpm.map(|t| Bucket::new(t as f64, now)),
                paused_until: None,
                queue: VecDeque::new(),
                closed: false,
            }),
            changed: Notify::new(),
        });
        tokio::spawn(dispatch(limiter.clone()));
        limiter
    }

    fn lock(&self) -> MutexGuard<'_, State> {
        // A poisoned lock only means another thread panicked mid-update of plain numbers.
        self.state.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Wait for admission of a call that will use `tokens` tokens. Returns `false` if the
    /// limiter was closed.
    pub async fn acquire(&self, tokens: u64) -> bool {
        let (tx, rx) = oneshot::channel();
        {
            let mut s = self.lock();
            if s.closed {
                return false;
            }
            // Fast path: nobody is waiting and the buckets allow it now (FIFO is preserved
            // because the queue is empty).
            if s.queue.is_empty() && admit_now(&mut s, tokens, Instant::now()) {
                return true;
            }
            s.queue.push_back(Ticket { tokens, grant: tx });
        }
        self.changed.notify_one();
        rx.await.is_ok()
    }

    /// Correct the token bucket once the real usage is known (`charged` was taken up front).
    pub fn settle(&self, charged: u64, actual: u64) {
        let mut s = self.lock();
        if let Some(b) = s.tokens.as_mut() {
            b.level = (b.level + charged as f64 - actual as f64).min(b.capacity);
        }
        drop(s);
        self.changed.notify_one();
    }

    /// Stop all dispatch until `until` (a 429's `Retry-After`); later pauses extend it.
    pub fn pause_until(&self, until: Instant) {
        let mut s = self.lock();
        if s.paused_until.is_none_or(|p| p < until) {
            s.paused_until = Some(until);
        }
        drop(s);
        self.changed.notify_one();
    }

    /// Adopt the provider's view from `x-ratelimit-*` headers: never more than it says
    /// remains; when nothing remains, pause until its reset.
    pub fn resync(
        &self,
        remaining_requests: Option<u64>,
        reset_requests: Option<Duration>,
        remaining_tokens: Option<u64>,
        reset_tokens: Option<Duration>,
    ) {
        let now = Instant::now();
        let mut pause = None;
        let mut guard = self.lock();
        let s = &mut *guard;
        for (bucket, remaining, reset) in [
            (&mut s.requests, remaining_requests, reset_requests),
            (&mut s.tokens, remaining_tokens, reset_tokens),
        ] {
            let Some(rem) = remaining else { continue };
            if let Some(b) = bucket.as_mut() {
                b.refill(now);
                b.level = b.level.min(rem as f64);
            }
            if rem == 0 {
                if let Some(r) = reset {
                    pause = Some(pause.map_or(now + r, |p: Instant| p.max(now + r)));
                }
            }
        }
        if let Some(p) = pause {
            if s.paused_until.is_none_or(|q| q < p) {
                s.paused_until = Some(p);
            }
        }
        drop(guard);
        self.changed.notify_one();
    }

    /// Current bucket levels (requests, tokens), for tests and reports.
    pub fn levels(&self) -> (Option<f64>, Option<f64>) {
        let now = Instant::now();
        let mut s = self.lock();
        if let Some(b) = s.requests.as_mut() {
            b.refill(now);
        }
        if let Some(b) = s.tokens.as_mut() {
            b.refill(now);
        }
        (s.requests.as_ref().map(|b| b.level), s.tokens.as_ref().map(|b| b.level))
    }

    pub fn queued(&self) -> usize {
        self.lock().queue.len()
    }

    /// Refuse new tickets and drop queued ones (their callers see `false`).
    pub fn close(&self) {
        let mut s = self.lock();
        s.closed = true;
        s.queue.clear();
        drop(s);
        self.changed.notify_one();
    }
}

/// How long until a call of `tokens` fits both buckets (zero: now).
fn time_until(s: &mut State, tokens: u64, now: Instant) -> Duration {
    let mut w = Duration::ZERO;
    if let Some(b) = s.requests.as_mut() {
        b.refill(now);
        w = w.max(b.wait_for(1.0));
    }
    if let Some(b) = s.tokens.as_mut() {
        b.refill(now);
        w = w.max(b.wait_for(tokens as f64));
    }
    w
}

fn consume(s: &mut State, tokens: u64) {
    if let Some(b) = s.requests.as_mut() {
        b.level -= 1.0;
    }
    if let Some(b) = s.tokens.as_mut() {
        b.level -= tokens as f64;
    }
}

/// Admit a call immediately if not paused and both buckets allow it.
fn admit_now(s: &mut State, tokens: u64, now: Instant) -> bool {
    if s.paused_until.is_some_and(|p| p > now) {
        return false;
    }
    if time_until(s, tokens, now) > Duration::ZERO {
        return false;
    }
    consume(s, tokens);
    true
}

/// The dispatcher: admits the queue head when the buckets allow, sleeps otherwise.
/// It holds the limiter until [`RateLimiter::close`] is called (the gateway closes its
/// limiters when it is dropped).
async fn dispatch(l: Arc<RateLimiter>) {
    loop {
        let wait = {
            let now = Instant::now();
            let mut s = l.lock();
            if s.closed {
                return;
            }
            let mut wait: Option<Duration> = None;
            loop {
                if let Some(p) = s.paused_until {
                    if p > now {
                        wait = Some(p - now);
                        break;
                    }
                    s.paused_until = None;
                }
                let Some(head) = s.queue.front() else { break };
                if head.grant.is_closed() {
                    // The caller gave up (timeout, dropped future): skip it.
                    s.queue.pop_front();
                    continue;
                }
                let tokens = head.tokens;
                let w = time_until(&mut s, tokens, now);
                if w > Duration::ZERO {
                    wait = Some(w);
                    break;
                }
                consume(&mut s, tokens);
                if let Some(t) = s.queue.pop_front() {
                    let _ = t.grant.send(());
                }
            }
            wait
        };
        match wait {
            // Sleep until the head can go, or until something changes.
            Some(w) => {
                tokio::select! {
                    _ = tokio::time::sleep(w) => {}
                    _ = l.changed.notified() => {}
                }
            }
            None => l.changed.notified().await,
        }
    }
}

/// Why a call was not admitted.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum LimitError {
    /// The limiter was closed (the gateway is restarting or shutting down).
    #[error("the rate limiter is closed")]
    Closed,
    /// The shared limiter cannot admit calls (Redis unreachable for too long, or another
    /// process shares the key with other limits).
    #[error("{0}")]
    Shared(String),
}

/// A model's limiter: in this process, or shared through Redis.
#[derive(Clone)]
pub enum Limiter {
    Local(Arc<RateLimiter>),
    Redis(Arc<redis::RedisLimiter>),
}

impl Limiter {
    /// Wait for admission of a call that will use `tokens` tokens.
    pub async fn acquire(&self, tokens: u64) -> Result<(), LimitError> {
        match self {
            Limiter::Local(l) => {
                if l.acquire(tokens).await {
                    Ok(())
                } else {
                    Err(LimitError::Closed)
                }
            }
            Limiter::Redis(r) => r.acquire(tokens).await,
        }
    }

    /// Correct the token bucket once the real usage is known.
    pub fn settle(&self, charged: u64, actual: u64) {
        match self {
            Limiter::Local(l) => l.settle(charged, actual),
            Limiter::Redis(r) => r.settle(charged, actual),
        }
    }

    /// Hold every call of the model until `until` (shared: every process's calls).
    pub fn pause_until(&self, until: Instant) {
        match self {
            Limiter::Local(l) => l.pause_until(until),
            Limiter::Redis(r) => r.pause_until(until.into_std()),
        }
    }

    /// Adopt the provider's `x-ratelimit-*` view.
    pub fn resync(
        &self,
        remaining_requests: Option<u64>,
        reset_requests: Option<Duration>,
        remaining_tokens: Option<u64>,
        reset_tokens: Option<Duration>,
    ) {
        match self {
            Limiter::Local(l) => l.resync(remaining_requests, reset_requests, remaining_tokens, reset_tokens),
            Limiter::Redis(r) => r.resync(remaining_requests, reset_requests, remaining_tokens, reset_tokens),
        }
    }

    /// Bucket levels of the local limiter (the shared one does not read Redis for this).
    pub fn levels(&self) -> (Option<f64>, Option<f64>) {
        match self {
            Limiter::Local(l) => l.levels(),
            Limiter::Redis(_) => (None, None),
        }
    }

    /// Calls waiting for admission in this process.
    pub fn queued(&self) -> usize {
        match self {
            Limiter::Local(l) => l.queued(),
            Limiter::Redis(r) => r.waiting(),
        }
    }

    pub fn close(&self) {
        match self {
            Limiter::Local(l) => l.close(),
            Limiter::Redis(r) => r.close(),
        }
    }
}
