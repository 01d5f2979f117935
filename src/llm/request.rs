//! What callers send to the gateway and what they get back.

use serde::Serialize;
use serde_json::{json, Value};
use std::sync::Arc;
use std::time::Duration;

use base64::Engine;
use sha2::{Digest, Sha256};

/// A part of a message: text, or an image (sent as a base64 data URL).
#[derive(Debug, Clone, PartialEq)]
pub enum Part {
    Text(String),
    Image { mime: String, data: Arc<Vec<u8>> },
}

impl Part {
    /// The SHA-256 of an image's bytes (what the cache key uses instead of the bytes).
    pub fn image_hash(data: &[u8]) -> String {
        hex::encode(Sha256::digest(data))
    }
}

#[derive(Debug, Clone, PartialEq)]
pub struct Message {
    pub role: String,
    pub content: Vec<Part>,
}

impl Message {
    pub fn system(text: impl Into<String>) -> Message {
        Message {
            role: "system".into(),
            content: vec![Part::Text(text.into())],
        }
    }
    pub fn user(text: impl Into<String>) -> Message {
        Message {
            role: "user".into(),
            content: vec![Part::Text(text.into())],
        }
    }
    pub fn assistant(text: impl Into<String>) -> Message {
        Message {
            role: "assistant".into(),
            content: vec![Part::Text(text.into())],
        }
    }

    /// The OpenAI wire form: a plain string for a single text part, else a parts list.
    pub fn to_wire(&self) -> Value {
        let content = match self.content.as_slice() {
            [Part::Text(t)] => Value::String(t.clone()),
            parts => Value::Array(
                parts
                    .iter()
                    .map(|p| match p {
                        Part::Text(t) => json!({"type": "text", "text": t}),
                        Part::Image { mime, data } => json!({
                            "type": "image_url",
                            "image_url": {"url": format!("data:{mime};base64,{}", base64::engine::general_purpose::STANDARD.encode(data.as_slice()))}
                        }),
                    })
                    .collect(),
            ),
        };
        json!({"role": self.role, "content": content})
    }

    /// The cache form: images replaced by their content hash.
    pub fn to_canonical(&self) -> Value {
        let parts: Vec<Value> = self
            .content
            .iter()
            .map(|p| match p {
                Part::Text(t) => json!({"text": t}),
                Part::Image { mime, data } => json!({"image": {"mime": mime, "sha256": Part::image_hash(data)}}),
            })
            .collect();
        json!({"role": self.role, "content": parts})
    }
}

/// One chat call. `model` is a model key of the config (see [`super::config::LlmConfig`]).
#[derive(Debug, Clone, PartialEq)]
pub struct ChatRequest {
    pub model: String,
    /// What the call is for: `planner`, `verifier`, `arbiter`, `locator`, `perception`, ...
    pub role: String,
    /// An opaque tag the ledger groups calls by (the agents put the episode id here). The
    /// gateway never reads it: it is not part of the cache key, and nothing else depends on it.
    pub episode_id: Option<String>,
    pub messages: Vec<Message>,
    /// OpenAI `response_format` (e.g. `{"type": "json_schema", ...}`), passed through.
    pub response_format: Option<Value>,
    /// The JSON schema the reply must follow, written by the gateway in the form the model's
    /// `structured` setting names (nothing when it is `off`).
    pub schema: Option<super::structured::ReplySchema>,
    /// Hash of the prompt template(s) the messages were made from (part of the cache key).
    pub prompt_hash: Option<String>,
    /// Distinguishes repeated samples of one request when temperature > 0.
    pub sample_index: u32,
    /// How many times the caller has re-asked after an unparseable reply (0 = first ask).
    pub reask: u32,
    pub temperature: Option<f64>,
    pub max_tokens: Option<u32>,
}

impl ChatRequest {
    pub fn new(model: impl Into<String>, role: impl Into<String>, messages: Vec<Message>) -> ChatRequest {
        ChatRequest {
            model: model.into(),
            role: role.into(),
            episode_id: None,
            messages,
            response_format: None,
            schema: None,
            prompt_hash: None,
            sample_index: 0,
            reask: 0,
            temperature: None,
            max_tokens: None,
        }
    }

    pub fn with_episode(mut self, id: impl Into<String>) -> Self {
        self.episode_id = Some(id.into());
        self
    }
}

/// Token counts of a call.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, serde::Deserialize)]
pub struct Usage {
    pub prompt_tokens: u64,
    pub completion_tokens: u64,
    pub cached_tokens: u64,
}

impl Usage {
    pub fn total(&self) -> u64 {
        self.prompt_tokens + self.completion_tokens
    }
}

/// The answer to a [`ChatRequest`].
#[derive(Debug, Clone, PartialEq)]
pub struct ChatReply {
    pub content: String,
    pub usage: Usage,
    pub cache_hit: bool,
    /// HTTP attempts made (0 for a cache hit).
    pub attempts: u32,
    pub queue_wait: Duration,
    pub latency: Duration,
    pub cost_usd: f64,
}
