//! Step 5: the target phrase the LLM extracts from the instruction (`Target: …`).

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("expected `Target: <object>`: {0}")]
pub struct TargetError(pub String);

pub fn parse(reply: &str) -> Result<String, TargetError> {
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
