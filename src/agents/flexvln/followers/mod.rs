//! Step 4, the instruction followers: the room of the models, the ensemble and the arbiter.
//!
//! # Layout
//! - here: [`Ensemble`], the run's followers in order: every follower's [`Proposal`] for a
//!   step, asked at once, and the end of an episode's remote sessions.
//! - [`ensemble`]: [`Choice`], [`Proposal`], the ensemble rule ([`decide`]: agreement, or
//!   arbitrate among the distinct choices) and the paper's summed-logit "Ensemble"
//!   ([`summed`]); the [`Follower`] trait and the built-in keyword follower.
//! - [`arbiter`]: the LLM role asked when the followers disagree (its multiple-choice
//!   question over `{directional phrase} to {object}, facing toward {scene}` options, schema
//!   and parser).
//! - [`text`]: tokens, clauses, directions and room words of an instruction.
//! - [`world`]: per-viewpoint objects (by heading) and house regions, precomputed per scan.
//! - [`features`]: the row contract between `scripts/train_followers.py` and Rust.
//! - [`model`]: an ONNX model directory loaded into ONNX Runtime; [`model::OnnxFollower`]
//!   is a [`Follower`].
//! - [`dataset`]: imitation-learning roll-outs that write the training files.
//! - [`http`]: the JSON protocol to a follower served elsewhere (BEVBert, GridMM, ...).
//! - [`spec`]: `builtin:<name>`, `onnx:<path>`, `http:<url>` as written in configs.
//! - [`config`]: the `[follower]` section.
//! - their actors: `actors/flexvln/followers.rs`, one per follower model (in-process,
//!   an ONNX worker pool on a `SyncArbiter`, or an HTTP client), behind one
//!   [`FollowerHandle`].
//!
//! The ensemble is no actor: it holds nothing but the followers' handles, and asking them
//! is a join over their actors.

pub mod arbiter;
pub mod config;
pub mod dataset;
pub mod ensemble;
pub mod features;
pub mod http;
pub mod model;
pub mod spec;
pub mod text;
pub mod world;

pub use crate::actors::flexvln::followers::{start_followers, Follow, FollowerActor, FollowerFactory, FollowerHandle};
pub use config::{EnsembleMode, FollowerConfig};
pub use ensemble::{
    clause_direction, decide, summed, Choice, Decision, Follower, FollowerInput, KeywordFollower, Proposal,
};
pub use features::TextKind;

use std::collections::HashMap;
use std::path::Path;
use std::sync::Arc;

use crate::actors::supervision::ModelError;
use crate::benchmark::objects::ObjectIndex;
use crate::env::NavGraph;

/// The followers of a run, in the order the experiment names them.
#[derive(Clone)]
pub struct Ensemble {
    followers: Vec<FollowerHandle>,
}

impl Ensemble {
    /// Start the followers an experiment names (see [`start_followers`]).
    pub fn start(
        cfg: &FollowerConfig,
        config_dir: &Path,
        graphs: Arc<HashMap<String, Arc<NavGraph>>>,
        objects: Arc<ObjectIndex>,
        world: Option<Arc<world::FollowerWorld>>,
    ) -> Result<Ensemble, String> {
        Ok(Ensemble::of(start_followers(cfg, config_dir, graphs, objects, world)?))
    }

    pub fn of(followers: Vec<FollowerHandle>) -> Ensemble {
        Ensemble { followers }
    }

    /// Every follower's proposal for this step, in follower order (each asked again while
    /// its actor restarts after a crash).
    pub async fn propose(&self, step: &Follow) -> Result<Vec<Proposal>, ModelError> {
        let asks = self.followers.iter().map(|f| f.follow(step));
        futures::future::join_all(asks).await.into_iter().collect()
    }

    /// The episode is over: remote followers close its session.
    pub fn end_episode(&self, episode: &str) {
        for f in &self.followers {
            f.end_episode(episode);
        }
    }

    pub async fn restarts(&self) -> u32 {
        let mut n = 0;
        for f in &self.followers {
            n += f.restarts().await;
        }
        n
    }

    pub fn inject_panics(&self) {
        for f in &self.followers {
            f.inject_panic();
        }
    }
}
