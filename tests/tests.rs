//! The integration-test binary (one binary, one module per area, as in ripgrep).

mod support;

mod agent_text;
mod cli;
mod config_doc;
mod data_fetch;
mod datasets;
mod embedding;
mod engine;
mod env;
mod followers;
mod llm;
mod metrics;
mod navgpt;
mod official;
mod pipeline;
mod rate_limits;
mod render;
mod report;
mod retries;
mod secrets;
mod slurm;
mod stats;
mod structured;
mod sweep;
