//! Every actix actor of the system, supervised (see `docs/architecture.md` for the
//! supervision tree and one episode's message flow).
//!
//! This directory is compiled into the library through
//! `#[path = "../actors/mod.rs"] pub mod actors;` in `src/lib.rs` (a separate crate would
//! depend on the library while the library spawns the actors: a cycle). Each agent room's
//! module doc names its actor file here, and re-exports it, so the room stays the one place
//! to read.
//!
//! - [`gateway`]: [`gateway::LlmGatewayActor`], the LLM gateway and rate limiter, on its
//!   own arbiter; every LLM call of every role goes through it.
//! - [`episode`]: [`episode::EpisodeActor`], one per episode: it drives an
//!   [`Agent`](crate::agents::Agent) through one episode.
//! - [`flexvln`]: the FlexVLN agent's model actors: perception (Step 1), the MLLM verifier
//!   (Step 3), one per follower model (Step 4), the locator's similarity model (Step 5).
//! - [`supervision`]: what they share ([`supervision::ModelError`], the panic guard, the
//!   crash-test hooks, [`supervision::ask_actor`]).
//!
//! An actor exists only where supervision needs one: a model that is loaded, can crash and
//! must be restarted (followers, locator, perception), blocks its thread (the locator's ort
//! inference, the ONNX followers on a `SyncArbiter`), or holds state that outlives a call
//! (the gateway's limiters). The planner, the arbiter and the locator's target phrase are
//! LLM calls that hold nothing: they go straight to the gateway actor, which is the
//! supervised part. The ensemble is a function of the followers' proposals, not an actor.
//!
//! Rules every actor here follows (actix 0.13): a panic never reaches actix (handlers catch
//! it and stop the actor, so its `Supervisor` restarts it), `restarting()` resets the reused
//! actor value, and callers use `send()` (which respects the mailbox bound) rather than
//! `do_send`.

pub mod episode;
pub mod flexvln;
pub mod gateway;
pub mod supervision;
