//! Supervised actix actors of the FlexVLN pipeline.
//!
//! This directory is compiled into the library through
//! `#[path = "../actors/mod.rs"] pub mod actors;` in `src/lib.rs` (a separate crate would
//! depend on the library while the library spawns the actors: a cycle).
//!
//! - [`gateway`]: [`gateway::LlmGatewayActor`], the LLM gateway and rate limiter.
//! - [`episode`]: [`episode::EpisodeActor`], one per episode.
//! - [`models`]: the perception, planner, verifier, follower, ensemble and locator actors.
//! - [`followers`]: trained ONNX followers on a SyncArbiter, remote (HTTP) followers, and
//!   [`followers::FollowerHandle`], which the ensemble asks whatever the kind.
//!
//! Rules every actor here follows (actix 0.13): a panic never reaches actix (handlers catch
//! it and stop the actor, so its `Supervisor` restarts it), `restarting()` resets the reused
//! actor value, and callers use `send()` (which respects the mailbox bound) rather than
//! `do_send`.

pub mod episode;
pub mod followers;
pub mod gateway;
pub mod models;
