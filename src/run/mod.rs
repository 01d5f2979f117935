//! The run layer: experiments, run directories and the commands that fill them.
//!
//! - [`config`]: the experiment file ([`config::ExperimentConfig`], `extends`, the
//!   effective experiment's hash).
//! - [`dir`]: the run directory: claimed exclusively, locked, its typed manifest, records
//!   and results written atomically; the one rule for what a command may write where.
//! - [`preflight`]: the setup checks made before a run directory is claimed.
//! - [`prepare`]: a run made ready (episodes chosen, manifest written, resume read back) and
//!   finished (submission, metrics); [`prepare::SharedData`], what a session's runs load once.
//! - [`runtime`]: [`runtime::Runtime`], the one way to start and stop what runs need: local
//!   engines, the LLM gateway and its supervised fronts, the agents' model actors.
//! - [`session`]: one actix system executing prepared runs, `concurrency` episodes at a time.
//! - [`eval`](mod@eval) (`flexvln eval`), [`sweep`] (`flexvln sweep`), [`merge`]
//!   (`flexvln merge`), [`perceive`] (`flexvln perceive`): the commands.
//! - [`compare`]: run directories compared episode by episode (`flexvln compare`, the
//!   report's paired section, a sweep's differences to its base run).
//!
//! Dependencies go one way: `eval`/`sweep` → `session` → `runtime`, `prepare` → `dir`,
//! `config`; the agents ([`crate::agents`]) and the gateway ([`crate::llm`]) know nothing
//! of runs.

pub mod compare;
pub mod config;
pub mod dir;
pub mod eval;
pub mod exit;
pub mod merge;
pub mod perceive;
pub mod preflight;
pub mod prepare;
pub mod runtime;
pub mod session;
pub mod sweep;

pub use config::ExperimentConfig;
pub use dir::{
    config_uses_scenes, parse_episode_records, read_episode_records, submission_entries, DirError, ParsedRecords,
    ORACLE_NOTE, SCENES_NOTE,
};
pub use eval::eval;
pub use prepare::{
    check_limiters, prepare, ChaosPlan, EvalOptions, EvalSummary, PreparedRun, RunEnd, SharedData, StopCause,
};

use std::path::{Path, PathBuf};

#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    #[error(transparent)]
    Config(#[from] crate::llm::config::ConfigError),
    #[error(transparent)]
    Prompt(#[from] crate::prompts::PromptError),
    #[error(transparent)]
    Score(#[from] crate::benchmark::score::ScoreError),
    #[error(transparent)]
    Dataset(#[from] crate::benchmark::DatasetError),
    #[error(transparent)]
    Ledger(#[from] crate::llm::ledger::LedgerError),
    #[error(transparent)]
    Llm(#[from] crate::llm::LlmError),
    #[error(transparent)]
    Graph(#[from] crate::env::GraphError),
    #[error(transparent)]
    Engine(#[from] crate::llm::engine::EngineError),
    #[error(transparent)]
    Dir(#[from] DirError),
    #[error("{0}")]
    Embedding(String),
    #[error("{path}: {message}")]
    Io { path: PathBuf, message: String },
    #[error("{0}")]
    Selection(String),
}

#[allow(dead_code)]
fn io(path: &Path, e: impl std::fmt::Display) -> EvalError {
    EvalError::Io {
        path: path.to_path_buf(),
        message: e.to_string(),
    }
}
