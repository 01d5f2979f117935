//! The record of one episode, whatever the agent and the outcome: one line of a run's
//! `episodes.jsonl` (read back by resume, merge, sweep and report).

use serde::{Deserialize, Serialize};

use crate::benchmark::submission::{Entry, Step};
use crate::benchmark::Episode;

/// Why an episode ended. An outage, a timeout or a missing file is never a navigation
/// outcome: it is `error` (the episode failed) or `fatal` (the run must stop; `--resume`
/// runs the episode again).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EndReason {
    /// The agent said it had arrived (FlexVLN's planner: `Finished!`; the followers: stop).
    Finished,
    /// The planner's call budget ran out.
    PlannerBudget,
    /// The global cap on moves was reached.
    StepCap,
    /// A fatal error (bad key, no quota, the run's budget): the run stops.
    Fatal,
    /// The episode failed (an unusable reply after re-asks, a model's own failure, a bug).
    Error,
}

impl EndReason {
    /// The name written in `episodes.jsonl` and shown in summaries.
    pub fn as_str(self) -> &'static str {
        match self {
            EndReason::Finished => "finished",
            EndReason::PlannerBudget => "planner_budget",
            EndReason::StepCap => "step_cap",
            EndReason::Fatal => "fatal",
            EndReason::Error => "error",
        }
    }
}

impl std::fmt::Display for EndReason {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

impl PartialEq<&str> for EndReason {
    fn eq(&self, other: &&str) -> bool {
        self.as_str() == *other
    }
}

/// A move made while following a guidance.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct MoveRecord {
    pub to: String,
    pub text: String,
    /// `agreement`, `arbiter` or `summed`.
    pub decided_by: String,
}

/// One planner step with what came of it.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct PlanRecord {
    pub thought: String,
    pub direction: String,
    pub guidance: String,
    pub feasible: Option<bool>,
    pub verdict_reason: Option<String>,
    pub moves: Vec<MoveRecord>,
    /// The followers chose to stop before `max_moves`.
    pub stopped: bool,
}

/// One step of an agent that decides every move itself (NavGPT's ReAct loop): its reasoning,
/// the action taken, and the history summary written after it.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct StepRecord {
    pub thought: String,
    /// The viewpoint id moved to, or `stop`.
    pub action: String,
    /// The navigation history after this step (none after `stop` or the last allowed move).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub summary: Option<String>,
}

/// The result of one episode, whatever the outcome.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct EpisodeRecord {
    pub instr_id: String,
    pub scan: String,
    pub instruction: String,
    pub trajectory: Vec<Step>,
    /// FlexVLN's planner steps (empty for NavGPT).
    pub plans: Vec<PlanRecord>,
    /// NavGPT's ReAct steps (absent for FlexVLN).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub steps: Vec<StepRecord>,
    /// Calls of the agent's deciding role: FlexVLN's planner, NavGPT's ReAct step.
    pub planner_calls: u32,
    pub arbitrations: u32,
    pub end_reason: EndReason,
    pub error: Option<String>,
    pub target_phrase: Option<String>,
    pub pred_obj_id: Option<String>,
    /// This episode's LLM calls, paid tokens and cost (from the ledger).
    #[serde(default)]
    pub llm_calls: u64,
    #[serde(default)]
    pub tokens: u64,
    #[serde(default)]
    pub cost_usd: f64,
    /// Seconds from the episode's start to its record (waits for shared models included).
    #[serde(default)]
    pub elapsed_s: f64,
}

impl EpisodeRecord {
    /// The record of an episode that has not moved yet (its end reason is set when it ends).
    pub fn new(ep: &Episode) -> EpisodeRecord {
        EpisodeRecord {
            instr_id: ep.instr_id.clone(),
            scan: ep.scan.clone(),
            instruction: ep.instruction.clone(),
            trajectory: vec![Step {
                viewpoint: ep.start.clone(),
                heading: ep.heading,
                elevation: 0.0,
            }],
            plans: Vec::new(),
            steps: Vec::new(),
            planner_calls: 0,
            arbitrations: 0,
            end_reason: EndReason::Error,
            error: None,
            target_phrase: None,
            pred_obj_id: None,
            llm_calls: 0,
            tokens: 0,
            cost_usd: 0.0,
            elapsed_s: 0.0,
        }
    }

    /// The official submission entry of this episode.
    pub fn entry(&self) -> Entry {
        let mut e = Entry::new(self.instr_id.clone(), self.trajectory.clone());
        e.pred_obj_id.clone_from(&self.pred_obj_id);
        e
    }
}
