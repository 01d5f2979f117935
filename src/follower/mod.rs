//! Trained instruction followers (Step 4): features shared by training and inference, the
//! ONNX models, training-data roll-outs, and the HTTP protocol for external models.
//!
//! # Layout
//! - [`text`]: tokens, clauses, directions and room words of an instruction.
//! - [`world`]: per-viewpoint objects (by heading) and house regions, precomputed per scan.
//! - [`features`]: the row contract between `scripts/train_followers.py` and Rust.
//! - [`model`]: an ONNX model directory loaded into ONNX Runtime; [`model::OnnxFollower`]
//!   is the pipeline's [`Follower`](crate::agent::flexvln::follower::Follower).
//! - [`dataset`]: imitation-learning roll-outs that write the training files.
//! - [`http`]: the JSON protocol to a follower served elsewhere (BEVBert, GridMM, ...).
//! - [`spec`]: `builtin:<name>`, `onnx:<path>`, `http:<url>` as written in configs.

pub mod cli;
pub mod dataset;
pub mod features;
pub mod http;
pub mod model;
pub mod spec;
pub mod text;
pub mod world;
