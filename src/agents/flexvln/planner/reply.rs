//! Step 2: reading the planner's answer, strictly.
//!
//! The answer is either `Finished!` or the three labelled parts
//! `Thought: … / Direction: … / Guidance: …` (labels case-insensitive, optionally in
//! Markdown bold). Direction must name one of the four views. The guidance is split into
//! clauses at `,` `;` `.` and the words `and` / `then`; every clause must begin with a phrase
//! of the action space. Anything else is a [`PlanError`] whose message goes back to the
//! model when the caller re-asks.
//!
//! In structured-output mode the reply is the JSON of [`schema`]:
//!
//! ```json
//! {"thought": "...", "plan": {"direction": "Left", "guidance": [{"action": "go to", "target": "the kitchen"}, {"action": "stop", "target": ""}]}}
//! {"thought": "...", "plan": {"finished": true}}
//! ```
//!
//! where each step's `action` is an enum of the action space, so the schema itself keeps
//! the guidance inside it (with `action_space = false`, the ablation, `action` is a free
//! string). The steps are rendered to the guidance text (`Go to the kitchen, stop.`) and the
//! result goes through the same checks as a free-text reply: a backend that ignores the
//! schema cannot slip anything past the parser.

use serde::Serialize;

use crate::env::geometry::Sector;
use crate::llm::structured::{self, ReplySchema};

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
    Step {
        thought: String,
        direction: Sector,
        guidance: String,
    },
    Finished {
        thought: Option<String>,
    },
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
    #[error("the JSON reply does not follow the schema: {0}")]
    Json(String),
}

/// The longest `thought` and step `target` the schema allows, in characters (bounds how long
/// a small model can ramble inside a string).
pub const MAX_THOUGHT: usize = 160;
pub const MAX_TARGET: usize = 60;
/// Steps in one structured guidance (the prompt asks for two or three clauses at most).
pub const MAX_STEPS: usize = 3;

/// The reply schema of structured mode (see the module docs).
pub fn schema(action_space: bool) -> ReplySchema {
    // The ablation keeps the shape and drops the constraint, as the free-text ablation drops
    // the check; its prompt lists no action phrases either (`planner::system_prompt`).
    let action = if action_space {
        structured::one_of(ACTION_SPACE)
    } else {
        structured::string(24)
    };
    let step = structured::object(&[("action", action), ("target", structured::string(MAX_TARGET))]);
    let guidance = serde_json::json!({"type": "array", "items": step, "minItems": 1, "maxItems": MAX_STEPS});
    let step = structured::object(&[
        ("direction", structured::one_of(&["Front", "Right", "Back", "Left"])),
        ("guidance", guidance),
    ]);
    let finished = structured::object(&[("finished", serde_json::json!({"type": "boolean", "enum": [true]}))]);
    ReplySchema::new(
        "planner",
        structured::object(&[
            ("thought", structured::string(MAX_THOUGHT)),
            ("plan", serde_json::json!({"anyOf": [step, finished]})),
        ]),
    )
}

/// The guidance text of structured steps: `Go to the kitchen, stop.` A target that repeats
/// its action (`go to` / `go to the kitchen`) is not doubled.
pub fn render_steps(steps: &[(String, String)]) -> String {
    let clauses: Vec<String> = steps
        .iter()
        .map(|(action, target)| {
            let action = action.trim();
            let target = target.trim().trim_end_matches(['.', ',', ';']).trim();
            let target = match target.get(..action.len()) {
                Some(head) if head.eq_ignore_ascii_case(action) => target[action.len()..].trim_start(),
                _ => target,
            };
            if target.is_empty() {
                action.to_string()
            } else {
                format!("{action} {target}")
            }
        })
        .collect();
    let mut text = clauses.join(", ");
    if let Some(first) = text.get(..1) {
        text = first.to_ascii_uppercase() + &text[1..];
    }
    if !text.is_empty() {
        text.push('.');
    }
    text
}

/// A structured reply, read into the same fields as a free-text one.
fn parse_json(m: &serde_json::Map<String, serde_json::Value>, check_actions: bool) -> Result<PlannerOutput, PlanError> {
    let j = PlanError::Json;
    structured::only_fields(m, &["thought", "plan"]).map_err(j)?;
    let thought = structured::field_str(m, "thought").map_err(j)?.trim().to_string();
    let plan = match m.get("plan") {
        Some(serde_json::Value::Object(p)) => p,
        Some(other) => return Err(j(format!("field `plan` must be an object, found {other}"))),
        None => return Err(j("missing field `plan`".into())),
    };
    if plan.contains_key("finished") {
        structured::only_fields(plan, &["finished"]).map_err(j)?;
        return match plan.get("finished") {
            Some(serde_json::Value::Bool(true)) => Ok(PlannerOutput::Finished { thought: Some(thought) }),
            other => Err(j(format!(
                "`plan.finished` must be true, found {}",
                other.map(|v| v.to_string()).unwrap_or_default()
            ))),
        };
    }
    structured::only_fields(plan, &["direction", "guidance"]).map_err(j)?;
    let direction = structured::field_str(plan, "direction")
        .map_err(|e| j(format!("plan: {e}")))?
        .to_string();
    let guidance = match plan.get("guidance") {
        Some(serde_json::Value::String(g)) => g.clone(),
        Some(serde_json::Value::Array(steps)) => {
            let mut out = Vec::with_capacity(steps.len());
            for (i, step) in steps.iter().enumerate() {
                let serde_json::Value::Object(s) = step else {
                    return Err(j(format!("plan.guidance[{i}] must be an object {{action, target}}")));
                };
                structured::only_fields(s, &["action", "target"]).map_err(|e| j(format!("plan.guidance[{i}]: {e}")))?;
                let action = structured::field_str(s, "action").map_err(|e| j(format!("plan.guidance[{i}]: {e}")))?;
                let target = structured::field_str(s, "target").map_err(|e| j(format!("plan.guidance[{i}]: {e}")))?;
                if check_actions && !ACTION_SPACE.iter().any(|p| p.eq_ignore_ascii_case(action.trim())) {
                    return Err(PlanError::OutsideActionSpace {
                        clause: format!("{action} {target}").trim().to_string(),
                    });
                }
                out.push((action.to_string(), target.to_string()));
            }
            render_steps(&out)
        }
        Some(other) => return Err(j(format!("`plan.guidance` must be a list of steps, found {other}"))),
        None => return Err(j("missing field `plan.guidance`".into())),
    };
    validated(thought, &direction, guidance, check_actions)
}

/// The checks both modes share: a known direction, a non-empty guidance inside the action
/// space (unless the ablation turns that off).
fn validated(
    thought: String,
    direction: &str,
    guidance: String,
    check_actions: bool,
) -> Result<PlannerOutput, PlanError> {
    let sector = parse_direction(direction).ok_or_else(|| PlanError::Direction(direction.to_string()))?;
    if guidance.trim().eq_ignore_ascii_case("finished!") {
        return Ok(PlannerOutput::Finished { thought: Some(thought) });
    }
    if guidance.trim().is_empty() {
        return Err(PlanError::EmptyGuidance);
    }
    if check_actions {
        check_action_space(&guidance)?;
    }
    Ok(PlannerOutput::Step {
        thought,
        direction: sector,
        guidance: guidance.trim().to_string(),
    })
}

/// Parse a planner answer. With `check_actions` false (the "w/o action space" ablation) the
/// guidance is accepted whatever its verbs.
pub fn parse(reply: &str, check_actions: bool) -> Result<PlannerOutput, PlanError> {
    if let Some(obj) = structured::json_object(reply) {
        return parse_json(&obj.map_err(PlanError::Json)?, check_actions);
    }
    let thought = field(reply, "thought");
    let direction = field(reply, "direction");
    let guidance = field(reply, "guidance");
    let finished = reply
        .lines()
        .any(|l| clean(l).trim_end_matches('.').eq_ignore_ascii_case("finished!"))
        || guidance
            .as_deref()
            .is_some_and(|g| g.trim().eq_ignore_ascii_case("finished!"))
        || reply.trim().eq_ignore_ascii_case("finished!");
    if finished && direction.is_none() {
        return Ok(PlannerOutput::Finished { thought });
    }
    let direction = direction.ok_or(PlanError::Missing("Direction"))?;
    let guidance = guidance.ok_or(PlanError::Missing("Guidance"))?;
    let thought = thought.ok_or(PlanError::Missing("Thought"))?;
    validated(thought, &direction, guidance, check_actions)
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
            lower
                .strip_prefix(p)
                .is_some_and(|rest| rest.is_empty() || rest.starts_with(' '))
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
    "follow", "find", "approach", "cross", "open", "pick", "look", "face", "wait", "descend", "ascend", "keep", "make",
    "navigate", "step", "leave", "run", "travel", "reach", "return", "come", "use", "locate", "search", "explore",
    "check", "stand", "remain", "stay",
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
                let next_is_verb = words
                    .get(j)
                    .is_some_and(|n| VERBS.contains(&n.to_ascii_lowercase().as_str()));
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
