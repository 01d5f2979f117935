//! Agents: what produces trajectories. For now the sanity baselines of
//! `flexvln baseline`; the FlexVLN agent itself runs as actors (see [`crate::actors`]).

pub mod baseline;
pub mod flexvln;

pub use baseline::{BaselineAgent, BaselineError};
