//! The FlexVLN agent's text layer: what the actors say to the models and how they read the
//! answers. Everything here is a pure function of its inputs, so each step of the pipeline
//! can be tested without a model.
//!
//! - [`observation`]: Step 1's observation text from annotated objects (the `annotations`
//!   perception source).
//! - [`precomputed`]: Step 1's `precomputed` source (observations made offline).
//! - [`describe`]: moves as text: the candidate actions of the arbiter's multiple-choice
//!   question and the navigation history (trajectory descriptions #1 and #2).
//! - [`planner`]: Step 2's strict parser (Thought / Direction / Guidance, or `Finished!`) and
//!   the action-space check.
//! - [`verifier`]: Step 3's feasibility verdict.
//! - [`follower`]: Step 4's followers (a built-in keyword follower) and the ensemble rule.
//! - [`arbiter`]: Step 4's multiple-choice question and its answer.
//! - [`locator`]: Step 5's target phrase.

pub mod arbiter;
pub mod describe;
pub mod follower;
pub mod locator;
pub mod observation;
pub mod planner;
pub mod precomputed;
pub mod verifier;
