//! The environment: what an agent can do in a scan, independent of any dataset.
//!
//! - [`graph`]: [`NavGraph`], one scan's navigation graph with all-pairs shortest paths.
//! - [`store`]: [`GraphStore`], lazily loads and shares graphs read-only across threads.
//! - [`geometry`]: headings and elevations in the Matterport3D simulator's conventions.
//! - [`actions`]: the paper's rules that turn a move into a directional phrase.

pub mod actions;
pub mod geometry;
pub mod graph;
pub mod store;

pub use actions::{describe_move, MoveDirection};
pub use graph::{GraphError, NavGraph, NodeIx};
pub use store::GraphStore;
