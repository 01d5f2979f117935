//! `[planner]` of an experiment file (defaults: the paper's settings).
//!
//! ```toml
//! [planner]
//! max_calls = 10
//! max_reasks = 2
//! history = "trajectory2"     # trajectory2 | trajectory1 | none
//! include_guidances = false   # also list the previous guidances
//! action_space = true         # false: the "w/o action space" ablation (the prompt lists no action phrases, the parser checks none)
//! source = "llm"              # llm | oracle: guidance from the ground-truth path, no LLM (an offline ceiling)
//! ```

use serde::{Deserialize, Serialize};

fn d_max_calls() -> u32 {
    10
}
fn d_reasks() -> u32 {
    2
}
fn d_true() -> bool {
    true
}

#[derive(Debug, Clone, Copy, Deserialize, Serialize, PartialEq, Eq, Default)]
#[serde(rename_all = "lowercase")]
pub enum HistoryMode {
    #[default]
    Trajectory2,
    Trajectory1,
    None,
}

/// Who writes the guidance.
#[derive(Debug, Clone, Copy, Deserialize, Serialize, PartialEq, Eq, Default)]
#[serde(rename_all = "lowercase")]
pub enum PlannerSource {
    /// The paper's LLM planner.
    #[default]
    Llm,
    /// [`super::oracle`]: each guidance written from the ground-truth path with the paper's
    /// action-description rule, `Finished!` at the goal; no LLM. Not a FlexVLN result: an
    /// offline ceiling of what the followers and the locator make of ideal guidance.
    Oracle,
}

impl HistoryMode {
    /// The name in experiment files (and in `prompts/planner/history_<name>.txt`).
    pub fn name(self) -> &'static str {
        match self {
            HistoryMode::Trajectory2 => "trajectory2",
            HistoryMode::Trajectory1 => "trajectory1",
            HistoryMode::None => "none",
        }
    }
}

#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct PlannerConfig {
    #[serde(default = "d_max_calls")]
    pub max_calls: u32,
    #[serde(default = "d_reasks")]
    pub max_reasks: u32,
    #[serde(default)]
    pub history: HistoryMode,
    #[serde(default)]
    pub include_guidances: bool,
    #[serde(default = "d_true")]
    pub action_space: bool,
    #[serde(default)]
    pub source: PlannerSource,
}

impl Default for PlannerConfig {
    fn default() -> Self {
        PlannerConfig {
            max_calls: d_max_calls(),
            max_reasks: d_reasks(),
            history: HistoryMode::default(),
            include_guidances: false,
            action_space: true,
            source: PlannerSource::Llm,
        }
    }
}
