//! `[locator]` of an experiment file.
//!
//! ```toml
//! [locator]
//! ranker = "minilm"           # minilm | none (navigation only)
//! max_reasks = 2
//! ```

use serde::{Deserialize, Serialize};

fn d_reasks() -> u32 {
    2
}

#[derive(Debug, Clone, Copy, Deserialize, Serialize, PartialEq, Eq, Default)]
#[serde(rename_all = "lowercase")]
pub enum Ranker {
    #[default]
    Minilm,
    None,
}

#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct LocatorConfig {
    #[serde(default)]
    pub ranker: Ranker,
    #[serde(default = "d_reasks")]
    pub max_reasks: u32,
}

impl Default for LocatorConfig {
    fn default() -> Self {
        LocatorConfig {
            ranker: Ranker::Minilm,
            max_reasks: d_reasks(),
        }
    }
}
