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
//! Only outcomes of the agent are recorded (`episodes.jsonl`) and scored; an episode that
//! ended on an outage or a missing input, or that a fatal stop cut short, goes to
//! `failures.jsonl` and runs again on `--resume`. What stops early, and what it concerns:
//!
//! - a run's own budget stops that run; the session's budget, a halted gateway (bad key, no
//!   quota, unknown model, a shared limiter gone) stops every run;
//! - the circuit breaker: `run.breaker_consecutive_failures` episodes in a row (across the
//!   session) that failed on infrastructure stop every run, naming the last cause;
//! - SIGINT / SIGTERM: no new episode starts, the episodes in flight get `run.stop_grace_s`
//!   to finish and be recorded, the ledger is flushed and the way to resume printed; a
//!   second signal exits at once;
//! - a record that cannot be written stops every run.
//!
//! No new episode starts after a stop; the runs' results are written over what they have.

use futures::StreamExt;
use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use super::prepare::{ChaosPlan, EvalSummary, PreparedRun, SharedData, StopCause};
use super::runtime::{Gateways, Runtime, RuntimePlan};
use super::EvalError;
use crate::actors::episode::EpisodeActor;
use crate::actors::gateway::LlmGatewayActor;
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
    /// The circuit breaker: stop the session after this many consecutive episodes that
    /// failed on infrastructure (0: never).
    pub breaker: u32,
    /// After SIGINT or SIGTERM, how long episodes in flight may still finish.
    pub grace: Duration,
    /// What to print after a stop so that the user can continue (`flexvln eval --resume …`).
    pub resume_hint: String,
}

/// Defaults of the experiment's `[run]` keys the session reads.
impl SessionPlan {
    /// The breaker and the grace period of a session of `runs` (the smallest of theirs).
    pub fn stop_settings(runs: &[&super::config::RunConfig]) -> (u32, Duration) {
        let breaker = runs.iter().map(|r| r.breaker_consecutive_failures).min().unwrap_or(5);
        let grace = runs.iter().map(|r| r.stop_grace_s).fold(f64::INFINITY, f64::min);
        let grace = if grace.is_finite() { grace } else { 30.0 };
        (breaker, Duration::from_secs_f64(grace.max(0.0)))
    }
}

/// One run's part of the session while it executes.
struct Live {
    run: Option<PreparedRun>,
    agent: Arc<dyn Agent>,
    /// Why this run stopped early (its own budget); the session's stop covers the rest.
    stopped: Arc<Mutex<Option<StopCause>>>,
    /// The run's gateway front (its in-flight limits are logged at the end).
    front: actix::Addr<LlmGatewayActor>,
    remaining: usize,
    records: Vec<EpisodeRecord>,
    failed: Vec<EpisodeRecord>,
    outcome: Option<Result<EvalSummary, EvalError>>,
}

/// Why the whole session stops (first cause wins), shared with the episodes' starts.
#[derive(Clone, Default)]
struct SessionStop {
    flag: Arc<AtomicBool>,
    cause: Arc<Mutex<Option<StopCause>>>,
}

impl SessionStop {
    /// Stop the session for `cause`; false when it was stopped already.
    fn stop(&self, cause: StopCause) -> bool {
        let mut c = self.cause.lock().unwrap_or_else(|p| p.into_inner());
        if c.is_some() {
            return false;
        }
        *c = Some(cause);
        self.flag.store(true, Ordering::SeqCst);
        true
    }
    fn stopped(&self) -> bool {
        self.flag.load(Ordering::SeqCst)
    }
    fn cause(&self) -> Option<StopCause> {
        self.cause.lock().unwrap_or_else(|p| p.into_inner()).clone()
    }
}

pub struct Session;

type Outcomes = Vec<Result<EvalSummary, EvalError>>;

impl Session {
    /// Run every episode of `runs`; returns each run's summary (or the error that kept it
    /// from being written), in order. Blocks; runs its own actix system. An `Err` means no
    /// run could start (the gateway or an agent could not be started): the runs' fresh
    /// directories are removed again.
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
        let runtime = match Runtime::start(RuntimePlan {
            llm: plan.llm.clone(),
            cache: plan.cache.clone(),
            spend: plan.spend.clone(),
            max_usd: plan.max_usd,
            limit_share: plan.limit_share,
            log_dir,
        }) {
            Ok(r) => r,
            Err(e) => {
                runs.into_iter().for_each(PreparedRun::abandon);
                return Err(e.into());
            }
        };
        let (p, b) = (&plan, &bar);
        let out = runtime.block_on(|gateways| async move {
            let mut live = start_runs(&gateways, shared, runs, p).await?;
            let stop = SessionStop::default();
            watch_signals(stop.clone(), p.grace, p.resume_hint.clone());
            drive(&gateways, &mut live, p, b, many, &stop).await;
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

/// Start every run's agent around its own gateway front. When one cannot start, no run
/// has started an episode: every run's fresh directory is removed again.
async fn start_runs(
    gateways: &Gateways,
    shared: &SharedData,
    runs: Vec<PreparedRun>,
    plan: &SessionPlan,
) -> Result<Vec<Live>, EvalError> {
    let mut started: Vec<(Arc<dyn Agent>, actix::Addr<LlmGatewayActor>)> = Vec::with_capacity(runs.len());
    for run in &runs {
        match gateways.agent(run, &shared.prompts).await {
            Ok(a) => started.push(a),
            Err(e) => {
                runs.into_iter().for_each(PreparedRun::abandon);
                return Err(e);
            }
        }
    }
    let mut live: Vec<Live> = Vec::with_capacity(runs.len());
    for (run, (agent, front)) in runs.into_iter().zip(started) {
        if let Some(p) = plan.chaos {
            spawn_chaos(agent.clone(), p);
        }
        let remaining = run.episodes.len();
        live.push(Live {
            run: Some(run),
            agent,
            stopped: Arc::new(Mutex::new(None)),
            front,
            remaining,
            records: Vec::new(),
            failed: Vec::new(),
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

/// SIGINT / SIGTERM: the first stops the session (no new episode starts; those in flight
/// get the grace period); a second exits at once.
fn watch_signals(stop: SessionStop, grace: Duration, resume_hint: String) {
    use tokio::signal::unix::{signal, SignalKind};
    let (Ok(mut term), Ok(mut int)) = (signal(SignalKind::terminate()), signal(SignalKind::interrupt())) else {
        tracing::warn!("cannot watch SIGINT/SIGTERM: a signal stops the run at once");
        return;
    };
    actix::spawn(async move {
        let mut seen = 0;
        loop {
            let n = tokio::select! {
                _ = term.recv() => libc::SIGTERM,
                _ = int.recv() => libc::SIGINT,
            };
            seen += 1;
            if seen == 1 && stop.stop(StopCause::Signal(n)) {
                eprintln!(
                    "\n{}: stopping: no new episode starts; the episodes in flight get {:.0} s to finish (a second signal exits at once)",
                    super::prepare::signal_name(n),
                    grace.as_secs_f64()
                );
            } else {
                eprintln!(
                    "\n{}: exiting now; the records written so far are kept: {resume_hint}",
                    super::prepare::signal_name(n)
                );
                std::process::exit(128 + n);
            }
        }
    });
}

/// Run the episodes, run after run, `concurrency` at a time; finish each run when its last
/// episode is recorded (or, after a stop, when the episodes in flight are done or the grace
/// period is over).
async fn drive(
    gateways: &Gateways,
    live: &mut [Live],
    plan: &SessionPlan,
    bar: &indicatif::ProgressBar,
    many: bool,
    stop: &SessionStop,
) {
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
    type Start = (Arc<dyn Agent>, Arc<Mutex<Option<StopCause>>>);
    let starts: Vec<Start> = live.iter().map(|l| (l.agent.clone(), l.stopped.clone())).collect();
    let mut stream = futures::stream::iter(items)
        .map(|(i, ep)| {
            let (agent, run_stopped) = starts[i].clone();
            let stop = stop.clone();
            async move {
                // After a stop no new episode starts; those in flight finish (or the grace
                // period ends them) and are recorded.
                let run_stopped = run_stopped.lock().map(|c| c.is_some()).unwrap_or(true);
                if stop.stopped() || run_stopped {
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
        finish(l, stop, false).await;
    }
    let mut progress = Progress::default();
    let mut deadline: Option<tokio::time::Instant> = None;
    loop {
        if deadline.is_none() && matches!(stop.cause(), Some(StopCause::Signal(_))) {
            deadline = Some(tokio::time::Instant::now() + plan.grace);
        }
        let next = match deadline {
            Some(d) => tokio::select! {
                n = stream.next() => n,
                _ = tokio::time::sleep_until(d) => {
                    tracing::warn!("the grace period is over: the episodes still in flight are not recorded");
                    break;
                }
            },
            // Wake up now and then to see a signal's stop.
            None => tokio::select! {
                n = stream.next() => n,
                _ = tokio::time::sleep(Duration::from_millis(200)) => continue,
            },
        };
        let Some((i, r)) = next else { break };
        let l = &mut live[i];
        l.remaining -= 1;
        match r {
            Some(Err(id)) => tracing::error!(
                episode = %crate::redact::escape_control(&id),
                "episode actor ended without a record"
            ),
            Some(Ok(rec)) => record(l, rec, plan, stop, &mut progress, bar, gateways, many).await,
            None => {}
        }
        bar.inc(1);
        if l.remaining == 0 {
            finish(l, stop, many).await;
        }
    }
    drop(stream);
    // A stop ended the session before every run's last episode: write what they have.
    for l in live.iter_mut().filter(|l| l.outcome.is_none()) {
        finish(l, stop, many).await;
    }
}

/// Counts for the progress line and the circuit breaker.
#[derive(Default)]
struct Progress {
    successes: usize,
    scored: usize,
    /// Episodes in a row, across the session, that failed on infrastructure.
    consecutive_failures: u32,
}

/// An episode ended: record it (outcome or failure), stop what a fatal error, the budget, the
/// breaker or a failed write concerns, show progress.
#[allow(clippy::too_many_arguments)]
async fn record(
    l: &mut Live,
    mut rec: EpisodeRecord,
    plan: &SessionPlan,
    stop: &SessionStop,
    progress: &mut Progress,
    bar: &indicatif::ProgressBar,
    gateways: &Gateways,
    many: bool,
) {
    let name = l.run.as_ref().map(|r| r.name.clone()).unwrap_or_default();
    // Provider text and ids: escaped (and keys masked) before they reach the terminal.
    let why = || crate::redact::for_terminal(rec.error.as_deref().unwrap_or(rec.end_reason.as_str()));
    match rec.end_reason {
        EndReason::Infrastructure => {
            progress.consecutive_failures += 1;
            tracing::warn!(episode = %crate::redact::escape_control(&rec.instr_id), "not recorded (an outage, run again by --resume): {}", why());
            if plan.breaker > 0 && progress.consecutive_failures >= plan.breaker {
                let cause = StopCause::Breaker {
                    failures: progress.consecutive_failures,
                    last: why(),
                };
                if stop.stop(cause.clone()) {
                    tracing::error!("stopping {}: {cause}", if many { "every run" } else { "the run" });
                }
            }
        }
        EndReason::Fatal | EndReason::Budget => {
            let budget = rec.end_reason == EndReason::Budget;
            let cause = if budget {
                StopCause::Budget(why())
            } else {
                StopCause::Fatal(why())
            };
            // The session's budget or a halted gateway concern every run; a run's own budget
            // only that run.
            let session_budget = plan.max_usd.is_some_and(|m| plan.spend.total_cost() >= m);
            if budget && !session_budget {
                let mut s = l.stopped.lock().unwrap_or_else(|p| p.into_inner());
                if s.is_none() {
                    tracing::error!("stopping run {}: {cause}", crate::redact::escape_control(&name));
                    *s = Some(cause);
                }
            } else if stop.stop(cause.clone()) {
                tracing::error!("stopping {}: {cause}", if many { "every run" } else { "the run" });
            }
        }
        _ => progress.consecutive_failures = 0,
    }
    if let Some(run) = l.run.as_mut() {
        if let Err(e) = run.append(&mut rec) {
            let cause = StopCause::Write(e.to_string());
            if stop.stop(cause.clone()) {
                tracing::error!("stopping: {cause}");
            }
        } else if rec.end_reason.is_outcome() {
            if let Some(ok) = run.success(&rec) {
                progress.scored += 1;
                progress.successes += usize::from(ok);
            }
        }
    }
    let t = plan.spend.summary().total;
    let sr = if progress.scored > 0 {
        100.0 * progress.successes as f64 / progress.scored as f64
    } else {
        0.0
    };
    let shown = if many {
        format!("{} | ", crate::redact::escape_control(&name))
    } else {
        String::new()
    };
    bar.set_message(format!(
        "{shown}SR {sr:.1}% | {} calls, {} tokens, ${:.4}, {} in flight",
        t.calls,
        t.total_tokens(),
        t.cost_usd,
        gateways.in_flight()
    ));
    if rec.end_reason.is_outcome() {
        l.records.push(rec);
    } else {
        l.failed.push(rec);
    }
}

/// Write a run's results (submission, metrics) once its last episode is recorded, or once a
/// stop ended the session.
async fn finish(l: &mut Live, stop: &SessionStop, many: bool) {
    let n = l.agent.restarts().await;
    let records = std::mem::take(&mut l.records);
    let failed = std::mem::take(&mut l.failed);
    let own = l.stopped.lock().ok().and_then(|c| c.clone());
    let cause = stop.cause().or(own);
    l.outcome = l.run.take().map(|r| {
        let name = r.name.clone();
        let done = r.finish(records, failed, cause, n);
        if many {
            match &done {
                Ok(s) => {
                    tracing::info!(run = %crate::redact::escape_control(&name), episodes = s.episodes, "run finished")
                }
                Err(e) => {
                    tracing::error!(run = %crate::redact::escape_control(&name), "cannot write the run's results: {e}")
                }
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
