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
use crate::prompts::PromptSet;

/// Run the evaluation. Blocks; runs its own actix system (a [`Session`] of one run). The
/// summary's [`super::RunEnd`] says whether every selected episode has an outcome.
pub fn eval(root: &DataRoot, opts: &EvalOptions) -> Result<EvalSummary, EvalError> {
    let prompts_dir = opts.prompts_dir.clone().unwrap_or_else(PromptSet::default_dir);
    let mut shared = SharedData::with_prompts(root, &prompts_dir)?;
    let run = prepare(&mut shared, opts, None, None)?;
    let llm = run.config.llm.clone();
    let (breaker, grace) = SessionPlan::stop_settings(&[&run.config.run]);
    let plan = SessionPlan {
        cache: Arc::new(ResponseCache::new(llm.cache.mode, run.cache_dir.clone())),
        spend: run.ledger.clone(),
        max_usd: opts.max_usd,
        limit_share: opts.shard.map(|(_, n)| n as u32),
        concurrency: run.concurrency,
        progress: opts.progress,
        chaos: opts.chaos,
        breaker,
        grace,
        resume_hint: format!("flexvln eval --resume {}", run.out.display()),
        llm,
    };
    let mut outcomes = Session::run(&shared, vec![run], plan)?;
    outcomes
        .pop()
        .ok_or_else(|| EvalError::Selection("the session returned no run".into()))?
}
