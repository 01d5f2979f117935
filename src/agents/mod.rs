//! Agents: what produces trajectories.
//!
//! - [`Agent`]: the interface the episode actor ([`crate::actors::episode::EpisodeActor`])
//!   drives: one episode in, one [`EpisodeRecord`] out. An agent owns its rooms and their
//!   model actors; the run layer ([`crate::run`]) starts it for a run and hands it episodes.
//! - [`flexvln`]: the FlexVLN agent (Steps 1–5, one room per paper component).
//! - [`baseline`]: the sanity baselines of `flexvln baseline` (shortest-path oracle, seeded
//!   random walk), which write submissions directly and need no actors.
//! - [`record`]: the episode record every agent writes (`episodes.jsonl`).
//!
//! A second LLM agent goes in its own folder beside `flexvln/`, implements [`Agent`], and is
//! chosen by the run layer from `run.mode`.

pub mod baseline;
pub mod flexvln;
pub mod record;

pub use baseline::{BaselineAgent, BaselineError};
pub use record::{EndReason, EpisodeRecord, MoveRecord, PlanRecord};

use futures::future::LocalBoxFuture;

use crate::benchmark::Episode;

/// An agent started for one run: its rooms, their model actors and whatever they share
/// across the run's episodes (memos). Runs inside the run's actix system.
pub trait Agent: Send + Sync {
    /// Walk one episode to its record. Never fails: an error ends the episode with a reason
    /// ([`EndReason::Error`], or [`EndReason::Fatal`] when the whole run must stop).
    fn episode(&self, episode: Episode) -> LocalBoxFuture<'static, EpisodeRecord>;
    /// Restarts of the agent's supervised model actors so far (the run summary counts them).
    fn restarts(&self) -> LocalBoxFuture<'static, u32>;
    /// Crash test: make each of the agent's model actors panic once.
    fn inject_panics(&self);
}
