//! NavGPT's reasoning step: the ReAct role (`navgpt` in `[llm.roles]`, prompts
//! `prompts/navgpt/system.txt` and `user.txt`).
//!
//! The conversation is NavGPT's: the system prompt is the navigation principle (what the
//! agent receives, how to decide, the reply format); the user message holds the
//! instruction, the initial observation and the *scratchpad*, one `Thought / Action /
//! Observation` block per earlier step, where an earlier step's observation is the history
//! summary written after it and the last one is the full observation of the viewpoint the
//! agent stands at. The scratchpad keeps its last `navgpt.scratchpad_chars` characters.
//!
//! The reply is read strictly ([`parse`]):
//!
//! ```text
//! Thought: the kitchen is ahead, the instruction says to pass it.
//! Action: 5b9b2794954e4694a45fc424a8643081        (or: Action: stop)
//! ```
//!
//! Labels are case-insensitive, may be Markdown-bold or numbered (`Action 1:`); NavGPT's
//! own forms are read too (`Action: action_maker` with `Action Input: "<id>"`, and
//! `Final Answer: Finished!` to stop). Whatever the model writes after an `Observation:`
//! line is its own invention of the tool's answer, and is ignored. A reply without an
//! action, with an action and a contradicting final answer, or naming a viewpoint that is
//! not navigable from here is an error; the asker re-asks with the error (a refused
//! viewpoint: the list of the navigable ones), at most `navgpt.max_reasks` times.
//!
//! The first step must move (NavGPT's prompts have the agent start by moving): `stop` there
//! is refused while a viewpoint is navigable.
//!
//! Structured mode: `{"thought": "...", "action": "<id>" | "stop"}` with `action` an enum
//! of this step's navigable viewpoint ids and `stop` (not at the first step) ([`schema`]); the
//! reply goes through the same checks.

use crate::agents::flexvln::ask::{variant, Question, Role};
use crate::llm::structured::{self, ReplySchema};
use crate::llm::Message;
use crate::prompts::{PromptError, PromptSet};

/// The longest `thought` the schema allows, in characters.
pub const MAX_THOUGHT: usize = 400;
/// How many candidate ids an error message lists.
const LISTED: usize = 16;

/// What the agent decided at one step.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Decision {
    /// Move to this navigable viewpoint (its id as the graph spells it).
    Move(String),
    Stop,
}

impl Decision {
    /// The action as written in the scratchpad and the record: the id, or `stop`.
    pub fn as_str(&self) -> &str {
        match self {
            Decision::Move(id) => id,
            Decision::Stop => "stop",
        }
    }
}

/// A parsed reply.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Reply {
    pub thought: String,
    pub decision: Decision,
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ReactError {
    #[error("missing `Action:` line (the ID of one navigable viewpoint, or stop)")]
    MissingAction,
    #[error("the `Action:` line is empty (give the ID of one navigable viewpoint, or stop)")]
    EmptyAction,
    #[error("the reply both moves to `{action}` and ends with `Final Answer: {answer}`: give one action")]
    Contradiction { action: String, answer: String },
    #[error("viewpoint `{id}` is not navigable from here: choose one of {} by its exact ID, or stop", list(.candidates))]
    NotCandidate { id: String, candidates: Vec<String> },
    #[error("navigation starts with a move: do not stop yet, choose one of {} by its exact ID", list(.candidates))]
    MustMove { candidates: Vec<String> },
    #[error("the JSON reply does not follow the schema: {0}")]
    Json(String),
}

fn list(ids: &[String]) -> String {
    if ids.is_empty() {
        return "none (no viewpoint is navigable: answer stop)".into();
    }
    let mut shown: Vec<String> = ids.iter().take(LISTED).map(|i| format!("'{i}'")).collect();
    if ids.len() > LISTED {
        shown.push(format!("and {} more", ids.len() - LISTED));
    }
    shown.join(", ")
}

/// One earlier step as the scratchpad shows it.
#[derive(Debug, Clone, PartialEq)]
pub struct ShownStep {
    pub thought: String,
    pub action: String,
    /// The history summary written after the step (the last step shows the current
    /// observation instead).
    pub summary: String,
}

/// The ReAct role at one step: the ids it may move to.
#[derive(Debug, Clone)]
pub struct Navigator {
    pub candidates: Vec<String>,
    /// The first step: NavGPT's prompts make the agent start with a move, so `stop` is
    /// refused (and left out of the schema) while a viewpoint is navigable.
    pub must_move: bool,
    pub max_reasks: u32,
    pub scratchpad_chars: usize,
}

/// What the step is asked with.
pub struct StepInput<'a> {
    pub instruction: &'a str,
    /// The start's observation in short (shown once the agent has moved).
    pub start: &'a str,
    /// The steps so far.
    pub steps: &'a [ShownStep],
    /// The full observation of the current viewpoint.
    pub current: &'a str,
    /// The step's index in the episode (the request's sample index).
    pub index: u32,
}

impl Role for Navigator {
    const NAME: &'static str = "navgpt";
    type Input<'a> = StepInput<'a>;
    type Output = Reply;

    fn question(&self, prompts: &PromptSet, structured: bool, input: StepInput<'_>) -> Result<Question, PromptError> {
        let system = variant(structured, "navgpt/system");
        let (initial, pad) = match input.steps.split_last() {
            None => (input.current.to_string(), String::new()),
            Some((last, earlier)) => {
                let mut pad = String::new();
                for s in earlier {
                    pad.push_str(&block(&s.thought, &s.action, &s.summary));
                }
                pad.push_str(&block(&last.thought, &last.action, input.current));
                (input.start.to_string(), keep_tail(&pad, self.scratchpad_chars))
            }
        };
        let user = prompts.render(
            "navgpt/user",
            &[
                ("instruction", input.instruction),
                ("initial", &initial),
                ("scratchpad", &pad),
            ],
        )?;
        Ok(Question {
            messages: vec![Message::system(prompts.get(&system)?.text.clone()), Message::user(user)],
            prompt_hash: prompts.hash_of(&[system.as_str(), "navgpt/user"])?,
            sample_index: input.index,
        })
    }

    fn schema(&self) -> Option<ReplySchema> {
        Some(schema(&self.candidates, !self.must_move))
    }

    fn parse(&self, reply: &str) -> Result<Reply, String> {
        let r = parse(reply, &self.candidates).map_err(|e| e.to_string())?;
        if self.must_move && r.decision == Decision::Stop && !self.candidates.is_empty() {
            return Err(ReactError::MustMove {
                candidates: self.candidates.clone(),
            }
            .to_string());
        }
        Ok(r)
    }

    fn max_reasks(&self) -> u32 {
        self.max_reasks
    }
}

fn block(thought: &str, action: &str, observation: &str) -> String {
    format!(
        "\nThought: {}\nAction: {action}\nObservation: {}\n",
        one_line(thought),
        observation.trim()
    )
}

fn one_line(s: &str) -> String {
    s.split_whitespace().collect::<Vec<_>>().join(" ")
}

/// The last `max` characters of `text`, cut at a line start, marked when cut.
pub fn keep_tail(text: &str, max: usize) -> String {
    let n = text.chars().count();
    if n <= max {
        return text.to_string();
    }
    let cut = text.char_indices().nth(n - max).map(|(i, _)| i).unwrap_or(0);
    let rest = &text[cut..];
    let rest = match rest.find('\n') {
        Some(i) if i + 1 < rest.len() => &rest[i + 1..],
        _ => rest,
    };
    format!("\n(earlier steps left out)\n{rest}")
}

/// The reply schema of structured mode for a step whose navigable viewpoints are `ids`
/// (`stop` among the actions when `allow_stop`, or when nothing is navigable).
pub fn schema(ids: &[String], allow_stop: bool) -> ReplySchema {
    let mut actions: Vec<&str> = ids.iter().map(String::as_str).collect();
    if allow_stop || ids.is_empty() {
        actions.push("stop");
    }
    ReplySchema::new(
        "navgpt_step",
        structured::object(&[
            ("thought", structured::string(MAX_THOUGHT)),
            ("action", structured::one_of(&actions)),
        ]),
    )
}

/// Parse a reply against this step's navigable viewpoint ids (see the module docs).
pub fn parse(reply: &str, candidates: &[String]) -> Result<Reply, ReactError> {
    if let Some(obj) = structured::json_object(reply) {
        let m = obj.map_err(ReactError::Json)?;
        structured::only_fields(&m, &["thought", "action"]).map_err(ReactError::Json)?;
        let thought = structured::field_str(&m, "thought").map_err(ReactError::Json)?;
        let action = structured::field_str(&m, "action").map_err(ReactError::Json)?;
        let decision = resolve(action, candidates, false)?;
        return Ok(Reply {
            thought: thought.trim().to_string(),
            decision,
        });
    }
    let fields = fields(reply);
    let get = |l: Label| fields.iter().find(|(k, _)| *k == l).map(|(_, v)| v.as_str());
    let action = get(Label::Action).map(first_line);
    let input = get(Label::ActionInput).map(first_line);
    let answer = get(Label::FinalAnswer).map(first_line);
    // NavGPT's tool form: `Action: action_maker` + `Action Input: "<id>"`.
    let action = match (action, input) {
        (Some(a), Some(i)) if is_tool_name(a) => Some(i),
        (None, Some(i)) => Some(i),
        (a, _) => a,
    };
    let decision = match (action, answer) {
        (Some(a), None) => resolve(a, candidates, true)?,
        (None, Some(f)) => resolve(f, candidates, true)?,
        (Some(a), Some(f)) => {
            let (da, df) = (resolve(a, candidates, true)?, resolve(f, candidates, true)?);
            if da != df {
                return Err(ReactError::Contradiction {
                    action: a.to_string(),
                    answer: f.to_string(),
                });
            }
            da
        }
        (None, None) => return Err(ReactError::MissingAction),
    };
    let thought = match get(Label::Thought) {
        Some(t) => t.trim().to_string(),
        // No `Thought:` label: whatever came before the first label.
        None => reply
            .lines()
            .take_while(|l| label_of(l).is_none())
            .collect::<Vec<_>>()
            .join(" ")
            .trim()
            .to_string(),
    };
    Ok(Reply {
        thought: one_line(&thought),
        decision,
    })
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Label {
    Thought,
    Action,
    ActionInput,
    FinalAnswer,
    Observation,
}

/// Longest first: `action input` before `action`.
const LABELS: [(&str, Label); 5] = [
    ("action input", Label::ActionInput),
    ("final answer", Label::FinalAnswer),
    ("observation", Label::Observation),
    ("thought", Label::Thought),
    ("action", Label::Action),
];

/// The label a line starts with, and the byte offset of its value.
fn label_of(line: &str) -> Option<(Label, usize)> {
    let lead = line.len()
        - line
            .trim_start_matches(|c: char| c.is_whitespace() || matches!(c, '*' | '#' | '-' | '>' | '_'))
            .len();
    let body = &line[lead..];
    // ASCII lowercasing keeps byte offsets.
    let lower = body.to_ascii_lowercase();
    for (name, label) in LABELS {
        let Some(rest) = lower.strip_prefix(name) else {
            continue;
        };
        // `Action 1:`, `**Action**:`, `Action :`.
        let skipped = rest.len()
            - rest
                .trim_start_matches(|c: char| c.is_ascii_digit() || c == ' ' || c == '*' || c == '_')
                .len();
        if rest[skipped..].starts_with(':') {
            return Some((label, lead + name.len() + skipped + 1));
        }
    }
    None
}

/// Each label's value (its line's rest and the unlabelled lines after it), in order, up to
/// the first `Observation:` line.
fn fields(reply: &str) -> Vec<(Label, String)> {
    let mut out: Vec<(Label, String)> = Vec::new();
    for line in reply.lines() {
        match label_of(line) {
            Some((Label::Observation, _)) => break,
            Some((label, at)) => {
                let value = line[at..].trim().trim_matches('*').trim().to_string();
                // The first of each label counts; a repeated label ends the reply.
                if out.iter().any(|(k, _)| *k == label) {
                    break;
                }
                out.push((label, value));
            }
            None => {
                if let Some((_, acc)) = out.last_mut() {
                    let l = line.trim();
                    if !l.is_empty() {
                        if !acc.is_empty() {
                            acc.push('\n');
                        }
                        acc.push_str(l);
                    }
                }
            }
        }
    }
    out
}

fn first_line(s: &str) -> &str {
    s.lines().map(str::trim).find(|l| !l.is_empty()).unwrap_or("")
}

fn is_tool_name(a: &str) -> bool {
    let a = clean(a).to_ascii_lowercase();
    matches!(
        a.as_str(),
        "action_maker" | "move" | "move_to" | "go_to" | "navigate" | "moveto"
    )
}

/// An action value without quotes, backticks, brackets and trailing punctuation.
fn clean(s: &str) -> &str {
    s.trim().trim_matches(|c: char| {
        c.is_whitespace()
            || matches!(
                c,
                '\'' | '"' | '`' | '‘' | '’' | '“' | '”' | '[' | ']' | '(' | ')' | '<' | '>' | '.' | ',' | ';' | '*'
            )
    })
}

fn is_stop(s: &str) -> bool {
    let l = s.to_lowercase();
    let first = l
        .split(|c: char| !c.is_alphanumeric())
        .find(|w| !w.is_empty())
        .unwrap_or("");
    matches!(first, "stop" | "finished" | "finish")
}

/// The decision an action value names. `lenient`: free text, where an id may be wrapped in
/// words (`viewpoint 'abc…'`); JSON must name the id exactly.
fn resolve(value: &str, candidates: &[String], lenient: bool) -> Result<Decision, ReactError> {
    let v = clean(value);
    if v.is_empty() {
        return Err(ReactError::EmptyAction);
    }
    if let Some(c) = candidates.iter().find(|c| c.as_str() == v) {
        return Ok(Decision::Move(c.clone()));
    }
    if let Some(c) = candidates.iter().find(|c| c.eq_ignore_ascii_case(v)) {
        return Ok(Decision::Move(c.clone()));
    }
    if is_stop(v) {
        return Ok(Decision::Stop);
    }
    if lenient {
        let mut named: Vec<&String> = v
            .split(|c: char| !(c.is_alphanumeric() || c == '_' || c == '-'))
            .filter_map(|w| candidates.iter().find(|c| c.eq_ignore_ascii_case(w)))
            .collect();
        named.sort();
        named.dedup();
        if let [one] = named.as_slice() {
            return Ok(Decision::Move((*one).clone()));
        }
    }
    Err(ReactError::NotCandidate {
        id: v.chars().take(80).collect(),
        candidates: candidates.to_vec(),
    })
}
