//! NavGPT's history summariser: after each move, an LLM updates the navigation history with
//! the action just taken and the new observation (`navgpt_summary` in `[llm.roles]`,
//! prompts `prompts/navgpt/summary_system.txt` and `summary_user.txt`). The summary is
//! what the scratchpad shows for that step from then on, so the prompt stays short however
//! long the walk.
//!
//! The reply is `History: <the updated history>` (the label may be left out) or, in
//! structured mode, `{"history": "..."}`; an empty one is re-asked, and so is one that only
//! repeats the format's placeholder (`<the updated history>`, any `<…>` alone): SmolLM2
//! wrote that every time, it parsed as a history, and the history never grew. (The JSON
//! prompt names the field instead of showing a placeholder: with one, SmolLM2 under the
//! grammar copied it even when re-asked.) A summary longer than `navgpt.summary_chars` is
//! cut at a word.
//!
//! With `navgpt.history = "template"` (the public code's default) no LLM is asked: the
//! step's summary is [`template`], the move and the new viewpoint's position in a fixed
//! sentence.

use crate::agents::flexvln::ask::{Question, Role};
use crate::llm::structured::{self, ReplySchema};
use crate::prompts::{PromptError, PromptSet};

/// The role that summarises the history.
#[derive(Debug, Clone)]
pub struct Summariser {
    pub max_reasks: u32,
    pub max_chars: usize,
}

/// What the summariser is told.
pub struct SummaryInput<'a> {
    /// The history so far (the previous summary).
    pub history: &'a str,
    /// The move just made ([`super::observe::action_text`]).
    pub action: &'a str,
    /// The full observation at the new viewpoint.
    pub observation: &'a str,
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SummaryError {
    #[error("the history is empty: write the updated history after `History:`")]
    Empty,
    #[error(
        "the history is the reply format's placeholder `{0}`, not a history: write what the agent has done and seen"
    )]
    Placeholder(String),
    #[error("the JSON reply does not follow the schema: {0}")]
    Json(String),
}

impl Role for Summariser {
    const NAME: &'static str = "navgpt_summary";
    type Input<'a> = SummaryInput<'a>;
    type Output = String;

    fn question(
        &self,
        prompts: &PromptSet,
        structured: bool,
        input: SummaryInput<'_>,
    ) -> Result<Question, PromptError> {
        let user = prompts.render(
            "navgpt/summary_user",
            &[
                ("history", input.history),
                ("action", input.action),
                ("observation", input.observation),
            ],
        )?;
        Question::from_files(
            prompts,
            structured,
            "navgpt/summary_system",
            "navgpt/summary_user",
            user,
        )
    }

    fn schema(&self) -> Option<ReplySchema> {
        Some(schema(self.max_chars))
    }

    fn parse(&self, reply: &str) -> Result<String, String> {
        parse(reply, self.max_chars).map_err(|e| e.to_string())
    }

    fn max_reasks(&self) -> u32 {
        self.max_reasks
    }
}

/// `{"history": "..."}`, at most `max_chars` characters.
pub fn schema(max_chars: usize) -> ReplySchema {
    ReplySchema::new(
        "navgpt_summary",
        structured::object(&[("history", structured::string(max_chars))]),
    )
}

/// Read a summary (see the module docs).
pub fn parse(reply: &str, max_chars: usize) -> Result<String, SummaryError> {
    let text = match structured::json_object(reply) {
        Some(obj) => {
            let m = obj.map_err(SummaryError::Json)?;
            structured::only_fields(&m, &["history"]).map_err(SummaryError::Json)?;
            structured::field_str(&m, "history")
                .map_err(SummaryError::Json)?
                .to_string()
        }
        None => {
            let t = reply.trim().trim_start_matches(['*', '#']).trim_start();
            // ASCII lowercasing keeps byte offsets.
            let lower = t.to_ascii_lowercase();
            let t = match lower.strip_prefix("history").map(|r| r.trim_start_matches(['*', ' '])) {
                // `lower` and `t` have the same length: the colon sits at the same offset.
                Some(r) if r.starts_with(':') => &t[t.len() - r.len() + 1..],
                _ => t,
            };
            t.to_string()
        }
    };
    let one = text.split_whitespace().collect::<Vec<_>>().join(" ");
    let one = one.trim_matches('*').trim();
    if one.is_empty() {
        return Err(SummaryError::Empty);
    }
    if is_placeholder(one) {
        return Err(SummaryError::Placeholder(cut(one, 60)));
    }
    Ok(cut(one, max_chars))
}

/// Whether `s` is nothing but a format placeholder: one `<…>` span (quotes around it
/// allowed) with no other `<` or `>` inside, such as `<the updated history>`.
pub fn is_placeholder(s: &str) -> bool {
    let t = s.trim().trim_matches(['"', '\'', '`']).trim();
    match t.strip_prefix('<').and_then(|r| r.strip_suffix('>')) {
        Some(inner) => !inner.contains(['<', '>']),
        None => false,
    }
}

/// At most `max` characters, cut at the last space before the limit when there is one.
pub fn cut(s: &str, max: usize) -> String {
    if s.chars().count() <= max {
        return s.to_string();
    }
    let end = s.char_indices().nth(max).map(|(i, _)| i).unwrap_or(s.len());
    let head = &s[..end];
    let head = match head.rfind(' ') {
        Some(i) if i > 0 => &head[..i],
        _ => head,
    };
    format!("{}…", head.trim_end())
}

/// The summary of a step without an LLM: the move, then where it led.
pub fn template(action: &str, position: Option<&str>, objects: &[String]) -> String {
    let there = match (position, objects) {
        (Some(p), _) => format!(" It is {}.", p.trim().trim_end_matches('.')),
        (None, []) => String::new(),
        (None, o) => format!(
            " Objects around: {}.",
            o.iter().take(6).cloned().collect::<Vec<_>>().join(", ")
        ),
    };
    format!("{action}{there}")
}
