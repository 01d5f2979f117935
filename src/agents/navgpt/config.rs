//! `[navgpt]` of an experiment file (read only when `agent = "navgpt"`; defaults: NavGPT's
//! published settings).
//!
//! ```toml
//! agent = "navgpt"
//!
//! [navgpt]
//! max_steps = 10              # ReAct steps per episode (NavGPT's --max_iterations); run.max_steps caps moves too
//! max_reasks = 2              # re-asks of an unusable reply (unparseable, or a viewpoint that is no candidate)
//! history = "llm"             # llm: an LLM summarises the history after every move; template: a fixed sentence, no call
//! scratchpad_chars = 7000     # the earlier steps shown to the LLM, cut from the front (NavGPT's MAX_SCRATCHPAD_LENGTH)
//! summary_chars = 600         # a summary longer than this is cut (at a word)
//! ```

use serde::{Deserialize, Serialize};

fn d_max_steps() -> usize {
    10
}
fn d_reasks() -> u32 {
    2
}
fn d_scratchpad() -> usize {
    7000
}
fn d_summary() -> usize {
    600
}

/// How the navigation history is kept between steps.
#[derive(Debug, Clone, Copy, Deserialize, Serialize, PartialEq, Eq, Default)]
#[serde(rename_all = "lowercase")]
pub enum HistoryMode {
    /// The paper's history summariser: after each move an LLM call updates the history
    /// with the action taken and the new observation.
    #[default]
    Llm,
    /// The public code's default (`use_history_chain = False`): the turn and the new
    /// viewpoint's position in a fixed sentence, no LLM call.
    Template,
}

#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct NavGptConfig {
    #[serde(default = "d_max_steps")]
    pub max_steps: usize,
    #[serde(default = "d_reasks")]
    pub max_reasks: u32,
    #[serde(default)]
    pub history: HistoryMode,
    #[serde(default = "d_scratchpad")]
    pub scratchpad_chars: usize,
    #[serde(default = "d_summary")]
    pub summary_chars: usize,
}

impl Default for NavGptConfig {
    fn default() -> Self {
        NavGptConfig {
            max_steps: d_max_steps(),
            max_reasks: d_reasks(),
            history: HistoryMode::default(),
            scratchpad_chars: d_scratchpad(),
            summary_chars: d_summary(),
        }
    }
}

impl NavGptConfig {
    /// Whether every key has its default (the section is then left out of the effective
    /// experiment, so FlexVLN experiments keep their hash).
    pub fn is_default(&self) -> bool {
        *self == NavGptConfig::default()
    }

    /// `(field, expectation)` of the first bad value.
    pub fn check(&self) -> Result<(), (&'static str, &'static str)> {
        if self.max_steps == 0 {
            return Err(("navgpt.max_steps", "at least 1 ReAct step"));
        }
        if self.scratchpad_chars < 200 {
            return Err(("navgpt.scratchpad_chars", "at least 200 characters of earlier steps"));
        }
        if self.summary_chars < 20 {
            return Err(("navgpt.summary_chars", "at least 20 characters"));
        }
        Ok(())
    }
}
