//! The record of one episode, whatever the agent and the outcome: one line of a run's
//! `episodes.jsonl` (read back by resume, merge, sweep and report).

use serde::{Deserialize, Serialize};

use crate::benchmark::submission::{Entry, Step};
use crate::benchmark::Episode;

/// Why an episode ended. The first four are *outcomes* of the agent: recorded in
/// `episodes.jsonl` and scored. An outage, a timeout, a missing file is never an outcome: it
/// is `infrastructure` (the episode runs again on `--resume`; consecutive ones trip the
/// circuit breaker), `fatal` or `budget` (the run must stop); none of them is recorded as an
/// outcome or scored.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EndReason {
    /// The agent said it had arrived (FlexVLN's planner: `Finished!`; the followers: stop).
    Finished,
    /// The planner's call budget ran out.
    PlannerBudget,
    /// The global cap on moves was reached.
    StepCap,
    /// The agent failed on its own: a reply still unusable after the re-asks (the model's
    /// answer, not an outage).
    Error,
    /// Not an outcome: the infrastructure failed (a provider down, timeouts, 5xx or 429
    /// beyond the retry policy, a follower server down, a missing input file, a bug).
    Infrastructure,
    /// Not an outcome: a fatal error (bad key, no quota, unknown model); the run stops.
    Fatal,
    /// Not an outcome: the budget (`--max-usd`, `llm.max_usd`) was reached; the run stops.
    Budget,
}

/// What kind of failure ended an episode early (see [`EndReason`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum FailureClass {
    /// The agent's own failure: an outcome ([`EndReason::Error`]), scored.
    Agent,
    /// An outage or a missing input: not an outcome, run again.
    Infrastructure,
    /// The run must stop: not an outcome, run again after the cause is fixed.
    Fatal,
    /// The budget was reached: not an outcome, the run stops.
    Budget,
}

impl FailureClass {
    /// The end reason of an episode that failed this way.
    pub fn end_reason(self) -> EndReason {
        match self {
            FailureClass::Agent => EndReason::Error,
            FailureClass::Infrastructure => EndReason::Infrastructure,
            FailureClass::Fatal => EndReason::Fatal,
            FailureClass::Budget => EndReason::Budget,
        }
    }
}

impl EndReason {
    /// The name written in `episodes.jsonl` and shown in summaries.
    pub fn as_str(self) -> &'static str {
        match self {
            EndReason::Finished => "finished",
            EndReason::PlannerBudget => "planner_budget",
            EndReason::StepCap => "step_cap",
            EndReason::Error => "error",
            EndReason::Infrastructure => "infrastructure",
            EndReason::Fatal => "fatal",
            EndReason::Budget => "budget",
        }
    }

    /// Whether the episode ended with an outcome of the agent (recorded and scored).
    pub fn is_outcome(self) -> bool {
        !matches!(self, EndReason::Infrastructure | EndReason::Fatal | EndReason::Budget)
    }
}

impl std::fmt::Display for EndReason {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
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
    /// SOON: the predicted direction of the target (radians), from the located object's box.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub obj_heading: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub obj_elevation: Option<f64>,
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
            obj_heading: None,
            obj_elevation: None,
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
        e.obj_heading = self.obj_heading;
        e.obj_elevation = self.obj_elevation;
        e
    }
}
