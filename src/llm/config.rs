//! The gateway's configuration, the `[llm]` section of an experiment file: models, retries,
//! cache. The experiment file itself belongs to the run layer ([`crate::run::config`]); the
//! gateway knows nothing of episodes, agents or runs.
//!
//! ```toml
//! [llm.models.planner]              # a model key: what requests and roles name
//! base_url = "https://api.openai.com/v1"   # optional: $OPENAI_BASE_URL, else OpenAI
//! # base_url_env = "FLEXVLN_VLLM_URL"  # or: the NAME of a variable holding the URL (a vLLM server)
//! api_key_env = "OPENAI_API_KEY"    # the NAME of the variable; keys never go in files
//! model = "gpt-4o-mini"
//! temperature = 0.0
//! max_tokens = 512
//! timeout_s = 60
//! rpm = 500                         # requests per minute (optional)
//! tpm = 200000                      # tokens per minute (optional)
//! max_in_flight = 64
//! price_input_per_mtok = 0.15       # $ per million tokens
//! price_cached_input_per_mtok = 0.075
//! price_output_per_mtok = 0.60
//! image_tokens = 765                # token estimate charged per image part
//! tokenizer = "auto"                # auto | o200k_base | cl100k_base | estimate
//! provider = "openai"               # openai | vllm | llama-server | ollama (what speaks at base_url)
//! structured = "off"                # off | json_schema | vllm_guided (see crate::llm::structured)
//!
//! [llm.models.local]                # a llama.cpp engine that flexvln starts and stops itself
//! provider = "llama-server"
//! model = "SmolLM2-135M-Instruct"
//! spawn = true                      # false: use the engine at base_url (run by you)
//! model_path = "llm/SmolLM2-135M-Instruct.Q4_1.gguf"   # relative: under the models root
//! structured = "json_schema"
//! [llm.models.local.engine]         # optional tuning of the spawned engine (crate::llm::engine)
//! parallel = 2                      # server slots (keep max_in_flight equal)
//! ctx_size = 8192                   # KV cache, shared by the slots
//! threads = 1                       # default: one fewer than the CPUs available
//! # Optional: share rpm/tpm with other processes through Redis (default: this process only)
//! limiter = { backend = "redis", url = "redis://127.0.0.1:6379/", key = "flexvln" }
//!
//! [llm.roles]                       # optional: role -> model key
//! planner = "planner"
//!
//! [llm.retry]
//! max_attempts = 6                  # attempts of a call that fails with 5xx, timeouts, ...
//! base_delay_ms = 250
//! max_delay_ms = 20000
//! rate_limit_budget_s = 600         # how long a call keeps retrying answers 429
//!
//! [llm.cache]
//! mode = "read-write"               # off | read | read-write
//! dir = "cache/llm"
//! ```
//!
//! Parsing is strict (`deny_unknown_fields`); [`LlmConfig::validate`] checks values and
//! reports the file, the dotted field and what was expected.

use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

fn mask(s: &str) -> std::borrow::Cow<'_, str> {
    crate::redact::mask_secrets(s)
}

/// Where OpenAI lives when nothing else says.
pub const OPENAI_BASE_URL: &str = "https://api.openai.com/v1";

/// An error in an experiment file. Its message never echoes a value that looks like a key
/// (a TOML parse error quotes the offending line, which may be `api_key = "sk-…"`): every
/// variant is masked here, the one place config errors are formatted
/// ([`crate::redact::mask_secrets`]).
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("{path}: cannot read: {}", mask(.message))]
    Io { path: PathBuf, message: String },
    #[error("{path}: {}", mask(.message))]
    Parse { path: PathBuf, message: String },
    #[error("{path}: field `{field}`: expected {}", mask(.expected))]
    Field {
        path: PathBuf,
        field: String,
        expected: String,
    },
}

#[derive(Debug, Clone, Deserialize, Serialize, PartialEq, Default)]
#[serde(deny_unknown_fields)]
pub struct LlmConfig {
    #[serde(default)]
    pub models: BTreeMap<String, ModelConfig>,
    #[serde(default)]
    pub roles: BTreeMap<String, String>,
    #[serde(default)]
    pub retry: RetryConfig,
    #[serde(default)]
    pub cache: CacheConfig,
    /// Stop making paid calls once the run's ledger passes this many dollars.
    #[serde(default)]
    pub max_usd: Option<f64>,
}

#[derive(Debug, Clone, Copy, Deserialize, Serialize, PartialEq, Eq, Default)]
#[serde(rename_all = "snake_case")]
pub enum Tokenizer {
    /// `o200k_base` for gpt-4o / gpt-4.1 / gpt-5 / o-series names, `cl100k_base` for gpt-4 and
    /// gpt-3.5, else the character estimate.
    #[default]
    Auto,
    O200kBase,
    Cl100kBase,
    /// ⌈characters / 4⌉ per text part (documented estimate for non-OpenAI models).
    Estimate,
}

#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ModelConfig {
    #[serde(default)]
    pub base_url: Option<String>,
    /// The NAME of an environment variable holding the base URL (e.g. of the vLLM server
    /// serving an open model): read when the gateway starts, an error naming it when unset.
    #[serde(default)]
    pub base_url_env: Option<String>,
    #[serde(default)]
    pub api_key_env: Option<String>,
    pub model: String,
    #[serde(default)]
    pub temperature: f64,
    #[serde(default = "default_max_tokens")]
    pub max_tokens: u32,
    #[serde(default = "default_timeout")]
    pub timeout_s: f64,
    #[serde(default)]
    pub rpm: Option<u32>,
    #[serde(default)]
    pub tpm: Option<u64>,
    #[serde(default = "default_in_flight")]
    pub max_in_flight: usize,
    #[serde(default)]
    pub price_input_per_mtok: f64,
    #[serde(default)]
    pub price_cached_input_per_mtok: f64,
    #[serde(default)]
    pub price_output_per_mtok: f64,
    #[serde(default = "default_image_tokens")]
    pub image_tokens: u32,
    #[serde(default)]
    pub tokenizer: Tokenizer,
    /// What serves this model (decides the request extras and what `structured` may be).
    #[serde(default)]
    pub provider: Provider,
    /// How replies are constrained to a JSON schema, if at all.
    #[serde(default)]
    pub structured: super::structured::StructuredMode,
    /// Start (and supervise, and stop) a local `llama-server` for this model.
    #[serde(default)]
    pub spawn: bool,
    /// The GGUF file the spawned engine loads (relative paths: under the models root).
    #[serde(default)]
    pub model_path: Option<PathBuf>,
    /// Options of the spawned engine.
    #[serde(default)]
    pub engine: super::engine::EngineConfig,
    /// Where `rpm`/`tpm` are counted: this process (default) or a Redis shared by several.
    #[serde(default, skip_serializing_if = "LimiterConfig::is_local_default")]
    pub limiter: LimiterConfig,
}

/// Where a model's rate limits are counted.
#[derive(Debug, Clone, Copy, Deserialize, Serialize, PartialEq, Eq, Default)]
#[serde(rename_all = "lowercase")]
pub enum LimiterBackend {
    /// In this process: shards split the limits statically (`--shard I/N` gives each 1/N).
    #[default]
    Local,
    /// In Redis, shared by every process that names the same `url` and `key`
    /// (see [`crate::llm::limiter::redis`]).
    Redis,
}

/// `limiter = { backend = "redis", url = "redis://host:6379/", key = "flexvln" }`.
#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct LimiterConfig {
    #[serde(default)]
    pub backend: LimiterBackend,
    /// The Redis URL (`redis://host:port/db`); default `redis://127.0.0.1:6379/`. It may not
    /// hold a password: give one in the variable `url_env` names.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub url: Option<String>,
    /// The NAME of an environment variable holding the URL (for URLs with a password).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub url_env: Option<String>,
    /// Prefix of the Redis keys; the state of a model lives at `<key>:<provider model>`.
    #[serde(default = "default_limiter_key")]
    pub key: String,
    /// How long calls wait for an unreachable Redis before the run stops (fail closed).
    #[serde(default = "default_max_outage")]
    pub max_outage_s: f64,
}

fn default_limiter_key() -> String {
    "flexvln".into()
}
fn default_max_outage() -> f64 {
    30.0
}

impl Default for LimiterConfig {
    fn default() -> Self {
        LimiterConfig {
            backend: LimiterBackend::Local,
            url: None,
            url_env: None,
            key: default_limiter_key(),
            max_outage_s: default_max_outage(),
        }
    }
}

impl LimiterConfig {
    fn is_local_default(&self) -> bool {
        *self == LimiterConfig::default()
    }

    /// The Redis URL to connect to: `url_env`'s value, else `url`, else the local default.
    /// Errors name the field.
    pub fn resolved_url(&self) -> Result<String, String> {
        match &self.url_env {
            Some(var) => std::env::var(var)
                .ok()
                .filter(|v| !v.is_empty())
                .ok_or_else(|| format!("environment variable {var} (limiter.url_env) is not set")),
            None => Ok(self.url.clone().unwrap_or_else(|| "redis://127.0.0.1:6379/".into())),
        }
    }
}

/// A URL with any password (and key-ish query value) replaced by `***`, for logs and errors
/// (see [`crate::redact::mask_url`]).
pub fn redact_url(url: &str) -> String {
    crate::redact::mask_url(url)
}

/// Who answers at a model's `base_url`. All speak OpenAI's chat-completions API; the
/// differences that matter are the structured-output forms they accept and the extras they
/// understand (`llama-server` gets `cache_prompt`).
#[derive(Debug, Clone, Copy, Deserialize, Serialize, PartialEq, Eq, Default)]
#[serde(rename_all = "kebab-case")]
pub enum Provider {
    #[default]
    Openai,
    Vllm,
    LlamaServer,
    Ollama,
}

impl Provider {
    pub fn name(self) -> &'static str {
        match self {
            Provider::Openai => "openai",
            Provider::Vllm => "vllm",
            Provider::LlamaServer => "llama-server",
            Provider::Ollama => "ollama",
        }
    }
}

fn default_max_tokens() -> u32 {
    512
}
fn default_timeout() -> f64 {
    60.0
}
fn default_in_flight() -> usize {
    64
}
fn default_image_tokens() -> u32 {
    765
}

impl ModelConfig {
    /// A model with every default, talking to `base_url` (used by `llm bench` without a file).
    pub fn new(model: &str, base_url: Option<String>) -> ModelConfig {
        ModelConfig {
            base_url,
            base_url_env: None,
            api_key_env: None,
            model: model.to_string(),
            temperature: 0.0,
            max_tokens: default_max_tokens(),
            timeout_s: default_timeout(),
            rpm: None,
            tpm: None,
            max_in_flight: default_in_flight(),
            price_input_per_mtok: 0.0,
            price_cached_input_per_mtok: 0.0,
            price_output_per_mtok: 0.0,
            image_tokens: default_image_tokens(),
            tokenizer: Tokenizer::Auto,
            provider: Provider::Openai,
            structured: Default::default(),
            spawn: false,
            model_path: None,
            engine: Default::default(),
            limiter: LimiterConfig::default(),
        }
    }

    /// The endpoint base: configured, else `$OPENAI_BASE_URL`, else OpenAI's. (A spawned
    /// engine's address is only known once it runs: see [`super::engine::LocalEngine`].)
    /// With `base_url_env`, its variable's value (`${VAR}` when unset: [`Self::endpoint`]
    /// is the checked form).
    pub fn resolved_base_url(&self) -> String {
        if let Some(var) = &self.base_url_env {
            return std::env::var(var)
                .ok()
                .filter(|s| !s.is_empty())
                .unwrap_or_else(|| format!("${{{var}}}"))
                .trim_end_matches('/')
                .to_string();
        }
        self.base_url
            .clone()
            .or_else(|| std::env::var("OPENAI_BASE_URL").ok().filter(|s| !s.is_empty()))
            .unwrap_or_else(|| OPENAI_BASE_URL.to_string())
            .trim_end_matches('/')
            .to_string()
    }

    /// The endpoint base to call, checked: an unset `base_url_env` variable, or one that is
    /// not an http(s) URL, is an error naming the variable and the field (`key`: the model key).
    pub fn endpoint(&self, key: &str) -> Result<String, String> {
        let Some(var) = &self.base_url_env else {
            return Ok(self.resolved_base_url());
        };
        let field = format!("llm.models.{key}.base_url_env");
        match std::env::var(var).ok().filter(|s| !s.trim().is_empty()) {
            None => Err(format!(
                "model `{key}`: environment variable {var} ({field}) is not set: set it to the base URL of the OpenAI-compatible server (e.g. vLLM) serving {}, e.g. http://127.0.0.1:8000/v1",
                self.model
            )),
            Some(url) if !reqwest::Url::parse(&url).is_ok_and(|u| matches!(u.scheme(), "http" | "https")) => Err(format!(
                "model `{key}`: environment variable {var} ({field}) holds `{}`, not an http(s) URL",
                crate::redact::mask_url(&url)
            )),
            Some(url) => Ok(url.trim_end_matches('/').to_string()),
        }
    }

    /// The name of the variable holding the key: configured, else `OPENAI_API_KEY` when the
    /// model talks to OpenAI's defaults (as OpenAI's SDKs do), else none.
    /// A spawned engine needs no key.
    pub fn resolved_key_env(&self) -> Option<String> {
        match (&self.api_key_env, &self.base_url) {
            (Some(k), _) => Some(k.clone()),
            (None, None) if !self.spawn && self.base_url_env.is_none() => Some("OPENAI_API_KEY".to_string()),
            (None, _) => None,
        }
    }

    /// What the run manifest says of this model: stable across runs (a spawned engine's
    /// port is not, so its model file stands for it).
    pub fn describe(&self) -> serde_json::Value {
        if self.spawn {
            serde_json::json!({"model": self.model, "provider": self.provider.name(), "spawn": true,
                "model_path": self.model_path.as_ref().map(|p| p.display().to_string())})
        } else {
            serde_json::json!({"model": self.model, "base_url": crate::redact::mask_url(&self.resolved_base_url())})
        }
    }

    /// This model as it may be stored or shown: a key inside `base_url` (userinfo or query)
    /// masked.
    pub fn redacted(&self) -> ModelConfig {
        let mut m = self.clone();
        m.base_url = m.base_url.as_deref().map(crate::redact::mask_url);
        m
    }

    /// Cost in dollars of a call with this usage.
    pub fn cost_usd(&self, prompt: u64, cached: u64, completion: u64) -> f64 {
        let uncached = prompt.saturating_sub(cached) as f64;
        (uncached * self.price_input_per_mtok
            + cached as f64 * self.price_cached_input_per_mtok
            + completion as f64 * self.price_output_per_mtok)
            / 1e6
    }
}

/// How calls are retried. Two budgets: answers 429 `rate_limit_exceeded` ("later") are
/// retried for up to `rate_limit_budget_s` seconds per call, counted from the call's first
/// 429, and do not count against `max_attempts`; every other retryable failure (5xx,
/// timeouts, connection errors, truncated or malformed bodies) does, up to `max_attempts`.
#[derive(Debug, Clone, Copy, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct RetryConfig {
    #[serde(default = "default_attempts")]
    pub max_attempts: u32,
    #[serde(default = "default_base_delay")]
    pub base_delay_ms: u64,
    #[serde(default = "default_max_delay")]
    pub max_delay_ms: u64,
    /// How long one call keeps retrying answers 429, from its first 429 (default 600 s).
    #[serde(default = "default_rate_limit_budget")]
    pub rate_limit_budget_s: f64,
}

fn default_attempts() -> u32 {
    6
}
fn default_base_delay() -> u64 {
    250
}
fn default_max_delay() -> u64 {
    20_000
}
/// Ten minutes: providers' per-minute windows reset several times over, and an unattended
/// run rides out a busy spell instead of failing its episodes.
fn default_rate_limit_budget() -> f64 {
    600.0
}

impl Default for RetryConfig {
    fn default() -> Self {
        RetryConfig {
            max_attempts: default_attempts(),
            base_delay_ms: default_base_delay(),
            max_delay_ms: default_max_delay(),
            rate_limit_budget_s: default_rate_limit_budget(),
        }
    }
}

#[derive(Debug, Clone, Copy, Deserialize, Serialize, PartialEq, Eq, Default)]
#[serde(rename_all = "kebab-case")]
pub enum CacheMode {
    Off,
    Read,
    #[default]
    ReadWrite,
}

#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct CacheConfig {
    #[serde(default)]
    pub mode: CacheMode,
    #[serde(default = "default_cache_dir")]
    pub dir: PathBuf,
}

fn default_cache_dir() -> PathBuf {
    PathBuf::from("cache/llm")
}

impl Default for CacheConfig {
    fn default() -> Self {
        CacheConfig {
            mode: CacheMode::default(),
            dir: default_cache_dir(),
        }
    }
}

impl LlmConfig {
    /// This section as it may be stored (a run's manifest) or shown: keys inside base URLs
    /// masked. Not for making calls.
    pub fn redacted(&self) -> LlmConfig {
        let mut c = self.clone();
        for m in c.models.values_mut() {
            *m = m.redacted();
        }
        c
    }

    /// Check every value; `path` names the file in errors.
    pub fn validate(&self, path: &Path) -> Result<(), ConfigError> {
        let bad = |field: String, expected: &str| ConfigError::Field {
            path: path.to_path_buf(),
            field,
            expected: expected.to_string(),
        };
        for (key, m) in &self.models {
            let f = |name: &str| format!("llm.models.{key}.{name}");
            if m.model.trim().is_empty() {
                return Err(bad(f("model"), "a non-empty model name"));
            }
            if let Some(url) = &m.base_url {
                let ok = reqwest::Url::parse(url).is_ok_and(|u| matches!(u.scheme(), "http" | "https"));
                if !ok {
                    return Err(bad(
                        f("base_url"),
                        &format!("an http(s) URL, found `{}`", crate::redact::mask_url(url)),
                    ));
                }
            }
            if let Some(v) = &m.base_url_env {
                if m.base_url.is_some() || m.spawn {
                    return Err(bad(
                        f("base_url_env"),
                        "no base_url_env together with base_url or spawn = true (one says where the model is)",
                    ));
                }
                if v.is_empty() || v.contains(char::is_whitespace) || v.contains("://") {
                    return Err(bad(
                        f("base_url_env"),
                        "the NAME of an environment variable holding the URL (not the URL itself)",
                    ));
                }
            }
            if let Some(k) = &m.api_key_env {
                if k.is_empty() || k.contains(char::is_whitespace) || k.starts_with("sk-") {
                    return Err(bad(
                        f("api_key_env"),
                        "the NAME of an environment variable (never the key itself)",
                    ));
                }
            }
            if !(0.0..=2.0).contains(&m.temperature) {
                return Err(bad(f("temperature"), "a number in [0, 2]"));
            }
            if m.max_tokens == 0 {
                return Err(bad(f("max_tokens"), "a positive integer"));
            }
            if !(m.timeout_s > 0.0 && m.timeout_s.is_finite()) {
                return Err(bad(f("timeout_s"), "a positive number of seconds"));
            }
            if m.rpm == Some(0) {
                return Err(bad(f("rpm"), "a positive integer (omit it for no limit)"));
            }
            if m.tpm == Some(0) {
                return Err(bad(f("tpm"), "a positive integer (omit it for no limit)"));
            }
            if m.max_in_flight == 0 {
                return Err(bad(f("max_in_flight"), "a positive integer"));
            }
            if m.limiter.backend == LimiterBackend::Redis {
                if let Some(url) = &m.limiter.url {
                    match reqwest::Url::parse(url) {
                        Ok(u) if matches!(u.scheme(), "redis" | "redis+unix" | "unix") => {
                            if u.password().is_some() {
                                return Err(bad(f("limiter.url"), "a URL without a password (name a variable holding the full URL in limiter.url_env)"));
                            }
                        }
                        _ => {
                            return Err(bad(
                                f("limiter.url"),
                                "a redis:// or redis+unix:// URL, e.g. redis://127.0.0.1:6379/ (TLS is not built in)",
                            ))
                        }
                    }
                }
                if let Some(k) = &m.limiter.url_env {
                    if k.is_empty() || k.contains(char::is_whitespace) || k.contains("://") {
                        return Err(bad(
                            f("limiter.url_env"),
                            "the NAME of an environment variable holding the Redis URL",
                        ));
                    }
                }
                if m.limiter.key.is_empty() || m.limiter.key.contains(char::is_whitespace) {
                    return Err(bad(f("limiter.key"), "a non-empty key prefix without spaces"));
                }
                if !(m.limiter.max_outage_s >= 0.0 && m.limiter.max_outage_s.is_finite()) {
                    return Err(bad(f("limiter.max_outage_s"), "a non-negative number of seconds"));
                }
                if m.rpm.is_none() && m.tpm.is_none() {
                    return Err(bad(
                        f("limiter"),
                        "rpm and/or tpm to share (a shared limiter without limits limits nothing)",
                    ));
                }
            } else if m.limiter != LimiterConfig::default() {
                return Err(bad(
                    f("limiter.backend"),
                    "\"redis\" when url, url_env, key or max_outage_s are given",
                ));
            }
            if m.spawn {
                if m.provider != Provider::LlamaServer {
                    return Err(bad(
                        f("spawn"),
                        &format!(
                            "spawn = true only with provider = \"llama-server\" (found provider = \"{}\")",
                            m.provider.name()
                        ),
                    ));
                }
                if m.model_path.is_none() {
                    return Err(bad(
                        f("model_path"),
                        "the GGUF file the spawned llama-server loads (spawn = true)",
                    ));
                }
                if m.base_url.is_some() {
                    return Err(bad(f("base_url"), "no base_url with spawn = true (the engine gets a free loopback port); set spawn = false to use an engine at base_url"));
                }
            }
            m.engine
                .validate(&f("engine"))
                .map_err(|(field, expected)| bad(field, &expected))?;
            if m.structured == super::structured::StructuredMode::VllmGuided && m.provider != Provider::Vllm {
                return Err(bad(
                    f("structured"),
                    &format!("\"json_schema\" or \"off\" for provider = \"{}\" (\"vllm_guided\" is vLLM's own `guided_json`)", m.provider.name()),
                ));
            }
            for (name, v) in [
                ("price_input_per_mtok", m.price_input_per_mtok),
                ("price_cached_input_per_mtok", m.price_cached_input_per_mtok),
                ("price_output_per_mtok", m.price_output_per_mtok),
            ] {
                if !(v >= 0.0 && v.is_finite()) {
                    return Err(bad(f(name), "a non-negative price in dollars per million tokens"));
                }
            }
        }
        // Keys calling the same model at the same endpoint share one limiter (the provider
        // counts them together), so they must agree on it.
        let mut seen: BTreeMap<(Option<&str>, &str), &str> = BTreeMap::new();
        for (key, m) in &self.models {
            match seen.get(&(m.base_url.as_deref(), m.model.as_str())) {
                Some(first) => {
                    let f = &self.models[*first];
                    if (f.rpm, f.tpm, &f.limiter) != (m.rpm, m.tpm, &m.limiter) {
                        return Err(bad(
                            format!("llm.models.{key}.rpm"),
                            &format!("the same rpm, tpm and limiter as llm.models.{first}, which calls `{}` at the same endpoint (the provider counts both against one limit)", m.model),
                        ));
                    }
                }
                None => {
                    seen.insert((m.base_url.as_deref(), m.model.as_str()), key);
                }
            }
        }
        for (role, key) in &self.roles {
            if !self.models.contains_key(key) {
                let known: Vec<&str> = self.models.keys().map(String::as_str).collect();
                return Err(bad(
                    format!("llm.roles.{role}"),
                    &format!("one of the model keys [{}], found `{key}`", known.join(", ")),
                ));
            }
        }
        if self.retry.max_attempts == 0 {
            return Err(bad("llm.retry.max_attempts".into(), "at least 1"));
        }
        if self.retry.base_delay_ms > self.retry.max_delay_ms {
            return Err(bad("llm.retry.base_delay_ms".into(), "at most llm.retry.max_delay_ms"));
        }
        let budget = self.retry.rate_limit_budget_s;
        if !(budget >= 0.0 && budget.is_finite()) {
            return Err(bad(
                "llm.retry.rate_limit_budget_s".into(),
                "a non-negative number of seconds (how long one call keeps retrying answers 429)",
            ));
        }
        if let Some(v) = self.max_usd {
            if !(v >= 0.0 && v.is_finite()) {
                return Err(bad("llm.max_usd".into(), "a non-negative number of dollars"));
            }
        }
        Ok(())
    }

    /// The model key a role uses: `roles[role]`, else a model named like the role.
    pub fn model_for_role<'a>(&'a self, role: &str) -> Option<&'a str> {
        self.roles
            .get(role)
            .map(String::as_str)
            .or_else(|| self.models.get_key_value(role).map(|(k, _)| k.as_str()))
    }
}
