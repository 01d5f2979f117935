//! Structured outputs: asking the backend for a reply that follows a JSON schema.
//!
//! The pipeline's callers describe the reply they want as a [`ReplySchema`] (a name and a
//! JSON schema, backend-neutral) on [`super::ChatRequest::schema`]. The gateway writes it into
//! the request in the form the model's backend understands, chosen by the model's
//! `structured` setting:
//!
//! | `structured`    | request body                                                        | backends |
//! |-----------------|---------------------------------------------------------------------|----------|
//! | `"off"`         | nothing: the prompt alone asks for the format (the paper's setting) | any      |
//! | `"json_schema"` | `response_format: {type: "json_schema", json_schema: {name, strict: true, schema}}` | OpenAI, llama.cpp `llama-server` (compiles it to a grammar), vLLM ≥ 0.6, Ollama |
//! | `"vllm_guided"` | `guided_json: schema`                                               | vLLM's own extension |
//!
//! The schemas use only what all of them accept: `object` with every property `required`
//! and `additionalProperties: false` (OpenAI's strict mode demands both), `enum`, `anyOf`
//! below the root, arrays with `minItems`/`maxItems`, and `maxLength` on strings (which bounds
//! how long a small model can ramble inside a string; stripped for OpenAI, whose strict mode
//! rejects it). llama.cpp does not show the schema to the model, so the prompts of structured
//! mode (`prompts/*/..._json.txt`) describe the JSON in words.
//!
//! A backend that ignores the schema still gets checked: replies of both modes go through
//! the same strict parsers (`crate::agents::flexvln`), with bounded re-asks.

use serde::{Deserialize, Serialize};
use serde_json::{json, Map, Value};

use super::config::Provider;

/// How a model's replies are constrained to a schema.
#[derive(Debug, Clone, Copy, Deserialize, Serialize, PartialEq, Eq, Default)]
#[serde(rename_all = "snake_case")]
pub enum StructuredMode {
    /// Free text in the format the prompt describes.
    #[default]
    Off,
    /// OpenAI's `response_format` with a JSON schema.
    JsonSchema,
    /// vLLM's `guided_json`.
    VllmGuided,
}

impl StructuredMode {
    pub fn is_on(self) -> bool {
        self != StructuredMode::Off
    }
}

/// The shape a reply must have.
#[derive(Debug, Clone, PartialEq)]
pub struct ReplySchema {
    /// `[a-zA-Z0-9_-]{1,64}` (OpenAI's rule for `json_schema.name`).
    pub name: String,
    pub schema: Value,
}

impl ReplySchema {
    pub fn new(name: &str, schema: Value) -> ReplySchema {
        ReplySchema {
            name: name.to_string(),
            schema,
        }
    }
}

/// Write `schema` into the chat request `body` in the form `mode` names. `Off` writes nothing.
pub fn apply(mode: StructuredMode, provider: Provider, body: &mut Value, schema: &ReplySchema) {
    match mode {
        StructuredMode::Off => {}
        StructuredMode::JsonSchema => {
            let s = if provider == Provider::Openai {
                without_length_bounds(&schema.schema)
            } else {
                schema.schema.clone()
            };
            body["response_format"] = json!({
                "type": "json_schema",
                "json_schema": {"name": schema.name, "strict": true, "schema": s},
            });
        }
        StructuredMode::VllmGuided => {
            body["guided_json"] = schema.schema.clone();
        }
    }
}

/// The schema without `maxLength`/`minLength` (OpenAI's strict mode refuses them).
pub fn without_length_bounds(v: &Value) -> Value {
    match v {
        Value::Object(m) => Value::Object(
            m.iter()
                .filter(|(k, _)| *k != "maxLength" && *k != "minLength")
                .map(|(k, v)| (k.clone(), without_length_bounds(v)))
                .collect(),
        ),
        Value::Array(a) => Value::Array(a.iter().map(without_length_bounds).collect()),
        other => other.clone(),
    }
}

// ---------------------------------------------------------------------------------------
// Small builders for the schemas of the pipeline's replies.

/// An object with these properties, in this order, all required, nothing else allowed.
pub fn object(props: &[(&str, Value)]) -> Value {
    let mut properties = Map::new();
    for (k, v) in props {
        properties.insert((*k).to_string(), v.clone());
    }
    json!({
        "type": "object",
        "properties": properties,
        "required": props.iter().map(|(k, _)| *k).collect::<Vec<_>>(),
        "additionalProperties": false,
    })
}

/// A string of at most `max_len` characters.
pub fn string(max_len: usize) -> Value {
    json!({"type": "string", "maxLength": max_len})
}

/// One of these strings.
pub fn one_of(values: &[&str]) -> Value {
    json!({"type": "string", "enum": values})
}

/// The JSON object a reply holds: the whole reply, or the first `{...}` block of it (some
/// backends wrap JSON in a Markdown fence or add a sentence). `None` when the reply does not
/// look like JSON at all, so that free-text parsing can take over.
pub fn json_object(reply: &str) -> Option<Result<Map<String, Value>, String>> {
    let t = reply.trim();
    let t = t
        .strip_prefix("```json")
        .or_else(|| t.strip_prefix("```"))
        .map(|r| r.trim_end_matches('`').trim())
        .unwrap_or(t);
    let start = t.find('{')?;
    // Only when the reply starts with the object (after a fence): a free-text reply that
    // mentions braces later is not JSON.
    if start != 0 {
        return None;
    }
    let end = t.rfind('}');
    let body = match end {
        Some(e) if e > start => &t[start..=e],
        _ => {
            return Some(Err(
                "the JSON object is not closed (was the reply cut off by max_tokens?)".into(),
            ))
        }
    };
    Some(match serde_json::from_str::<Value>(body) {
        Ok(Value::Object(m)) => Ok(m),
        Ok(_) => Err("expected a JSON object".into()),
        Err(e) => Err(format!("invalid JSON: {e}")),
    })
}

/// A string field of a JSON reply.
pub fn field_str<'a>(m: &'a Map<String, Value>, name: &str) -> Result<&'a str, String> {
    match m.get(name) {
        Some(Value::String(s)) => Ok(s.as_str()),
        Some(other) => Err(format!("field `{name}` must be a string, found {other}")),
        None => Err(format!("missing field `{name}`")),
    }
}

/// Fields other than `allowed` are an error (the schemas allow no extra properties).
pub fn only_fields(m: &Map<String, Value>, allowed: &[&str]) -> Result<(), String> {
    match m.keys().find(|k| !allowed.contains(&k.as_str())) {
        Some(k) => Err(format!("unexpected field `{k}` (expected {})", allowed.join(", "))),
        None => Ok(()),
    }
}
