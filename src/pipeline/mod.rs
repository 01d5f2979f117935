//! The FlexVLN pipeline: experiment configuration, the episode state machine, and
//! `flexvln eval`'s run directory.

pub mod config;
pub mod episode;
pub mod merge;
pub mod perceive;
pub mod run;
pub mod scripted;
pub mod session;
pub mod sweep;
pub mod vlm;
