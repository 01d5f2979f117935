//! [`Gateway`]: the one place every LLM call goes through.
//!
//! A call: cache lookup (a hit costs $0 and is recorded as a hit) → budget check →
//! `max_in_flight` permit → FIFO rate-limit admission (tokens estimated and charged up front)
//! → HTTP → classification → settle tokens against the reported usage → cache write →
//! ledger record. Classification:
//!
//! | answer                                          | action                         |
//! |-------------------------------------------------|--------------------------------|
//! | 429 `rate_limit_exceeded`                       | later, not never: retry until `retry.rate_limit_budget_s` |
//! | 429 `insufficient_quota`, 401, 403, unknown model | fatal: the gateway halts, every call fails with one message |
//! | other 4xx                                       | this call fails, no retry      |
//! | 5xx, timeout, connection error, truncated or malformed body | retry with backoff, up to `retry.max_attempts` |
//!
//! Two retry budgets. A 429 `rate_limit_exceeded` says "later": the call waits as the
//! provider asks (`Retry-After` / `retry-after-ms`, else the reset of an exhausted
//! `x-ratelimit-*` bucket; both pause the whole model) or, told nothing, backs off with
//! jitter (`base · 2^k` capped at `max_delay_ms`, uniformly in its upper half, so it never
//! hammers), and tries again for up to `retry.rate_limit_budget_s` seconds from its first 429
//! (default 600 s). 429s do not count against `max_attempts`. Every other retryable failure
//! counts: it backs off exponentially with full jitter (`base · 2^k`, capped, uniformly
//! scaled) up to `retry.max_attempts` attempts. The ledger counts every attempt and every
//! 429 of a call. `x-ratelimit-remaining-*` / `x-ratelimit-reset-*` headers resync the
//! model's buckets on every answer.
//!
//! A model without `rpm`/`tpm` adapts its in-flight limit to the 429s it gets (cut on 429,
//! grow back on success; see [`super::concurrency`]); [`Gateway::in_flight`] reports where it
//! settled.
//!
//! Identical calls in flight at once are made once: the cache lets one of them through and
//! the others wait for its entry (read-write mode; see [`ResponseCache::lookup`]).
//!
//! One gateway can serve several runs at once (a sweep): [`Gateway::for_run`] gives a run a
//! handle that shares the models, limiters, HTTP client, cache and halt state, and records
//! the run's calls in the run's own ledger (with its own budget). Model keys that call the
//! same provider model at the same endpoint share one limiter: the provider counts them
//! together.
//!
//! A model served by a spawned local engine ([`super::engine::LocalEngine`]) is reached at
//! the engine's current address, and a retryable failure first waits for the engine to be
//! healthy again (restarted by its supervisor after a crash), so calls in flight during a
//! crash are retried on the new process; an engine that was given up fails the run.
//!
//! A request's [`ReplySchema`](super::structured::ReplySchema) is written in the form of the
//! model's `structured` setting (see [`super::structured`]); requests to `llama-server` also
//! ask for `cache_prompt`.
//!
//! The gateway is plain async code; [`crate::actors::gateway::LlmGatewayActor`] runs it
//! under actix supervision. Build it inside the tokio runtime it will run on: the HTTP client
//! and the limiters' dispatchers belong to that runtime.

use rand::Rng;
use serde_json::{json, Value};
use std::collections::BTreeMap;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use super::cache::{self, CacheEntry, ResponseCache};
use super::concurrency::{InFlightLimit, InFlightReport};
use super::config::{LimiterBackend, LlmConfig, ModelConfig, Provider, RetryConfig};
use super::engine::{Engines, LocalEngine};
use super::ledger::{CallRecord, Ledger};
use super::limiter::{LimitError, Limiter, RateLimiter};
use super::request::{ChatReply, ChatRequest, Usage};
use super::tokens;

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum LlmError {
    #[error("model `{model}`: {message}; the run is stopped (fix the account, key or model name, then resume)")]
    Fatal {
        model: String,
        status: Option<u16>,
        message: String,
    },
    #[error("model `{model}`: call failed after {attempts} attempt(s): {message}")]
    Failed {
        model: String,
        status: Option<u16>,
        message: String,
        attempts: u32,
    },
    #[error("budget reached: ${spent:.4} spent, limit ${limit:.4}")]
    BudgetExhausted { spent: f64, limit: f64 },
    #[error("unknown model key `{key}` (configured: {known})")]
    UnknownModel { key: String, known: String },
    #[error("the LLM gateway is unavailable (restarting); retry the call")]
    Unavailable,
    #[error("LLM configuration: {0}")]
    Config(String),
    #[error("model `{model}`: {message}; the run is stopped (resume it once the limiter works)")]
    RateLimiter { model: String, message: String },
}

impl LlmError {
    /// Whether the whole run must stop (as opposed to this one call failing).
    pub fn is_fatal(&self) -> bool {
        matches!(
            self,
            LlmError::Fatal { .. }
                | LlmError::BudgetExhausted { .. }
                | LlmError::Config(_)
                | LlmError::RateLimiter { .. }
        )
    }
}

/// An API key read from the environment. Its `Debug` never shows it.
#[derive(Clone)]
struct ApiKey(String);

impl std::fmt::Debug for ApiKey {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("ApiKey(<redacted>)")
    }
}

struct ModelRuntime {
    key: String,
    cfg: ModelConfig,
    url: String,
    /// The spawned engine serving this model, if any (then `url` is unused).
    engine: Option<Arc<LocalEngine>>,
    api_key: Option<ApiKey>,
    limiter: Limiter,
    in_flight: InFlightLimit,
}

/// Options that come from the run rather than the config file.
#[derive(Debug, Clone, Default)]
pub struct GatewayOptions {
    /// Overrides `llm.max_usd`.
    pub max_usd: Option<f64>,
    /// Counts calls in flight at the provider (shared, so progress displays can read it and
    /// it survives a gateway restart).
    pub in_flight: Option<Arc<std::sync::atomic::AtomicUsize>>,
    /// This process is one of N shards that split the local rate limits statically: each
    /// model's `rpm`/`tpm` are divided by N (at least 1). Shared (Redis) limiters are not
    /// divided. `None` or 1: the full limits.
    pub limit_share: Option<u32>,
    /// The running engines of the models with `spawn = true` (they outlive gateway restarts).
    pub engines: Engines,
}

impl ModelRuntime {
    fn chat_url(&self) -> String {
        match &self.engine {
            Some(e) => format!("{}/chat/completions", e.base_url()),
            None => self.url.clone(),
        }
    }
}

/// Decrements the in-flight counter when a call ends, however it ends.
struct InFlight<'a>(Option<&'a std::sync::atomic::AtomicUsize>);

impl<'a> InFlight<'a> {
    fn enter(c: Option<&'a std::sync::atomic::AtomicUsize>) -> InFlight<'a> {
        if let Some(c) = c {
            c.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        }
        InFlight(c)
    }
}

impl Drop for InFlight<'_> {
    fn drop(&mut self) {
        if let Some(c) = self.0 {
            c.fetch_sub(1, std::sync::atomic::Ordering::Relaxed);
        }
    }
}

struct Inner {
    models: BTreeMap<String, ModelRuntime>,
    retry: RetryConfig,
    client: reqwest::Client,
    cache: Arc<ResponseCache>,
    /// The budget of everything this gateway serves, against `spend`'s total.
    max_usd: Option<f64>,
    spend: Arc<Ledger>,
    in_flight: Option<Arc<std::sync::atomic::AtomicUsize>>,
    halted: Mutex<Option<LlmError>>,
}

impl Drop for Inner {
    fn drop(&mut self) {
        for m in self.models.values() {
            m.limiter.close();
            m.in_flight.close();
        }
    }
}

/// Cheap to clone; all clones share limiters, cache and ledger.
#[derive(Clone)]
pub struct Gateway {
    inner: Arc<Inner>,
    /// Where this handle's calls are recorded.
    ledger: Arc<Ledger>,
    /// This handle's own budget, against `ledger`'s total (see [`Gateway::for_run`]).
    run_max_usd: Option<f64>,
}

impl Gateway {
    /// Build from a validated config. Reads API keys from the environment variables the
    /// config names; a missing variable is a configuration error naming the field.
    pub fn build(
        config: &LlmConfig,
        cache: Arc<ResponseCache>,
        ledger: Arc<Ledger>,
        opts: &GatewayOptions,
    ) -> Result<Gateway, LlmError> {
        let client = reqwest::Client::builder()
            .pool_max_idle_per_host(4096)
            .build()
            .map_err(|e| LlmError::Config(format!("cannot build the HTTP client: {e}")))?;
        let mut models = BTreeMap::new();
        // One limiter per (endpoint, provider model): keys that call the same model share it
        // (`LlmConfig::validate` makes sure they give the same limits).
        let mut limiters: BTreeMap<(String, String), Limiter> = BTreeMap::new();
        let share = opts.limit_share.unwrap_or(1).max(1);
        for (key, cfg) in &config.models {
            let api_key = match cfg.resolved_key_env() {
                None => None,
                Some(var) => match std::env::var(&var) {
                    Ok(v) if !v.is_empty() => Some(ApiKey(v)),
                    _ => {
                        return Err(LlmError::Config(format!(
                            "model `{key}`: environment variable {var} (llm.models.{key}.api_key_env) is not set"
                        )))
                    }
                },
            };
            let engine = match (cfg.spawn, opts.engines.get(key)) {
                (false, _) => None,
                (true, Some(e)) => Some(e.clone()),
                (true, None) => {
                    return Err(LlmError::Config(format!(
                        "model `{key}` has spawn = true but its engine is not running (start it with flexvln::llm::engine::Engines::start)"
                    )))
                }
            };
            let url = chat_url(&cfg.endpoint(key).map_err(LlmError::Config)?);
            let limiter = match limiters.get(&(url.clone(), cfg.model.clone())) {
                Some(l) => l.clone(),
                None => {
                    let l = match cfg.limiter.backend {
                        LimiterBackend::Local => {
                            let (rpm, tpm) = shared_out(cfg.rpm, cfg.tpm, share);
                            if share > 1 {
                                tracing::info!(model = %key, ?rpm, ?tpm, "rate limits split statically: this shard gets 1/{share}");
                            }
                            Limiter::Local(RateLimiter::new(rpm, tpm))
                        }
                        LimiterBackend::Redis => Limiter::Redis(
                            super::limiter::redis::RedisLimiter::new(key, cfg, cfg.rpm, cfg.tpm)
                                .map_err(LlmError::Config)?,
                        ),
                    };
                    limiters.insert((url.clone(), cfg.model.clone()), l.clone());
                    l
                }
            };
            models.insert(
                key.clone(),
                ModelRuntime {
                    key: key.clone(),
                    engine,
                    url,
                    api_key,
                    limiter,
                    // Without rpm/tpm the gateway cannot pace calls itself: it learns the
                    // provider's concurrency from its 429s instead.
                    in_flight: if cfg.rpm.is_none() && cfg.tpm.is_none() {
                        InFlightLimit::adaptive(cfg.max_in_flight)
                    } else {
                        InFlightLimit::fixed(cfg.max_in_flight)
                    },
                    cfg: cfg.clone(),
                },
            );
        }
        Ok(Gateway {
            inner: Arc::new(Inner {
                models,
                retry: config.retry,
                client,
                cache,
                max_usd: opts.max_usd.or(config.max_usd),
                spend: ledger.clone(),
                in_flight: opts.in_flight.clone(),
                halted: Mutex::new(None),
            }),
            ledger,
            run_max_usd: None,
        })
    }

    /// A handle for one run of several served together: the same models, limiters, client,
    /// cache and halt state; calls recorded in `ledger` (which should count into the ledger
    /// this gateway was built with, see [`Ledger::with_parent`], so the shared budget sees
    /// them); no new paid call once `ledger` passes `max_usd`.
    pub fn for_run(&self, ledger: Arc<Ledger>, max_usd: Option<f64>) -> Gateway {
        Gateway {
            inner: self.inner.clone(),
            ledger,
            run_max_usd: max_usd,
        }
    }

    pub fn ledger(&self) -> &Arc<Ledger> {
        &self.ledger
    }

    /// The limiter of a model key (tests and reports).
    pub fn limiter(&self, key: &str) -> Option<&Limiter> {
        self.inner.models.get(key).map(|m| &m.limiter)
    }

    /// Each model key's in-flight limit: adaptive or fixed, where it is now (settled), its
    /// lowest, its cuts.
    pub fn in_flight(&self) -> BTreeMap<String, InFlightReport> {
        self.inner
            .models
            .iter()
            .map(|(k, m)| (k.clone(), m.in_flight.report()))
            .collect()
    }

    /// The fatal error that halted the gateway, if any.
    pub fn halted(&self) -> Option<LlmError> {
        self.inner.halted.lock().unwrap_or_else(|p| p.into_inner()).clone()
    }

    /// Make one call.
    pub async fn chat(&self, req: ChatRequest) -> Result<ChatReply, LlmError> {
        let inner = &self.inner;
        if let Some(e) = self.halted() {
            return Err(e);
        }
        let m = inner.models.get(&req.model).ok_or_else(|| LlmError::UnknownModel {
            key: req.model.clone(),
            known: inner.models.keys().cloned().collect::<Vec<_>>().join(", "),
        })?;
        let temperature = req.temperature.unwrap_or(m.cfg.temperature);
        let max_tokens = req.max_tokens.unwrap_or(m.cfg.max_tokens);
        let started = Instant::now();
        let mut record = CallRecord {
            episode_id: req.episode_id.clone(),
            role: req.role.clone(),
            model: m.key.clone(),
            provider_model: m.cfg.model.clone(),
            reask: req.reask,
            ..Default::default()
        };

        // 1. Cache. A miss claims the key until this call ends: identical calls made
        // meanwhile wait for its entry instead of paying for it again.
        // A spawned engine's replies are its build's and its model file's: the key says which.
        let cache_model = match &m.engine {
            Some(e) => e.identity().cache_model(&m.cfg.model),
            None => m.cfg.model.clone(),
        };
        let key = cache::key_of(&cache::canonical(&req, &cache_model, temperature, max_tokens));
        let _claim = match inner.cache.lookup(&key).await {
            cache::Lookup::Miss(claim) => claim,
            cache::Lookup::Hit(hit) => {
                record.cache_hit = true;
                record.prompt_tokens = hit.usage.prompt_tokens;
                record.completion_tokens = hit.usage.completion_tokens;
                record.cached_tokens = hit.usage.cached_tokens;
                record.latency_ms = ms(started.elapsed());
                record.ts_ms = now_ms();
                self.ledger.record(record);
                return Ok(ChatReply {
                    content: hit.content,
                    usage: hit.usage,
                    cache_hit: true,
                    attempts: 0,
                    queue_wait: Duration::ZERO,
                    latency: started.elapsed(),
                    cost_usd: 0.0,
                });
            }
        };

        // 2. Budget: no new paid call once the ledger has passed it (the run's, then the
        // gateway's as a whole).
        for (limit, ledger) in [(self.run_max_usd, &self.ledger), (inner.max_usd, &inner.spend)] {
            if let Some(limit) = limit {
                let spent = ledger.total_cost();
                if spent >= limit {
                    return Err(LlmError::BudgetExhausted { spent, limit });
                }
            }
        }

        // 3. Concurrency, then FIFO rate-limit admission for every attempt.
        let mut queue_wait = Duration::ZERO;
        let permit_wait = Instant::now();
        let mut slot = m.in_flight.acquire().await.ok_or(LlmError::Unavailable)?;
        let _counted = InFlight::enter(inner.in_flight.as_deref());
        queue_wait += permit_wait.elapsed();
        let body = request_body(&req, &m.cfg, temperature, max_tokens);
        let charge = tokens::estimate_prompt(&m.cfg, &req.messages) + u64::from(max_tokens);
        let retry = &inner.retry;
        // Every HTTP attempt (the ledger's `attempts`), and those that count against
        // `max_attempts` (all but the 429s).
        let mut attempts = 0;
        let mut counted = 0;
        // When this call's first 429 came (tokio's clock: it follows a paused test clock).
        let mut first_429: Option<tokio::time::Instant> = None;
        // Ends with the last failure once `max_attempts` counted attempts failed.
        let (status, message) = loop {
            attempts += 1;
            let t = Instant::now();
            match m.limiter.acquire(charge).await {
                Ok(()) => {}
                Err(LimitError::Closed) => return Err(LlmError::Unavailable),
                Err(LimitError::Shared(message)) => {
                    return Err(self.halt_on_limiter(record, attempts, queue_wait, message))
                }
            }
            queue_wait += t.elapsed();
            let call_started = Instant::now();
            let generation = m.engine.as_ref().map(|e| e.status().generation);
            m.in_flight.sending(&mut slot);
            let outcome = self.attempt(m, &body).await;
            let latency = call_started.elapsed();
            match outcome {
                Attempt::Ok { content, usage, status } => {
                    m.in_flight.succeeded(&slot);
                    let usage = usage.unwrap_or_else(|| Usage {
                        prompt_tokens: charge - u64::from(max_tokens),
                        completion_tokens: tokens::count_text(tokens::resolve(m.cfg.tokenizer, &m.cfg.model), &content),
                        cached_tokens: 0,
                    });
                    m.limiter.settle(charge, usage.total());
                    let cost = m
                        .cfg
                        .cost_usd(usage.prompt_tokens, usage.cached_tokens, usage.completion_tokens);
                    // Another process that shares the cache may have stored this request's
                    // reply meanwhile: then its reply is the one to use (cache.rs, "the first
                    // stored reply wins"). The call was still made and is paid for.
                    let entry = CacheEntry {
                        key,
                        model: m.cfg.model.clone(),
                        content,
                        usage,
                    };
                    let content = match inner.cache.put(&entry) {
                        Ok(cache::Stored::Ours) => entry.content,
                        Ok(cache::Stored::Theirs(first)) => {
                            tracing::debug!(role = %record.role, "another process stored this request's reply first: using it");
                            first.content
                        }
                        Err(e) => {
                            tracing::warn!(dir = %inner.cache.dir().display(), "cannot write the response cache: {e}");
                            entry.content
                        }
                    };
                    record.prompt_tokens = usage.prompt_tokens;
                    record.completion_tokens = usage.completion_tokens;
                    record.cached_tokens = usage.cached_tokens;
                    record.attempts = attempts;
                    record.queue_wait_ms = ms(queue_wait);
                    record.latency_ms = ms(latency);
                    record.http_status = Some(status);
                    record.cost_usd = cost;
                    record.ts_ms = now_ms();
                    self.ledger.record(record);
                    return Ok(ChatReply {
                        content,
                        usage,
                        cache_hit: false,
                        attempts,
                        queue_wait,
                        latency,
                        cost_usd: cost,
                    });
                }
                Attempt::Retry {
                    status,
                    message,
                    retry_after,
                    rate_limited: true,
                } => {
                    // Later, not never: retried within the time budget, not counted.
                    m.limiter.settle(charge, 0);
                    m.in_flight.rate_limited(&slot);
                    record.rate_limited += 1;
                    let now = tokio::time::Instant::now();
                    let since = *first_429.get_or_insert(now);
                    let budget = Duration::from_secs_f64(retry.rate_limit_budget_s);
                    let wait = retry_after.unwrap_or_else(|| rate_limit_backoff(retry, record.rate_limited));
                    tracing::debug!(model = %m.key, attempt = attempts, rate_limited = record.rate_limited, ?wait, "rate limited: {message}");
                    if now.duration_since(since) + wait > budget {
                        let message = format!(
                            "still rate limited (HTTP 429) after {:.1} s, {} answer(s) 429, and the next try would pass the budget of llm.retry.rate_limit_budget_s = {} s: {message}",
                            now.duration_since(since).as_secs_f64(),
                            record.rate_limited,
                            retry.rate_limit_budget_s
                        );
                        return Err(self.fail(record, attempts, queue_wait, status, message, false));
                    }
                    match retry_after {
                        // The provider said when: every call of the model waits (re-queued
                        // behind the pause).
                        Some(d) => m.limiter.pause_until(now + d),
                        // It did not: this call backs off alone, with jitter.
                        None => tokio::time::sleep(wait).await,
                    }
                }
                Attempt::Retry {
                    status,
                    message,
                    retry_after,
                    rate_limited: false,
                } => {
                    m.limiter.settle(charge, 0);
                    counted += 1;
                    tracing::debug!(model = %m.key, attempt = attempts, ?status, "retrying: {message}");
                    // A local engine that crashed is being restarted: wait for it, then retry
                    // at once; one that was given up ends the run.
                    if let (Some(e), Some(g)) = (&m.engine, generation) {
                        let timeout = Duration::from_secs_f64(m.cfg.engine.startup_timeout_s);
                        if let Err(why) = e.recover(g, timeout).await {
                            return Err(self.fail(
                                record,
                                attempts,
                                queue_wait,
                                status,
                                format!("{message}; {why}"),
                                true,
                            ));
                        }
                        if e.status().generation > g {
                            if counted >= retry.max_attempts {
                                break (status, message);
                            }
                            continue;
                        }
                    }
                    if counted >= retry.max_attempts {
                        break (status, message);
                    }
                    match retry_after {
                        // The pause holds every call of the model; this one re-queues behind it.
                        Some(d) => m.limiter.pause_until(tokio::time::Instant::now() + d),
                        None => tokio::time::sleep(backoff(retry, counted)).await,
                    }
                }
                Attempt::Fail { status, message } => {
                    m.limiter.settle(charge, 0);
                    return Err(self.fail(record, attempts, queue_wait, status, message, false));
                }
                Attempt::Fatal { status, message } => {
                    m.limiter.settle(charge, 0);
                    return Err(self.fail(record, attempts, queue_wait, status, message, true));
                }
            }
        };
        drop(slot);
        Err(self.fail(record, attempts, queue_wait, status, message, false))
    }

    fn fail(
        &self,
        mut record: CallRecord,
        attempts: u32,
        queue_wait: Duration,
        status: Option<u16>,
        message: String,
        fatal: bool,
    ) -> LlmError {
        record.attempts = attempts;
        record.queue_wait_ms = ms(queue_wait);
        record.http_status = status;
        record.error = Some(message.clone());
        record.ts_ms = now_ms();
        let model = record.model.clone();
        self.ledger.record(record);
        if fatal {
            let err = LlmError::Fatal { model, status, message };
            let mut halted = self.inner.halted.lock().unwrap_or_else(|p| p.into_inner());
            if halted.is_none() {
                tracing::error!("{}", crate::redact::for_terminal(&err.to_string()));
                *halted = Some(err.clone());
            }
            halted.clone().unwrap_or(err)
        } else {
            LlmError::Failed {
                model,
                status,
                message,
                attempts,
            }
        }
    }

    /// The shared limiter cannot count calls any more: record the call, halt the gateway.
    fn halt_on_limiter(
        &self,
        mut record: CallRecord,
        attempts: u32,
        queue_wait: Duration,
        message: String,
    ) -> LlmError {
        record.attempts = attempts.saturating_sub(1);
        record.queue_wait_ms = ms(queue_wait);
        record.error = Some(message.clone());
        record.ts_ms = now_ms();
        let err = LlmError::RateLimiter {
            model: record.model.clone(),
            message,
        };
        self.ledger.record(record);
        let mut halted = self.inner.halted.lock().unwrap_or_else(|p| p.into_inner());
        if halted.is_none() {
            tracing::error!("{}", crate::redact::for_terminal(&err.to_string()));
            *halted = Some(err.clone());
        }
        halted.clone().unwrap_or(err)
    }

    async fn attempt(&self, m: &ModelRuntime, body: &Value) -> Attempt {
        let mut rb = self
            .inner
            .client
            .post(m.chat_url())
            .timeout(Duration::from_secs_f64(m.cfg.timeout_s))
            .json(body);
        if let Some(k) = &m.api_key {
            rb = rb.bearer_auth(&k.0);
        }
        let resp = match rb.send().await {
            Ok(r) => r,
            Err(e) => {
                let e = redact_error(e);
                let what = if e.is_timeout() {
                    "timed out"
                } else if e.is_connect() {
                    "connection failed"
                } else {
                    "request failed"
                };
                return Attempt::Retry {
                    status: None,
                    message: format!("{what}: {}", error_chain(&e)),
                    retry_after: None,
                    rate_limited: false,
                };
            }
        };
        let status = resp.status().as_u16();
        let headers = resp.headers().clone();
        resync(&m.limiter, &headers);
        let bytes = match resp.bytes().await {
            Ok(b) => b,
            Err(e) => {
                let e = redact_error(e);
                let what = if e.is_timeout() {
                    "timed out reading the reply"
                } else {
                    "truncated reply"
                };
                return Attempt::Retry {
                    status: Some(status),
                    message: format!("{what}: {}", error_chain(&e)),
                    retry_after: None,
                    rate_limited: false,
                };
            }
        };
        classify(status, &headers, &bytes)
    }
}

enum Attempt {
    Ok {
        content: String,
        usage: Option<Usage>,
        status: u16,
    },
    Retry {
        status: Option<u16>,
        message: String,
        retry_after: Option<Duration>,
        rate_limited: bool,
    },
    Fail {
        status: Option<u16>,
        message: String,
    },
    Fatal {
        status: Option<u16>,
        message: String,
    },
}

fn request_body(req: &ChatRequest, cfg: &ModelConfig, temperature: f64, max_tokens: u32) -> Value {
    let mut body = json!({
        "model": cfg.model,
        "messages": req.messages.iter().map(|m| m.to_wire()).collect::<Vec<_>>(),
        "temperature": temperature,
        "max_tokens": max_tokens,
    });
    if let Some(rf) = &req.response_format {
        body["response_format"] = rf.clone();
    }
    if let Some(schema) = &req.schema {
        super::structured::apply(cfg.structured, cfg.provider, &mut body, schema);
    }
    if cfg.provider == Provider::LlamaServer {
        // Keep the shared prefix (the role's system prompt) in the slot's KV cache.
        body["cache_prompt"] = Value::Bool(true);
    }
    body
}

/// Sort an answer into the classes of the module table.
fn classify(status: u16, headers: &reqwest::header::HeaderMap, bytes: &[u8]) -> Attempt {
    let json: Option<Value> = serde_json::from_slice(bytes).ok();
    let err_code = json
        .as_ref()
        .and_then(|v| v["error"]["code"].as_str().or_else(|| v["error"]["type"].as_str()))
        .unwrap_or("")
        .to_string();
    let err_msg = json
        .as_ref()
        .and_then(|v| v["error"]["message"].as_str().or_else(|| v["error"].as_str()))
        .map(str::to_string)
        .unwrap_or_else(|| String::from_utf8_lossy(&bytes[..bytes.len().min(200)]).into_owned());
    // The provider's words are quoted, but never a key they might echo.
    let describe = |what: &str| crate::redact::mask_secrets(&format!("HTTP {status} {what}: {err_msg}")).into_owned();
    match status {
        200..=299 => match json {
            None => Attempt::Retry {
                status: Some(status),
                message: "malformed JSON in the reply".into(),
                retry_after: None,
                rate_limited: false,
            },
            Some(v) => match v["choices"][0]["message"]["content"].as_str() {
                Some(content) => Attempt::Ok {
                    content: content.to_string(),
                    usage: parse_usage(&v["usage"]),
                    status,
                },
                None => Attempt::Retry {
                    status: Some(status),
                    message: "reply has no choices[0].message.content".into(),
                    retry_after: None,
                    rate_limited: false,
                },
            },
        },
        429 if err_code == "insufficient_quota" => Attempt::Fatal {
            status: Some(status),
            message: describe("insufficient quota"),
        },
        429 => Attempt::Retry {
            status: Some(status),
            message: describe("rate limited"),
            retry_after: retry_after(headers).or_else(|| exhausted_reset(headers)),
            rate_limited: true,
        },
        401 => Attempt::Fatal {
            status: Some(status),
            message: describe("unauthorized (check the API key)"),
        },
        403 => Attempt::Fatal {
            status: Some(status),
            message: describe("forbidden"),
        },
        404 if err_code == "model_not_found" || err_msg.to_ascii_lowercase().contains("model") => Attempt::Fatal {
            status: Some(status),
            message: describe("unknown model"),
        },
        408 | 409 => Attempt::Retry {
            status: Some(status),
            message: describe("retryable"),
            retry_after: retry_after(headers),
            rate_limited: false,
        },
        400..=499 => Attempt::Fail {
            status: Some(status),
            message: describe("request rejected"),
        },
        _ => Attempt::Retry {
            status: Some(status),
            message: describe("server error"),
            retry_after: None,
            rate_limited: false,
        },
    }
}

fn parse_usage(u: &Value) -> Option<Usage> {
    let prompt = u["prompt_tokens"].as_u64()?;
    let completion = u["completion_tokens"].as_u64().unwrap_or(0);
    let cached = u["prompt_tokens_details"]["cached_tokens"]
        .as_u64()
        .unwrap_or(0)
        .min(prompt);
    Some(Usage {
        prompt_tokens: prompt,
        completion_tokens: completion,
        cached_tokens: cached,
    })
}

fn header<'a>(h: &'a reqwest::header::HeaderMap, name: &str) -> Option<&'a str> {
    h.get(name).and_then(|v| v.to_str().ok()).map(str::trim)
}

fn retry_after(h: &reqwest::header::HeaderMap) -> Option<Duration> {
    header(h, "retry-after-ms")
        .and_then(|v| v.parse::<f64>().ok())
        .map(|ms| Duration::from_secs_f64(ms.max(0.0) / 1000.0))
        .or_else(|| header(h, "retry-after").and_then(parse_duration))
}

/// When a 429 carries no `Retry-After`: the reset of the `x-ratelimit-*` bucket that says
/// nothing remains (the later of the two if both), if any.
fn exhausted_reset(h: &reqwest::header::HeaderMap) -> Option<Duration> {
    let num = |n: &str| header(h, n).and_then(|v| v.parse::<u64>().ok());
    let dur = |n: &str| header(h, n).and_then(parse_duration);
    ["requests", "tokens"]
        .into_iter()
        .filter(|k| num(&format!("x-ratelimit-remaining-{k}")) == Some(0))
        .filter_map(|k| dur(&format!("x-ratelimit-reset-{k}")))
        .max()
}

fn resync(limiter: &Limiter, h: &reqwest::header::HeaderMap) {
    let num = |n: &str| header(h, n).and_then(|v| v.parse::<u64>().ok());
    let dur = |n: &str| header(h, n).and_then(parse_duration);
    let (rr, rt) = (
        num("x-ratelimit-remaining-requests"),
        num("x-ratelimit-remaining-tokens"),
    );
    if rr.is_some() || rt.is_some() {
        limiter.resync(
            rr,
            dur("x-ratelimit-reset-requests"),
            rt,
            dur("x-ratelimit-reset-tokens"),
        );
    }
}

/// A shard's static share of a model's limits (at least 1 of each).
fn shared_out(rpm: Option<u32>, tpm: Option<u64>, share: u32) -> (Option<u32>, Option<u64>) {
    (
        rpm.map(|r| (r / share).max(1)),
        tpm.map(|t| (t / u64::from(share)).max(1)),
    )
}

/// Parse `Retry-After` / `x-ratelimit-reset-*` values: plain seconds (`2`, `0.5`) or
/// concatenated units (`1m30s`, `250ms`, `6m0s`, `1h2m`, `1.5s`).
pub fn parse_duration(s: &str) -> Option<Duration> {
    let s = s.trim();
    if s.is_empty() {
        return None;
    }
    if let Ok(secs) = s.parse::<f64>() {
        return (secs >= 0.0 && secs.is_finite()).then(|| Duration::from_secs_f64(secs));
    }
    let mut total = 0.0;
    let mut rest = s;
    while !rest.is_empty() {
        let num_len = rest
            .find(|c: char| !(c.is_ascii_digit() || c == '.'))
            .unwrap_or(rest.len());
        if num_len == 0 {
            return None;
        }
        let value: f64 = rest[..num_len].parse().ok()?;
        rest = &rest[num_len..];
        let unit_len = rest
            .find(|c: char| c.is_ascii_digit() || c == '.')
            .unwrap_or(rest.len());
        let scale = match &rest[..unit_len] {
            "h" => 3600.0,
            "m" => 60.0,
            "s" => 1.0,
            "ms" => 1e-3,
            "us" | "µs" => 1e-6,
            "ns" => 1e-9,
            _ => return None,
        };
        total += value * scale;
        rest = &rest[unit_len..];
    }
    Some(Duration::from_secs_f64(total))
}

/// Full-jitter backoff before attempt `attempt + 1`.
pub fn backoff(retry: &RetryConfig, attempt: u32) -> Duration {
    let cap = (retry.base_delay_ms as f64 * 2f64.powi(attempt.saturating_sub(1).min(62) as i32))
        .min(retry.max_delay_ms as f64);
    Duration::from_secs_f64(rand::thread_rng().gen_range(0.0..=cap.max(0.0)) / 1000.0)
}

/// The wait after the `n`-th 429 of a call that came without `Retry-After`: exponential
/// (`base · 2^(n-1)`, capped at `max_delay_ms`), uniformly in the upper half of that, so
/// calls spread out but none comes straight back ("equal jitter").
pub fn rate_limit_backoff(retry: &RetryConfig, n: u32) -> Duration {
    let cap = (retry.base_delay_ms as f64 * 2f64.powi(n.saturating_sub(1).min(62) as i32))
        .min(retry.max_delay_ms as f64)
        .max(0.0);
    Duration::from_secs_f64(rand::thread_rng().gen_range(cap / 2.0..=cap) / 1000.0)
}

/// `{base}/chat/completions`, keeping a query string of the base at the end
/// (`https://h/v1?api-version=1` -> `https://h/v1/chat/completions?api-version=1`).
fn chat_url(base: &str) -> String {
    match base.split_once('?') {
        Some((path, query)) => format!("{}/chat/completions?{query}", path.trim_end_matches('/')),
        None => format!("{}/chat/completions", base.trim_end_matches('/')),
    }
}

/// A reqwest error whose URL (it prints it) has its secrets masked.
fn redact_error(mut e: reqwest::Error) -> reqwest::Error {
    if let Some(u) = e.url_mut() {
        let masked = crate::redact::mask_url(u.as_str());
        match reqwest::Url::parse(&masked) {
            Ok(m) => *u = m,
            Err(_) => return e.without_url(),
        }
    }
    e
}

/// An error with its causes, joined by `: ` (reqwest's own message omits them: "error
/// sending request" says nothing of the refused connection under it).
pub(crate) fn error_chain(e: &dyn std::error::Error) -> String {
    let mut s = e.to_string();
    let mut cur = e.source();
    while let Some(c) = cur {
        s.push_str(": ");
        s.push_str(&c.to_string());
        cur = c.source();
    }
    s
}

fn ms(d: Duration) -> f64 {
    d.as_secs_f64() * 1000.0
}

fn now_ms() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_millis() as u64)
        .unwrap_or(0)
}
