//! `flexvln eval`: run a split with an agent into a run directory (a [`Session`] of one run).
//!
//! Local engines (`spawn = true` models) are started before the first episode and stopped
//! when the session ends; a crash of one during the run is recovered by its supervisor (see
//! [`crate::llm::engine`]).

use std::sync::Arc;

use super::prepare::{prepare, EvalOptions, EvalSummary, SharedData};
use super::session::{Session, SessionPlan};
use super::EvalError;
use crate::datadir::DataRoot;
use crate::llm::cache::ResponseCache;

/// Run the evaluation. Blocks; runs its own actix system (a [`Session`] of one run).
pub fn eval(root: &DataRoot, opts: &EvalOptions) -> Result<EvalSummary, EvalError> {
    let mut shared = SharedData::new(root)?;
    let run = prepare(&mut shared, opts, None)?;
    let llm = run.config.llm.clone();
    let plan = SessionPlan {
        cache: Arc::new(ResponseCache::new(llm.cache.mode, llm.cache.dir.clone())),
        spend: run.ledger.clone(),
        max_usd: opts.max_usd,
        limit_share: opts.shard.map(|(_, n)| n as u32),
        concurrency: opts.concurrency.unwrap_or(run.config.run.concurrency).max(1),
        progress: opts.progress,
        chaos: opts.chaos,
        llm,
    };
    let mut outcomes = Session::run(&shared, vec![run], plan)?;
    outcomes
        .pop()
        .ok_or_else(|| EvalError::Selection("the session returned no run".into()))?
}
