//! Supervised actix actors of the FlexVLN pipeline.
//!
//! This directory is compiled into the library through
//! `#[path = "../actors/mod.rs"] pub mod actors;` in `src/lib.rs` (a separate crate would
//! depend on the library while the library spawns the actors: a cycle).
//!
//! The environment, datasets and metrics that the actors use are in `src/`; the actors
//! themselves (episode, perception, LLM gateway, verifier, follower models) arrive with the
//! pipeline work and are not part of this release.
