//! The benchmark: datasets, official metrics, submissions and scoring.
//!
//! - [`episode`]: the one [`Episode`] type every dataset is loaded into.
//! - [`datasets`]: loaders for REVERIE (v1, data_v2), R2R, CVDN-target (reconstructed from
//!   NDH) and SOON.
//! - [`objects`]: the REVERIE object annotations (`BBoxes.json`) as an index.
//! - [`metrics`]: per-episode metrics exactly as the official evaluators compute them, and
//!   their aggregation (summed, then divided; never averages of averages).
//! - [`submission`]: the official submission formats, parsed and validated.
//! - [`score`]: `flexvln score`: a submission against a split.
//! - [`stats`]: bootstrap confidence intervals of the aggregates, over episodes or scans.
//! - [`compare`]: paired comparison of two runs (differences, intervals, McNemar and
//!   sign-flip tests).
//! - [`record`]: typed access to JSON records with errors that name file, record and field.

pub mod compare;
pub mod datasets;
pub mod episode;
pub mod metrics;
pub mod objects;
pub mod record;
pub mod score;
pub mod stats;
pub mod submission;
pub mod subset;

pub use episode::{DatasetKind, Episode, Goal, SoonTarget};
pub use record::DatasetError;
