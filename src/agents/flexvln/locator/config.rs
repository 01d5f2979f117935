//! `[locator]` of an experiment file.
//!
//! ```toml
//! [locator]
//! ranker = "minilm"           # minilm | none (navigation only)
//! max_reasks = 2
//! tie_break = "most_views"    # most_views | file_order: which of equally similar objects wins
//! ```
//!
//! Objects with the same name get the same similarity (the ranking reads names, not
//! images), so a tie is common: two `chair`s at the final viewpoint. The paper ranks image
//! regions with BLIP-2 and names no rule; `most_views` picks the instance seen in the most of
//! the 36 views (the most prominent one, as an image similarity would tend to), then the
//! first in `BBoxes.json`; `file_order` takes the first in the file (the rule before issue 15).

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

/// `locator.tie_break`: which of the objects with the best similarity is named.
#[derive(Debug, Clone, Copy, Deserialize, Serialize, PartialEq, Eq, Default)]
#[serde(rename_all = "snake_case")]
pub enum TieBreak {
    /// The one visible in the most views, then the first in the file.
    #[default]
    MostViews,
    /// The first in the file.
    FileOrder,
}

#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct LocatorConfig {
    #[serde(default)]
    pub ranker: Ranker,
    #[serde(default = "d_reasks")]
    pub max_reasks: u32,
    #[serde(default)]
    pub tie_break: TieBreak,
}

impl Default for LocatorConfig {
    fn default() -> Self {
        LocatorConfig {
            ranker: Ranker::Minilm,
            max_reasks: d_reasks(),
            tie_break: TieBreak::default(),
        }
    }
}
