//! The binary's clap code beyond `main.rs` (not part of the library): the `data` and
//! `follower` subcommands.

pub mod data;
pub mod follower;
