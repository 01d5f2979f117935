//! Step 5: the target phrase the LLM extracts from the instruction (`Target: …`, or in
//! structured-output mode the JSON object of [`schema`], `{"target": "..."}`).

use crate::llm::structured::{self, ReplySchema};

/// The reply schema of structured mode.
pub fn schema() -> ReplySchema {
    ReplySchema::new("target", structured::object(&[("target", structured::string(60))]))
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("expected `Target: <object>`: {0}")]
pub struct TargetError(pub String);

pub fn parse(reply: &str) -> Result<String, TargetError> {
    if let Some(obj) = structured::json_object(reply) {
        let m = obj.map_err(TargetError)?;
        structured::only_fields(&m, &["target"]).map_err(TargetError)?;
        let t = structured::field_str(&m, "target")
            .map_err(TargetError)?
            .trim()
            .trim_matches(['"', '\'', '.'])
            .trim();
        return if t.is_empty() {
            Err(TargetError("`target` is empty".into()))
        } else {
            Ok(t.to_string())
        };
    }
    for line in reply.lines() {
        let l = line.trim().trim_matches('*').trim();
        if l.len() >= 6 && l[..6].eq_ignore_ascii_case("target") {
            let t = l[6..].trim_start_matches(|c: char| c == '*' || c == ':' || c.is_whitespace());
            let t = t.trim_matches(|c: char| matches!(c, '*' | '"' | '\'' | '.') || c.is_whitespace());
            if !t.is_empty() {
                return Ok(t.to_string());
            }
        }
    }
    Err(TargetError(reply.chars().take(200).collect()))
}
