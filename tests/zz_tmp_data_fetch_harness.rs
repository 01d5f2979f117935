// TEMPORARY harness (deleted before hand-off): builds tests/data_fetch.rs alone.
#[path = "data_fetch.rs"]
mod data_fetch;
