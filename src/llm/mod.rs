//! The LLM gateway: every LLM/MLLM call of the system goes through it.
//!
//! - [`config`]: the `[llm]` section of an experiment file (models, roles, retry, cache).
//! - [`request`]: [`ChatRequest`] / [`ChatReply`], messages with text and image parts.
//! - [`tokens`]: token estimates (tiktoken for OpenAI models, a documented estimate else).
//! - [`limiter`]: per-model FIFO requests/tokens-per-minute buckets.
//! - [`concurrency`]: per-model in-flight limits, adaptive (AIMD on 429s) without rpm/tpm.
//! - [`cache`]: the content-addressed on-disk response cache.
//! - [`ledger`]: the per-call cost and latency ledger and its summaries.
//! - [`gateway`]: [`Gateway`], which puts them together with retries and error classes.
//! - [`reask`]: bounded re-asking when a reply cannot be parsed.
//! - [`structured`]: JSON-schema replies in the form each backend accepts.
//! - [`engine`]: a local `llama-server` that flexvln starts, supervises and stops.
//! - [`bench`](mod@bench): `flexvln llm bench`.
//! - [`mock`]: a loopback OpenAI-compatible server for tests, benches and dry runs.

pub mod bench;
pub mod cache;
pub mod concurrency;
pub mod config;
pub mod engine;
pub mod gateway;
pub mod ledger;
pub mod limiter;
pub mod mock;
pub mod reask;
pub mod request;
pub mod structured;
pub mod tokens;

pub use config::{LlmConfig, ModelConfig};
pub use gateway::{Gateway, GatewayOptions, LlmError};
pub use ledger::{CallRecord, Ledger, LedgerSummary};
pub use request::{ChatReply, ChatRequest, Message, Part, Usage};
