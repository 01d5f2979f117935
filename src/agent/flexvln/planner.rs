//! Step 2: reading the planner's answer, strictly.
//!
//! The answer is either `Finished!` or the three labelled parts
//! `Thought: … / Direction: … / Guidance: …` (labels case-insensitive, optionally in
//! Markdown bold). Direction must name one of the four views. The guidance is split into
//! clauses at `,` `;` `.` and the words `and` / `then`; every clause must begin with a phrase
//! of the action space. Anything else is a [`PlanError`] whose message goes back to the
//! model when the caller re-asks.

use serde::Serialize;

use crate::env::geometry::Sector;

/// The action space: the only phrases a guidance may use to start a clause. Longer phrases
/// come first so that `turn left at` is matched before `turn left`.
pub const ACTION_SPACE: &[&str] = &[
    "go downstairs",
    "go upstairs",
    "go forward",
    "go through",
    "go past",
    "turn around",
    "turn left at",
    "turn right at",
    "turn left",
    "turn right",
    "go to",
    "go into",
    "go out of",
    "stop",
];

#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum PlannerOutput {
    Step { thought: String, direction: Sector, guidance: String },
    Finished { thought: Option<String> },
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PlanError {
    #[error("missing `{0}:` line")]
    Missing(&'static str),
    #[error("`Direction: {0}` is not one of Front, Right, Back, Left")]
    Direction(String),
    #[error("the guidance is empty")]
    EmptyGuidance,
    #[error("guidance clause `{clause}` does not start with an action phrase from the action space ({})", ACTION_SPACE.join(", "))]
    OutsideActionSpace { clause: String },
}

/// Parse a planner answer. With `check_actions` false (the "w/o action space" ablation) the
/// guidance is accepted whatever its verbs.
pub fn parse(reply: &str, check_actions: bool) -> Result<PlannerOutput, PlanError> {
    let thought = field(reply, "thought");
    let direction = field(reply, "direction");
    let guidance = field(reply, "guidance");
    let finished = reply.lines().any(|l| clean(l).trim_end_matches('.').eq_ignore_ascii_case("finished!"))
        || guidance.as_deref().is_some_and(|g| g.trim().eq_ignore_ascii_case("finished!"))
        || reply.trim().eq_ignore_ascii_case("finished!");
    if finished && direction.is_none() {
        return Ok(PlannerOutput::Finished { thought });
    }
    let direction = direction.ok_or(PlanError::Missing("Direction"))?;
    let guidance = guidance.ok_or(PlanError::Missing("Guidance"))?;
    let thought = thought.ok_or(PlanError::Missing("Thought"))?;
    let sector = parse_direction(&direction).ok_or_else(|| PlanError::Direction(direction.clone()))?;
    if guidance.trim().eq_ignore_ascii_case("finished!") {
        return Ok(PlannerOutput::Finished { thought: Some(thought) });
    }
    if guidance.trim().is_empty() {
        return Err(PlanError::EmptyGuidance);
    }
    if check_actions {
        check_action_space(&guidance)?;
    }
    Ok(PlannerOutput::Step { thought, direction: sector, guidance: guidance.trim().to_string() })
}

fn clean(line: &str) -> &str {
    line.trim().trim_matches('*').trim_matches('#').trim()
}

/// The text after `label:` on its line, and following lines until the next label.
fn field(reply: &str, label: &str) -> Option<String> {
    let labels = ["thought", "direction", "guidance"];
    let mut out: Option<String> = None;
    for line in reply.lines() {
        let l = clean(line);
        let lower = l.to_ascii_lowercase();
        let starts = labels.iter().find(|lab| {
            lower.starts_with(*lab) && lower[lab.len()..].trim_start_matches('*').trim_start().starts_with(':')
        });
        match (starts, &mut out) {
            (Some(lab), _) if *lab == label => {
                let rest = &l[lab.len()..];
                let rest = rest.trim_start_matches('*').trim_start();
                let rest = rest.strip_prefix(':').unwrap_or(rest).trim().trim_matches('*').trim();
                out = Some(rest.to_string());
            }
            (Some(_), Some(_)) => break,
            (None, Some(_)) if l.trim_end_matches('.').eq_ignore_ascii_case("finished!") => break,
            (None, Some(acc)) if !l.is_empty() => {
                acc.push(' ');
                acc.push_str(l);
            }
            _ => {}
        }
    }
    out
}

/// Front / Right / Back / Left, with common synonyms.
pub fn parse_direction(s: &str) -> Option<Sector> {
    let w = s.trim().trim_end_matches('.').to_ascii_lowercase();
    let w = w.split_whitespace().next().unwrap_or("");
    match w {
        "front" | "forward" | "ahead" => Some(Sector::Front),
        "right" => Some(Sector::Right),
        "back" | "backward" | "backwards" | "behind" => Some(Sector::Back),
        "left" => Some(Sector::Left),
        _ => None,
    }
}

/// Every clause of the guidance must begin with an action phrase.
pub fn check_action_space(guidance: &str) -> Result<(), PlanError> {
    for clause in clauses(guidance) {
        let lower = clause.to_ascii_lowercase();
        let ok = ACTION_SPACE.iter().any(|p| {
            lower.strip_prefix(p).is_some_and(|rest| rest.is_empty() || rest.starts_with(' '))
        });
        if !ok {
            return Err(PlanError::OutsideActionSpace { clause });
        }
    }
    Ok(())
}

/// Words that start a new instruction when they follow `,`, `and` or `then` — the action
/// space's own first words and the verbs models use instead of them. A connective followed by
/// anything else joins a list (`go past the table and chairs`).
const VERBS: &[&str] = &[
    "go", "turn", "stop", "walk", "move", "head", "enter", "exit", "proceed", "continue", "climb", "take", "pass",
    "follow", "find", "approach", "cross", "open", "pick", "look", "face", "wait", "descend", "ascend", "keep",
    "make", "navigate", "step", "leave", "run", "travel", "reach", "return", "come", "use", "locate", "search",
    "explore", "check", "stand", "remain", "stay",
];

/// Split a guidance into clauses: always at `.`, `;`, `!`; at `,`, `and`, `then` when the next
/// word starts an instruction (see `VERBS`).
pub fn clauses(guidance: &str) -> Vec<String> {
    let mut out = Vec::new();
    for sentence in guidance.split(['.', ';', '!']) {
        let spaced = sentence.replace(',', " , ");
        let words: Vec<&str> = spaced.split_whitespace().collect();
        let mut current: Vec<&str> = Vec::new();
        let mut i = 0;
        while i < words.len() {
            let w = words[i].to_ascii_lowercase();
            if w == "," || w == "and" || w == "then" {
                // Skip a run of connectives ("and then", ", and").
                let mut j = i;
                while j < words.len() && matches!(words[j].to_ascii_lowercase().as_str(), "," | "and" | "then") {
                    j += 1;
                }
                let next_is_verb = words.get(j).is_some_and(|n| VERBS.contains(&n.to_ascii_lowercase().as_str()));
                if next_is_verb || current.is_empty() {
                    if !current.is_empty() {
                        out.push(current.join(" "));
                        current.clear();
                    }
                } else {
                    current.extend(words[i..j].iter().filter(|x| **x != ","));
                }
                i = j;
                continue;
            }
            current.push(words[i]);
            i += 1;
        }
        if !current.is_empty() {
            out.push(current.join(" "));
        }
    }
    out
}
