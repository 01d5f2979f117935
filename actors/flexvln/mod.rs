//! The FlexVLN agent's model actors, one file per room of
//! [`crate::agents::flexvln`]:
//!
//! - [`perception`]: [`perception::PerceptionActor`] (Step 1).
//! - [`verifier`]: [`verifier::VerifierActor`], the MLLM verifier (Step 3).
//! - [`followers`]: one actor (or ONNX worker pool) per follower model (Step 4).
//! - [`locator`]: [`locator::LocatorActor`], the similarity model on its own arbiter (Step 5).

pub mod followers;
pub mod locator;
pub mod perception;
pub mod verifier;
