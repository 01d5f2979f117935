//! Step 2, the LLM planner: the room of everything the planner is asked and answers.
//!
//! - here: [`Planner`], the role: the system prompt is the six-part principle
//!   ([`PRINCIPLE`]: role, objective, input definitions, output requirements, abilities,
//!   constraints, from `prompts/planner/`), the user message `prompts/planner/user.txt` with
//!   the instruction, the navigation history ([`history`]), the observation and the
//!   verifier's feedback; in structured mode the output requirements' `_json` variant.
//! - [`reply`]: the reply schema of structured mode and the strict parser (Thought /
//!   Direction / Guidance, or `Finished!`), with the action-space check.
//! - [`config`]: the `[planner]` section.
//! - [`oracle`]: `source = "oracle"`, the guidance written from the ground-truth path with
//!   the paper's action-description rule, no LLM (an offline ceiling, labelled as such).
//!
//! The planner has no actor: it holds nothing between calls and does no blocking work, so
//! it asks the gateway actor (the supervised part) directly through [`super::ask`].

pub mod config;
pub mod oracle;
pub mod reply;

pub use config::{HistoryMode, PlannerConfig, PlannerSource};
pub use reply::*;

use super::ask::{variant, Question, Role};
use super::describe::{self, MoveText};
use super::perception::annotations::Observation;
use crate::llm::structured::ReplySchema;
use crate::llm::Message;
use crate::prompts::{PromptError, PromptSet};

/// The planner's six-part system principle, in order.
pub const PRINCIPLE: [&str; 6] = [
    "planner/role",
    "planner/objective",
    "planner/input_definitions",
    "planner/output_requirements",
    "planner/abilities",
    "planner/constraints",
];

/// The planner role of one episode (its system prompt is assembled once).
#[derive(Debug, Clone)]
pub struct Planner {
    system: String,
    prompt_hash: String,
    history: HistoryMode,
    include_guidances: bool,
    action_space: bool,
    max_reasks: u32,
}

/// What the planner is asked at one step.
pub struct PlanInput<'a> {
    pub instruction: &'a str,
    /// The moves so far and the guidances they followed (the navigation history).
    pub moves: &'a [MoveText],
    pub guidances: &'a [String],
    pub observation: &'a Observation,
    /// Why the verifier refused the previous guidance.
    pub feedback: Option<String>,
    /// The planner call's index in the episode (the sample index of its request).
    pub call: u32,
}

impl Planner {
    pub fn new(cfg: &PlannerConfig, prompts: &PromptSet, structured: bool) -> Result<Planner, PromptError> {
        let (system, names) = system_prompt(cfg, prompts, structured)?;
        let mut names: Vec<&str> = names.iter().map(String::as_str).collect();
        names.push("planner/user");
        Ok(Planner {
            system,
            prompt_hash: prompts.hash_of(&names)?,
            history: cfg.history,
            include_guidances: cfg.include_guidances,
            action_space: cfg.action_space,
            max_reasks: cfg.max_reasks,
        })
    }
}

/// The six-part system principle of a planner configuration, and the prompt files it was
/// assembled from (for the prompt hash). Each part describes the variant that runs:
///
/// - input definitions: the Navigation History's format, from `planner/history_<mode>` and,
///   with `include_guidances`, `planner/history_guidances`;
/// - output requirements and constraints: with `action_space = false` (the "w/o action
///   space" ablation, Table IV iv) the `_free` files, which do not list the action phrases;
/// - output requirements in structured mode: the `_json` variant.
pub fn system_prompt(
    cfg: &PlannerConfig,
    prompts: &PromptSet,
    structured: bool,
) -> Result<(String, Vec<String>), PromptError> {
    let free = |name: &str| {
        if cfg.action_space {
            name.to_string()
        } else {
            format!("{name}_free")
        }
    };
    let mut history_parts = vec![format!("planner/history_{}", cfg.history.name())];
    if cfg.include_guidances {
        history_parts.push("planner/history_guidances".into());
    }
    let history_text = history_parts
        .iter()
        .map(|n| prompts.get(n).map(|p| p.text.trim().to_string()))
        .collect::<Result<Vec<_>, _>>()?
        .join(" ");
    let mut names = Vec::new();
    let mut parts = Vec::new();
    for part in PRINCIPLE {
        let name = match part {
            "planner/output_requirements" => variant(structured, &free(part)),
            "planner/constraints" => free(part),
            _ => part.to_string(),
        };
        let text = if part == "planner/input_definitions" {
            prompts.render(&name, &[("history", &history_text)])?
        } else {
            prompts.get(&name)?.text.clone()
        };
        parts.push(text.trim_end().to_string());
        names.push(name);
        if part == "planner/input_definitions" {
            names.extend(history_parts.iter().cloned());
        }
    }
    Ok((parts.join("\n\n"), names))
}

impl Role for Planner {
    const NAME: &'static str = "planner";
    type Input<'a> = PlanInput<'a>;
    type Output = PlannerOutput;

    fn question(&self, prompts: &PromptSet, _: bool, input: PlanInput<'_>) -> Result<Question, PromptError> {
        let fb = input.feedback.map(|f| format!("\nFeedback: {f}")).unwrap_or_default();
        let user = prompts.render(
            "planner/user",
            &[
                ("instruction", input.instruction),
                (
                    "history",
                    &history(self.history, self.include_guidances, input.moves, input.guidances),
                ),
                ("observation", &input.observation.text()),
                ("feedback", &fb),
            ],
        )?;
        Ok(Question {
            messages: vec![Message::system(self.system.clone()), Message::user(user)],
            prompt_hash: self.prompt_hash.clone(),
            sample_index: input.call,
        })
    }

    fn schema(&self) -> Option<ReplySchema> {
        Some(reply::schema(self.action_space))
    }

    fn parse(&self, reply: &str) -> Result<PlannerOutput, String> {
        // False for the "w/o action space" ablation.
        reply::parse(reply, self.action_space).map_err(|e| e.to_string())
    }

    fn max_reasks(&self) -> u32 {
        self.max_reasks
    }
}

/// The navigation history: the moves so far (trajectory description #2 or #1, or none),
/// and the previous guidances when asked for.
pub fn history(mode: HistoryMode, include_guidances: bool, moves: &[MoveText], guidances: &[String]) -> String {
    let mut lines: Vec<String> = match mode {
        HistoryMode::Trajectory2 => moves
            .iter()
            .enumerate()
            .map(|(i, m)| format!("{}. {}.", i + 1, m.text.trim_end_matches('.')))
            .collect(),
        HistoryMode::Trajectory1 => moves
            .iter()
            .enumerate()
            .map(|(i, m)| format!("{}. {}", i + 1, describe::symbolic(m)))
            .collect(),
        HistoryMode::None => Vec::new(),
    };
    if include_guidances {
        lines.extend(
            guidances
                .iter()
                .enumerate()
                .map(|(i, g)| format!("Guidance {}: {g}", i + 1)),
        );
    }
    if lines.is_empty() {
        "(none)".into()
    } else {
        lines.join("\n")
    }
}
