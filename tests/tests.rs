//! The integration-test binary (one binary, one module per area, as in ripgrep).

mod support;

mod cli;
mod datasets;
mod env;
mod metrics;
mod official;
mod data_fetch;
mod llm;
mod agent_text;
mod render;
mod embedding;
mod pipeline;
mod structured;
mod engine;
mod followers;
mod report;
mod sweep;
mod rate_limits;
