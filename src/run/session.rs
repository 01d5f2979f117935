//! A session: one actix system, one LLM gateway, one response cache and one set of rate
//! limits, serving one or more runs. `flexvln eval` is a session of one run; `flexvln sweep`
//! (see [`super::sweep`]) a session of many.
//!
//! ```text
//!                        ┌ run A: EpisodeActors → agent A's model actors → front A ┐
//!   (run, episode) queue ┤ run B: EpisodeActors → model actors → front B ├→ one Gateway ─→ provider
//!   `concurrency` at once└ run C: ...                         → front C ┘   (client, limiters,
//!                                                                            cache, halt state)
//! ```
//!
//! Each run keeps what makes it a run: its experiment config (so its own planner, verifier,
//! followers, ...), its directory, its `episodes.jsonl` and its `ledger.jsonl`. Each run's
//! model actors reach the gateway through the run's own supervised front
//! ([`LlmGatewayActor`]) holding a [`Gateway::for_run`] handle, which records the run's
//! calls in the run's ledger; all fronts live on one arbiter, where the gateway was built, so
//! the HTTP client and the limiters stay on their runtime. A front that crashes is restarted
//! with a new handle of the *same* gateway: the limiters keep what they counted (a fresh
//! limiter after a crash would let a burst through).
//!
//! Episodes are started in order, run after run, `concurrency` at a time across the session:
//! the next run's first episodes start while the previous run's last ones finish, so the
//! rate limit stays busy, and an interrupted sweep leaves at most a few runs partial. A run
//! is finished (submission, metrics) as soon as its last episode is recorded.
//!
//! A fatal error stops what it concerns: a run's own budget stops that run; a halted gateway
//! (bad key, no quota, unknown model, a shared limiter gone) or the session's budget stops
//! every run. Calls in flight finish and are recorded; `--resume` runs the rest.

use futures::StreamExt;
use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

use super::prepare::{ChaosPlan, EvalSummary, PreparedRun, SharedData};
use super::runtime::{Gateways, Runtime, RuntimePlan};
use super::EvalError;
use crate::actors::episode::EpisodeActor;
use crate::actors::gateway::{LlmGatewayActor, Status};
use crate::agents::{Agent, EndReason, EpisodeRecord};
use crate::benchmark::Episode;
use crate::llm::cache::ResponseCache;
use crate::llm::{Ledger, LlmConfig};

/// How a session runs.
pub struct SessionPlan {
    /// The gateway's models (the union of the runs'), retries and cache settings.
    pub llm: LlmConfig,
    pub cache: Arc<ResponseCache>,
    /// The ledger that counts everything the session spends (the runs' ledgers count into
    /// it); `max_usd` is checked against it.
    pub spend: Arc<Ledger>,
    pub max_usd: Option<f64>,
    /// This process is one of N shards: local rate limits are divided by N.
    pub limit_share: Option<u32>,
    /// Episodes in flight across all runs.
    pub concurrency: usize,
    pub progress: bool,
    pub chaos: Option<ChaosPlan>,
}

/// One run's part of the session while it executes.
struct Live {
    run: Option<PreparedRun>,
    agent: Arc<dyn Agent>,
    front: actix::Addr<LlmGatewayActor>,
    halted: Arc<AtomicBool>,
    remaining: usize,
    records: Vec<EpisodeRecord>,
    outcome: Option<Result<EvalSummary, EvalError>>,
}

pub struct Session;

type Outcomes = Vec<Result<EvalSummary, EvalError>>;

impl Session {
    /// Run every episode of `runs`; returns each run's summary (or the error that kept it
    /// from being written), in order. Blocks; runs its own actix system. An `Err` means no
    /// run could start (the gateway could not be built).
    pub fn run(shared: &SharedData, runs: Vec<PreparedRun>, plan: SessionPlan) -> Result<Outcomes, EvalError> {
        let total: usize = runs.iter().map(|r| r.episodes.len()).sum();
        let bar = if plan.progress {
            indicatif::ProgressBar::new(total as u64)
        } else {
            indicatif::ProgressBar::hidden()
        };
        bar.set_style(
            indicatif::ProgressStyle::with_template("{bar:30} {pos}/{len} episodes {msg} [{elapsed_precise}]")
                .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
        );
        let many = runs.len() > 1;
        // Local engines (spawn = true) serve the whole session; they log into the run's
        // directory (a sweep's: the directory holding its runs).
        let log_dir = match runs.first() {
            Some(r) if many => r
                .out
                .parent()
                .map(std::path::Path::to_path_buf)
                .unwrap_or_else(|| r.out.clone()),
            Some(r) => r.out.clone(),
            None => std::path::PathBuf::from("."),
        };
        let runtime = Runtime::start(RuntimePlan {
            llm: plan.llm.clone(),
            cache: plan.cache.clone(),
            spend: plan.spend.clone(),
            max_usd: plan.max_usd,
            limit_share: plan.limit_share,
            log_dir,
        })?;
        let (p, b) = (&plan, &bar);
        let out = runtime.block_on(|gateways| async move {
            let mut live = start_runs(&gateways, shared, runs, p).await?;
            drive(&gateways, &mut live, p, b, many).await;
            // Where each adaptive in-flight limit settled (all runs share the gateway).
            if let Some(l) = live.first() {
                crate::actors::gateway::log_in_flight_limits(&l.front).await;
            }
            Ok(live
                .into_iter()
                .map(|l| {
                    l.outcome
                        .unwrap_or_else(|| Err(EvalError::Selection("the run did not finish".into())))
                })
                .collect::<Vec<_>>())
        });
        bar.finish_and_clear();
        let engine_restarts = runtime.stop();
        out.map(|runs| {
            runs.into_iter()
                .map(|r| {
                    r.map(|mut s| {
                        s.engine_restarts = engine_restarts;
                        s.concurrency = plan.concurrency.max(1);
                        s
                    })
                })
                .collect()
        })
    }
}

/// Start every run's agent around its own gateway front.
async fn start_runs(
    gateways: &Gateways,
    shared: &SharedData,
    runs: Vec<PreparedRun>,
    plan: &SessionPlan,
) -> Result<Vec<Live>, EvalError> {
    let mut live: Vec<Live> = Vec::with_capacity(runs.len());
    for run in runs {
        let (agent, front) = gateways.agent(&run, &shared.prompts).await?;
        if let Some(p) = plan.chaos {
            spawn_chaos(agent.clone(), p);
        }
        let remaining = run.episodes.len();
        live.push(Live {
            run: Some(run),
            agent,
            front,
            halted: Arc::new(AtomicBool::new(false)),
            remaining,
            records: Vec::new(),
            outcome: None,
        });
    }
    Ok(live)
}

/// Every `plan.every`, make each of the agent's model actors (and the gateway) panic once.
fn spawn_chaos(agent: Arc<dyn Agent>, plan: ChaosPlan) {
    actix::spawn(async move {
        for _ in 0..plan.times {
            tokio::time::sleep(plan.every).await;
            agent.inject_panics();
        }
    });
}

/// Run the episodes, run after run, `concurrency` at a time; finish each run when its last
/// episode is recorded.
async fn drive(gateways: &Gateways, live: &mut [Live], plan: &SessionPlan, bar: &indicatif::ProgressBar, many: bool) {
    let all_halted = Arc::new(AtomicBool::new(false));
    let items: Vec<(usize, Episode)> = live
        .iter()
        .enumerate()
        .flat_map(|(i, l)| {
            l.run
                .as_ref()
                .map(|r| r.episodes.clone())
                .unwrap_or_default()
                .into_iter()
                .map(move |e| (i, e))
        })
        .collect();
    let starts: Vec<(Arc<dyn Agent>, Arc<AtomicBool>)> =
        live.iter().map(|l| (l.agent.clone(), l.halted.clone())).collect();
    let mut stream = futures::stream::iter(items)
        .map(|(i, ep)| {
            let (agent, halted) = starts[i].clone();
            let all_halted = all_halted.clone();
            async move {
                // After a fatal error no new episode of the run starts; those in
                // flight finish and are recorded.
                if all_halted.load(Ordering::SeqCst) || halted.load(Ordering::SeqCst) {
                    return (i, None);
                }
                let fallback = ep.instr_id.clone();
                let started = std::time::Instant::now();
                let rec = EpisodeActor::run(agent, ep).await.map(|mut rec| {
                    rec.elapsed_s = started.elapsed().as_secs_f64();
                    rec
                });
                (i, Some(rec.map_err(|_| fallback)))
            }
        })
        .buffer_unordered(plan.concurrency.max(1));
    // Runs with nothing left to do are finished at once.
    for l in live.iter_mut().filter(|l| l.remaining == 0) {
        finish(l, false).await;
    }
    let mut score = (0usize, 0usize);
    while let Some((i, r)) = stream.next().await {
        let l = &mut live[i];
        l.remaining -= 1;
        match r {
            Some(Err(id)) => tracing::error!(
                episode = %crate::redact::escape_control(&id),
                "episode actor ended without a record"
            ),
            Some(Ok(rec)) => record(l, rec, plan, &all_halted, &mut score, bar, gateways, many).await,
            None => {}
        }
        bar.inc(1);
        if l.remaining == 0 {
            finish(l, many).await;
        }
    }
}

/// A finished episode: halt what a fatal error concerns, append the record, show progress.
#[allow(clippy::too_many_arguments)]
async fn record(
    l: &mut Live,
    mut rec: EpisodeRecord,
    plan: &SessionPlan,
    all_halted: &AtomicBool,
    (successes, scored): &mut (usize, usize),
    bar: &indicatif::ProgressBar,
    gateways: &Gateways,
    many: bool,
) {
    if rec.end_reason == EndReason::Fatal && !l.halted.swap(true, Ordering::SeqCst) {
        // Provider text and ids: escaped before they reach the terminal.
        let why = crate::redact::for_terminal(rec.error.as_deref().unwrap_or("fatal error"));
        // A halted gateway or the session's budget concern every run.
        let gateway_halted = l.front.send(Status).await.map(|s| s.halted.is_some()).unwrap_or(false);
        let over_budget = plan.max_usd.is_some_and(|m| plan.spend.total_cost() >= m);
        if gateway_halted || over_budget {
            if !all_halted.swap(true, Ordering::SeqCst) {
                tracing::error!("stopping {}: {why}", if many { "every run" } else { "the run" });
            }
        } else {
            tracing::error!(
                "stopping run {}: {why}",
                l.run.as_ref().map(|r| r.name.as_str()).unwrap_or("?")
            );
        }
    }
    if let Some(run) = l.run.as_mut() {
        run.append(&mut rec);
        if let Some(ok) = run.success(&rec) {
            *scored += 1;
            *successes += usize::from(ok);
        }
    }
    let t = plan.spend.summary().total;
    let sr = if *scored > 0 {
        100.0 * *successes as f64 / *scored as f64
    } else {
        0.0
    };
    let name = if many {
        format!(
            "{} | ",
            crate::redact::escape_control(l.run.as_ref().map(|r| r.name.as_str()).unwrap_or(""))
        )
    } else {
        String::new()
    };
    bar.set_message(format!(
        "{name}SR {sr:.1}% | {} calls, {} tokens, ${:.4}, {} in flight",
        t.calls,
        t.total_tokens(),
        t.cost_usd,
        gateways.in_flight()
    ));
    l.records.push(rec);
}

/// Write a run's results (submission, metrics) once its last episode is recorded.
async fn finish(l: &mut Live, many: bool) {
    let n = l.agent.restarts().await;
    let records = std::mem::take(&mut l.records);
    l.outcome = l.run.take().map(|r| {
        let name = r.name.clone();
        let done = r.finish(records, n);
        if many {
            match &done {
                Ok(s) => tracing::info!(run = %name, episodes = s.episodes, "run finished"),
                Err(e) => tracing::error!(run = %name, "cannot write the run's results: {e}"),
            }
        }
        done
    });
}

/// The model keys of several experiments as one gateway's models: a key used by several
/// runs must mean the same model with the same settings everywhere. `Err` names the key,
/// the two runs and the settings that differ.
pub fn union_models<'a>(
    runs: impl IntoIterator<Item = (&'a str, &'a LlmConfig)>,
) -> Result<std::collections::BTreeMap<String, crate::llm::ModelConfig>, String> {
    let mut out: std::collections::BTreeMap<String, crate::llm::ModelConfig> = std::collections::BTreeMap::new();
    let mut first_user: HashMap<String, &str> = HashMap::new();
    for (run, llm) in runs {
        for (key, m) in &llm.models {
            match out.get(key) {
                None => {
                    out.insert(key.clone(), m.clone());
                    first_user.insert(key.clone(), run);
                }
                Some(have) if have == m => {}
                Some(have) => {
                    let (a, b) = (
                        serde_json::to_value(have).unwrap_or_default(),
                        serde_json::to_value(m).unwrap_or_default(),
                    );
                    let fields: Vec<String> = a
                        .as_object()
                        .into_iter()
                        .flatten()
                        .chain(b.as_object().into_iter().flatten())
                        .filter(|(k, _)| a.get(k.as_str()) != b.get(k.as_str()))
                        .map(|(k, _)| k.clone())
                        .collect::<std::collections::BTreeSet<_>>()
                        .into_iter()
                        .collect();
                    return Err(format!(
                        "model key `{key}` means different settings in runs `{}` and `{run}` (llm.models.{key}: {} differ); one gateway serves the whole sweep, so give them different keys or the same settings",
                        first_user.get(key).copied().unwrap_or("?"),
                        fields.join(", ")
                    ));
                }
            }
        }
    }
    Ok(out)
}
