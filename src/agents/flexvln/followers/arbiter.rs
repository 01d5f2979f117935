//! Step 4, when the followers disagree: a multiple-choice question over the candidate moves
//! (trajectory description #2), answered with one letter; in structured-output mode with the
//! JSON object of [`schema`], `{"answer": "B"}`, whose enum holds only the options' letters.

use crate::agents::flexvln::ask::{Question, Role};
use crate::agents::flexvln::describe::{letter, MoveText};
use crate::llm::structured::{self, ReplySchema};
use crate::prompts::{PromptError, PromptSet};

/// The reply schema for `n` options: one of their letters.
pub fn schema(n: usize) -> ReplySchema {
    let letters: Vec<String> = (0..n.max(1)).map(|i| letter(i).to_string()).collect();
    let refs: Vec<&str> = letters.iter().map(String::as_str).collect();
    ReplySchema::new("choice", structured::object(&[("answer", structured::one_of(&refs))]))
}

/// The options block: `(A) Turn left to the sofa, facing toward a living room.` per line.
pub fn options(candidates: &[MoveText]) -> String {
    candidates
        .iter()
        .enumerate()
        .map(|(i, c)| format!("({}) {}.", letter(i), c.text.trim_end_matches('.')))
        .collect::<Vec<_>>()
        .join("\n")
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("expected one option letter between A and {last}, got `{reply}`")]
pub struct ChoiceError {
    pub last: char,
    pub reply: String,
}

/// The chosen option's index. Accepts `B`, `(B)`, `B.`, `Answer: B`, `**B**`, `Option B`,
/// and a reply that repeats the option's text; rejects anything ambiguous.
pub fn parse(reply: &str, candidates: &[MoveText]) -> Result<usize, ChoiceError> {
    let n = candidates.len();
    let err = || ChoiceError {
        last: letter(n.saturating_sub(1)),
        reply: reply.chars().take(200).collect(),
    };
    if n == 0 {
        return Err(err());
    }
    if let Some(obj) = structured::json_object(reply) {
        // Exactly {"answer": "<letter>"}, the letter one of the options'.
        let answer = obj
            .ok()
            .filter(|m| structured::only_fields(m, &["answer"]).is_ok())
            .and_then(|m| {
                m.get("answer")
                    .and_then(|a| a.as_str())
                    .map(|a| a.trim().to_ascii_uppercase())
            });
        return match answer.as_deref().map(str::as_bytes) {
            Some(&[c]) if c.is_ascii_uppercase() && usize::from(c - b'A') < n => Ok(usize::from(c - b'A')),
            _ => Err(err()),
        };
    }
    let t = reply.trim();
    let stripped = t
        .trim_start_matches(|c: char| c == '*' || c.is_whitespace())
        .trim_start_matches("Answer:")
        .trim_start_matches("answer:")
        .trim_start_matches("Option")
        .trim_start_matches("option")
        .trim();
    let body = stripped.trim_start_matches(['(', '*', '[']);
    let token: String = body.chars().take_while(|c| c.is_ascii_alphabetic()).collect();
    // A lone letter, ended by the reply or by punctuation (`B`, `B)`, `B.`, `B:`), not a
    // one-letter word such as "I pick ...".
    let delimited = body[token.len()..].chars().next().is_none_or(|c| ")].:*,".contains(c));
    if token.len() == 1 && delimited {
        let c = token.chars().next().unwrap_or(' ').to_ascii_uppercase();
        let i = (c as u8).wrapping_sub(b'A') as usize;
        if i < n {
            return Ok(i);
        }
        return Err(err());
    }
    // The model wrote the option out instead of its letter.
    let lower = t.to_ascii_lowercase();
    let hits: Vec<usize> = candidates
        .iter()
        .enumerate()
        .filter(|(_, c)| lower.contains(&c.text.trim_end_matches('.').to_ascii_lowercase()))
        .map(|(i, _)| i)
        .collect();
    match hits.as_slice() {
        [one] => Ok(*one),
        _ => Err(err()),
    }
}

/// The arbiter role for one disagreement: its options are the followers' distinct choices,
/// described (the stop option as `Stop here`).
#[derive(Debug, Clone)]
pub struct Arbiter {
    max_reasks: u32,
    options: Vec<MoveText>,
}

impl Arbiter {
    pub fn new(max_reasks: u32, options: Vec<MoveText>) -> Arbiter {
        Arbiter { max_reasks, options }
    }
}

impl Role for Arbiter {
    const NAME: &'static str = "arbiter";
    /// The guidance being followed and the moves made for it so far.
    type Input<'a> = (&'a str, &'a [MoveText]);
    /// The chosen option's index.
    type Output = usize;

    fn question(
        &self,
        prompts: &PromptSet,
        structured: bool,
        (guidance, done): (&str, &[MoveText]),
    ) -> Result<Question, PromptError> {
        let history = if done.is_empty() {
            "(nothing yet)".to_string()
        } else {
            done.iter()
                .map(|m| format!("- {}", m.text))
                .collect::<Vec<_>>()
                .join("\n")
        };
        let user = prompts.render(
            "arbiter/user",
            &[
                ("guidance", guidance),
                ("history", &history),
                ("options", &options(&self.options)),
            ],
        )?;
        Question::from_files(prompts, structured, "arbiter/system", "arbiter/user", user)
    }

    fn schema(&self) -> Option<ReplySchema> {
        Some(schema(self.options.len()))
    }

    fn parse(&self, reply: &str) -> Result<usize, String> {
        parse(reply, &self.options).map_err(|e| e.to_string())
    }

    fn max_reasks(&self) -> u32 {
        self.max_reasks
    }
}
