//! `[follower]` of an experiment file (defaults: the paper's settings).
//!
//! ```toml
//! [follower]
//! models = ["builtin:xmodal", "builtin:history", "builtin:topo"]   # builtin:<name> | onnx:<dir> | http://host:port
//! workers = 1                 # ONNX Runtime sessions (threads) per ONNX model
//! queue = 256                 # steps waiting per ONNX model before episodes wait
//! http_timeout_s = 30         # per request to an http follower
//! max_moves = 5
//! concat_guidances = true     # followers get all guidances so far
//! keep_map = true             # followers keep the visited map across guidances
//! face_direction = false      # true: turn to face the planner's Direction before following
//! ensemble = "arbiter"        # arbiter: LLM multiple choice on disagreement; summed: the "Ensemble" baseline
//! max_reasks = 2              # the arbiter's
//! ```

use serde::{Deserialize, Serialize};

fn d_reasks() -> u32 {
    2
}
fn d_true() -> bool {
    true
}
fn d_moves() -> usize {
    5
}
fn d_one() -> usize {
    1
}
fn d_queue() -> usize {
    256
}
fn d_http_timeout() -> u64 {
    30
}

#[derive(Debug, Clone, Copy, Deserialize, Serialize, PartialEq, Eq, Default)]
#[serde(rename_all = "lowercase")]
pub enum EnsembleMode {
    #[default]
    Arbiter,
    Summed,
}

#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct FollowerConfig {
    #[serde(default = "super::spec::FollowerSpec::default_ensemble")]
    pub models: Vec<super::spec::FollowerSpec>,
    #[serde(default = "d_one")]
    pub workers: usize,
    #[serde(default = "d_queue")]
    pub queue: usize,
    #[serde(default = "d_http_timeout")]
    pub http_timeout_s: u64,
    #[serde(default = "d_moves")]
    pub max_moves: usize,
    #[serde(default = "d_true")]
    pub concat_guidances: bool,
    #[serde(default = "d_true")]
    pub keep_map: bool,
    /// Turn the agent to face the planner's Direction before the followers start. The paper
    /// uses the Direction only to pick the view the verifier judges, and the guidance is
    /// written from the observation's frame (its Front is the agent's heading), so the
    /// default leaves the heading as it is; `true` is the behaviour before issue 15.
    #[serde(default)]
    pub face_direction: bool,
    #[serde(default)]
    pub ensemble: EnsembleMode,
    #[serde(default = "d_reasks")]
    pub max_reasks: u32,
}

impl Default for FollowerConfig {
    fn default() -> Self {
        FollowerConfig {
            models: super::spec::FollowerSpec::default_ensemble(),
            workers: 1,
            queue: d_queue(),
            http_timeout_s: d_http_timeout(),
            max_moves: d_moves(),
            concat_guidances: true,
            keep_map: true,
            face_direction: false,
            ensemble: EnsembleMode::Arbiter,
            max_reasks: d_reasks(),
        }
    }
}
