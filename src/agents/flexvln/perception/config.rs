//! `[perception]` of an experiment file (defaults: the paper's settings).
//!
//! ```toml
//! [perception]
//! source = "annotations"      # annotations: REVERIE BBoxes.json objects (an oracle detector); precomputed: `file`; vlm: `images`
//! position = "llm"            # llm: one cached call per viewpoint infers the current position; planner: left to the planner
//! # file = "observations.jsonl"  # the precomputed source's observations (relative: to the file that says it)
//! # images = "/data/mp3d"      # the vlm source's skybox root: <images>/<scan>/matterport_skybox_images/
//! # image_size = 448          # pixels per rendered 90° view
//! scenes = "regions"          # regions: scene phrases from the house regions (ground truth); none: no scene text
//! ```

use serde::{Deserialize, Serialize};

pub use super::scenes::SceneSource;

#[derive(Debug, Clone, Copy, Deserialize, Serialize, PartialEq, Eq, Default)]
#[serde(rename_all = "lowercase")]
pub enum PerceptionSource {
    #[default]
    Annotations,
    /// Observations from a JSON-lines file (`perception.file`), see
    /// [`super::precomputed`].
    Precomputed,
    /// A live two-round MLLM conversation over the four views rendered from MP3D skybox
    /// images under `perception.images` (`<images>/<scan>/matterport_skybox_images/`).
    Vlm,
}

#[derive(Debug, Clone, Copy, Deserialize, Serialize, PartialEq, Eq, Default)]
#[serde(rename_all = "lowercase")]
pub enum PositionMode {
    #[default]
    Llm,
    Planner,
}

#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct PerceptionConfig {
    #[serde(default)]
    pub source: PerceptionSource,
    #[serde(default)]
    pub position: PositionMode,
    /// The observations file of the `precomputed` source.
    #[serde(default)]
    pub file: Option<std::path::PathBuf>,
    /// The MP3D skybox root of the `vlm` source.
    #[serde(default)]
    pub images: Option<std::path::PathBuf>,
    /// Side in pixels of each rendered view (90° field of view).
    #[serde(default = "d_image_size")]
    pub image_size: u32,
    /// Where the views' scene descriptions and the moves' `facing toward {scene}` come from.
    #[serde(default)]
    pub scenes: SceneSource,
}

fn d_image_size() -> u32 {
    448
}

impl Default for PerceptionConfig {
    fn default() -> Self {
        PerceptionConfig {
            source: PerceptionSource::default(),
            position: PositionMode::default(),
            file: None,
            images: None,
            image_size: d_image_size(),
            scenes: SceneSource::default(),
        }
    }
}
