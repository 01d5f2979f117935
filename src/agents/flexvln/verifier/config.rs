//! `[verifier]` of an experiment file.
//!
//! ```toml
//! [verifier]
//! enabled = true              # false: the "w/o verification" ablation
//! max_reasks = 2
//! ```

use serde::{Deserialize, Serialize};

fn d_reasks() -> u32 {
    2
}
fn d_true() -> bool {
    true
}

#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct VerifierConfig {
    #[serde(default = "d_true")]
    pub enabled: bool,
    #[serde(default = "d_reasks")]
    pub max_reasks: u32,
}

impl Default for VerifierConfig {
    fn default() -> Self {
        VerifierConfig {
            enabled: true,
            max_reasks: d_reasks(),
        }
    }
}
