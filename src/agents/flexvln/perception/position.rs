//! The current position (`Position: <kind of place>`): inferred once per viewpoint from its
//! four views' objects (`annotations` source, `position = "llm"`), and asked as the second
//! round of the `vlm` conversation.

use super::annotations::Observation;
use crate::agents::flexvln::ask::{Question, Role};
use crate::llm::structured::{self, ReplySchema};
use crate::prompts::{PromptError, PromptSet};

/// The position role of the `annotations` source: one call per viewpoint, with an
/// orientation-independent input so that one answer serves every heading.
#[derive(Debug, Clone)]
pub struct Position;

impl Role for Position {
    const NAME: &'static str = "perception";
    /// The viewpoint's observation facing north.
    type Input<'a> = &'a Observation;
    type Output = String;

    fn question(&self, prompts: &PromptSet, structured: bool, north: &Observation) -> Result<Question, PromptError> {
        let user = prompts.render("perception/position_user", &[("views", &north.views_for_position())])?;
        Question::from_files(
            prompts,
            structured,
            "perception/position_system",
            "perception/position_user",
            user,
        )
    }

    fn schema(&self) -> Option<ReplySchema> {
        Some(schema())
    }

    fn parse(&self, reply: &str) -> Result<String, String> {
        parse(reply)
    }

    fn max_reasks(&self) -> u32 {
        1
    }
}

/// Parse `Position: <kind of place>` (the position prompts of both perception sources).
pub fn parse(s: &str) -> Result<String, String> {
    if let Some(obj) = structured::json_object(s) {
        let m = obj?;
        structured::only_fields(&m, &["position"])?;
        let p = structured::field_str(&m, "position")?
            .trim()
            .trim_end_matches('.')
            .trim();
        return if p.is_empty() {
            Err("`position` is empty".into())
        } else {
            Ok(p.to_string())
        };
    }
    for line in s.lines() {
        let l = line.trim().trim_matches('*').trim();
        if l.len() > 8 && l[..8].eq_ignore_ascii_case("position") {
            let v = l[8..]
                .trim_start_matches(|c: char| c == '*' || c == ':' || c.is_whitespace())
                .trim_matches(|c: char| c == '.' || c == '*' || c.is_whitespace());
            if !v.is_empty() {
                return Ok(v.to_string());
            }
        }
    }
    Err("expected `Position: <kind of place>`".into())
}

/// The reply schema of the position question in structured-output mode: `{"position": "..."}`.
pub fn schema() -> ReplySchema {
    ReplySchema::new("position", structured::object(&[("position", structured::string(40))]))
}
