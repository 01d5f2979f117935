//! `flexvln eval`: run a split with the FlexVLN pipeline into a run directory.
//!
//! ```text
//! <out>/manifest.json     config (and its hash), prompt hashes, models, git revision, episode list, start time
//! <out>/episodes.jsonl    one EpisodeRecord per finished episode (appended, fsynced)
//! <out>/ledger.jsonl      the gateway's per-call ledger
//! <out>/submission.json   the official submission file of the dataset
//! <out>/metrics.json      `flexvln score --json` of the submission (same code)
//! ```

use futures::StreamExt;
use serde_json::json;
use sha2::{Digest, Sha256};
use std::collections::HashMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use crate::actors::episode::EpisodeActor;
use crate::actors::gateway::{GatewayFactory, LlmGatewayActor};
use crate::benchmark::objects::ObjectIndex;
use crate::benchmark::score::{score_entries, ScoreOptions, ScoringContext};
use crate::benchmark::submission;
use crate::datadir::DataRoot;
use crate::llm::cache::ResponseCache;
use crate::llm::{ExperimentConfig, Gateway, GatewayOptions, Ledger};
use crate::models::embedding::TextEmbedder;
use crate::pipeline::config::Ranker;
use crate::pipeline::episode::{EpisodeRecord, ModelActors, PipelineContext};
use crate::prompts::PromptSet;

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
    #[error("{0}")]
    Embedding(String),
    #[error("{path}: {message}")]
    Io { path: PathBuf, message: String },
    #[error("{0}")]
    Selection(String),
}

fn io(path: &Path, e: impl std::fmt::Display) -> EvalError {
    EvalError::Io { path: path.to_path_buf(), message: e.to_string() }
}

#[derive(Debug, Clone, Default)]
pub struct EvalOptions {
    pub config: PathBuf,
    pub out: PathBuf,
    pub limit: Option<usize>,
    pub episodes: Option<Vec<String>>,
    pub concurrency: Option<usize>,
    pub max_usd: Option<f64>,
    pub progress: bool,
    /// Crash test: inject panics into every model actor during the run.
    #[doc(hidden)]
    pub chaos: Option<ChaosPlan>,
}

/// When and how often the crash test makes the model actors panic.
#[doc(hidden)]
#[derive(Debug, Clone, Copy)]
pub struct ChaosPlan {
    pub every: std::time::Duration,
    pub times: u32,
}

/// Every `plan.every`, make each model actor (and the gateway) panic once.
fn spawn_chaos(models: ModelActors, plan: ChaosPlan) {
    use crate::actors::models::InjectPanic;
    actix::spawn(async move {
        for _ in 0..plan.times {
            tokio::time::sleep(plan.every).await;
            models.perception.do_send(InjectPanic);
            for f in &models.followers {
                f.do_send(InjectPanic);
            }
            models.ensemble.do_send(InjectPanic);
            models.planner.do_send(InjectPanic);
            models.verifier.do_send(InjectPanic);
            if let Some(l) = &models.locator {
                l.do_send(InjectPanic);
            }
            models.gateway.do_send(crate::actors::gateway::InjectPanic);
        }
    });
}

/// What a finished run reports.
#[derive(Debug, Clone)]
pub struct EvalSummary {
    pub out: PathBuf,
    pub episodes: usize,
    pub metrics: serde_json::Value,
    pub ledger: crate::llm::LedgerSummary,
    pub end_reasons: std::collections::BTreeMap<String, usize>,
    pub wall_s: f64,
    /// Restarts of the supervised model actors and the gateway during the run.
    pub model_restarts: u32,
}

/// Total restarts of the model actors and the gateway.
async fn restarts(m: &ModelActors) -> u32 {
    use crate::actors::models::Restarts;
    let mut n = m.perception.send(Restarts).await.unwrap_or(0)
        + m.ensemble.send(Restarts).await.unwrap_or(0)
        + m.planner.send(Restarts).await.unwrap_or(0)
        + m.verifier.send(Restarts).await.unwrap_or(0);
    for f in &m.followers {
        n += f.send(Restarts).await.unwrap_or(0);
    }
    if let Some(l) = &m.locator {
        n += l.send(Restarts).await.unwrap_or(0);
    }
    n + m.gateway.send(crate::actors::gateway::Status).await.map(|s| s.restarts).unwrap_or(0)
}

/// Write `bytes` to `path` atomically.
fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), EvalError> {
    let tmp = path.with_extension("tmp");
    std::fs::write(&tmp, bytes).map_err(|e| io(&tmp, e))?;
    std::fs::rename(&tmp, path).map_err(|e| io(path, e))
}

fn git_revision() -> Option<String> {
    let out = std::process::Command::new("git").args(["rev-parse", "HEAD"]).current_dir(env!("CARGO_MANIFEST_DIR")).output().ok()?;
    out.status.success().then(|| String::from_utf8_lossy(&out.stdout).trim().to_string())
}

/// Run the evaluation. Blocks; runs its own actix system.
pub fn eval(root: &DataRoot, opts: &EvalOptions) -> Result<EvalSummary, EvalError> {
    let started = std::time::Instant::now();
    let config = ExperimentConfig::load(&opts.config)?;
    config.check_roles(&opts.config)?;
    let config_text = std::fs::read(&opts.config).map_err(|e| io(&opts.config, e))?;
    let prompts = PromptSet::load(&PromptSet::default_dir())?;
    let kind = config.run.dataset.kind();
    let scoring = ScoringContext::load(root, kind, &config.run.split)?;
    let objects = match &scoring.objects {
        Some(o) => o.clone(),
        None => Arc::new(ObjectIndex::load(&root.reverie_bboxes())?),
    };
    // Episode selection.
    let mut episodes = scoring.episodes.clone();
    if let Some(ids) = &opts.episodes {
        let known: std::collections::HashSet<&str> = episodes.iter().map(|e| e.instr_id.as_str()).collect();
        if let Some(bad) = ids.iter().find(|i| !known.contains(i.as_str())) {
            return Err(EvalError::Selection(format!("--episodes: `{bad}` is not an episode of {kind} {}", config.run.split)));
        }
        episodes.retain(|e| ids.contains(&e.instr_id));
    }
    if let Some(n) = opts.limit {
        episodes.truncate(n);
    }
    let embedder: Option<crate::actors::models::EmbedderFactory> = match (config.locator.ranker, kind) {
        (Ranker::Minilm, crate::benchmark::DatasetKind::Reverie) => {
            // Load once here so that a missing model is an error before any episode runs;
            // the actor reuses it, and reloads only after a crash.
            let first = Arc::new(TextEmbedder::load(&TextEmbedder::default_dir()).map_err(|e| EvalError::Embedding(e.to_string()))?);
            Some(Arc::new(move || Ok(first.clone())))
        }
        _ => None,
    };
    let precomputed = match (&config.perception.source, &config.perception.file) {
        (crate::pipeline::config::PerceptionSource::Precomputed, Some(f)) => {
            // Relative to the experiment file.
            let f = if f.is_relative() { opts.config.parent().unwrap_or(Path::new(".")).join(f) } else { f.clone() };
            Some(Arc::new(crate::agent::flexvln::precomputed::PrecomputedObservations::load(&f)?))
        }
        _ => None,
    };
    std::fs::create_dir_all(&opts.out).map_err(|e| io(&opts.out, e))?;
    let manifest = json!({
        "config_file": opts.config.display().to_string(),
        "config_sha256": hex::encode(Sha256::digest(&config_text)),
        "config": config,
        "prompts": prompts.hashes(),
        "models": config.llm.models.iter().map(|(k, m)| (k.clone(), json!({"model": m.model, "base_url": m.resolved_base_url()}))).collect::<serde_json::Map<_, _>>(),
        "git_revision": git_revision(),
        "dataset": kind.name(),
        "split": config.run.split,
        "episodes": episodes.iter().map(|e| e.instr_id.clone()).collect::<Vec<_>>(),
        "started_unix_s": std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_secs()).unwrap_or(0),
        "perception_note": "annotations perception uses REVERIE's ground-truth object annotations (an oracle detector)",
    });
    write_atomic(&opts.out.join("manifest.json"), serde_json::to_vec_pretty(&manifest).unwrap_or_default().as_slice())?;

    let ledger = Arc::new(Ledger::open(opts.out.file_name().and_then(|n| n.to_str()).unwrap_or("run"), Some(&opts.out.join("ledger.jsonl")))?);
    let cache = Arc::new(ResponseCache::new(config.llm.cache.mode, config.llm.cache.dir.clone()));
    let episodes_path = opts.out.join("episodes.jsonl");
    let mut episodes_file = std::fs::OpenOptions::new().create(true).write(true).truncate(true).open(&episodes_path).map_err(|e| io(&episodes_path, e))?;
    let concurrency = opts.concurrency.unwrap_or(config.run.concurrency).max(1);
    let total = episodes.len();
    let bar = if opts.progress { indicatif::ProgressBar::new(total as u64) } else { indicatif::ProgressBar::hidden() };
    bar.set_style(
        indicatif::ProgressStyle::with_template("{bar:30} {pos}/{len} episodes {msg} [{elapsed_precise}]").unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
    );
    let graphs: Arc<HashMap<_, _>> = Arc::new(scoring.graphs.clone());
    let llm_cfg = config.llm.clone();
    let in_flight = Arc::new(std::sync::atomic::AtomicUsize::new(0));
    let gw_opts = GatewayOptions { max_usd: opts.max_usd, in_flight: Some(in_flight.clone()) };
    // Per-episode success as records arrive, for the progress line (same metric code).
    let by_id: HashMap<String, crate::benchmark::Episode> = scoring.episodes.iter().map(|e| (e.instr_id.clone(), e.clone())).collect();
    let success = |rec: &EpisodeRecord| -> Option<bool> {
        let ep = by_id.get(&rec.instr_id)?;
        let g = scoring.graphs.get(&ep.scan)?;
        let mut path: Vec<_> = rec.trajectory.iter().filter_map(|s| g.ix(&s.viewpoint)).collect();
        path.dedup();
        let outcome = crate::benchmark::metrics::Outcome { path: &path, pred_obj_id: rec.pred_obj_id.as_deref(), obj_heading: None, obj_elevation: None };
        crate::benchmark::metrics::evaluate(g, scoring.objects.as_deref(), ep, &outcome).ok()?.sr.map(|sr| sr > 0.5)
    };
    let (records, model_restarts): (Vec<EpisodeRecord>, u32) = actix::System::new().block_on(async {
        let l = ledger.clone();
        let factory: GatewayFactory = Arc::new(move || Gateway::build(&llm_cfg, cache.clone(), l.clone(), &gw_opts));
        let gateway = LlmGatewayActor::start_supervised(factory);
        let models = ModelActors::start(gateway, graphs.clone(), objects.clone(), precomputed, embedder);
        if let Some(plan) = &opts.chaos {
            spawn_chaos(models.clone(), *plan);
        }
        let ctx = Arc::new(PipelineContext::new(config.clone(), prompts.clone(), graphs, objects.clone(), models.clone()));
        // After a fatal error (budget, quota, key, model) no new episode starts; those in
        // flight finish and are recorded.
        let halted = Arc::new(std::sync::atomic::AtomicBool::new(false));
        let mut stream = futures::stream::iter(episodes.clone())
            .map(|ep| {
                let ctx = ctx.clone();
                let halted = halted.clone();
                async move {
                    if halted.load(std::sync::atomic::Ordering::SeqCst) {
                        return None;
                    }
                    let fallback = ep.instr_id.clone();
                    Some(EpisodeActor::run(ctx, ep).await.map_err(|_| fallback))
                }
            })
            .buffer_unordered(concurrency);
        let mut out = Vec::with_capacity(total);
        let (mut successes, mut scored) = (0usize, 0usize);
        while let Some(r) = stream.next().await {
            let Some(r) = r else { continue };
            let mut rec = match r {
                Ok(rec) => rec,
                Err(id) => {
                    tracing::error!(episode = %id, "episode actor ended without a record");
                    continue;
                }
            };
            if rec.end_reason == "fatal" && !halted.swap(true, std::sync::atomic::Ordering::SeqCst) {
                tracing::error!("stopping the run: {}", rec.error.as_deref().unwrap_or("fatal error"));
            }
            if let Some(t) = ledger.episode_totals(&rec.instr_id) {
                rec.llm_calls = t.calls;
                rec.tokens = t.total_tokens();
                rec.cost_usd = t.cost_usd;
            }
            if let Ok(line) = serde_json::to_string(&rec) {
                if writeln!(episodes_file, "{line}").and_then(|_| episodes_file.sync_data()).is_err() {
                    tracing::error!(path = %episodes_path.display(), "cannot append to episodes.jsonl");
                }
            }
            if let Some(ok) = success(&rec) {
                scored += 1;
                successes += usize::from(ok);
            }
            let t = ledger.summary().total;
            let sr = if scored > 0 { 100.0 * successes as f64 / scored as f64 } else { 0.0 };
            bar.set_message(format!(
                "SR {sr:.1}% | {} calls, {} tokens, ${:.4}, {} in flight",
                t.calls,
                t.total_tokens(),
                t.cost_usd,
                in_flight.load(std::sync::atomic::Ordering::Relaxed)
            ));
            bar.inc(1);
            out.push(rec);
        }
        (out, restarts(&models).await)
    });
    if model_restarts > 0 {
        tracing::warn!(model_restarts, "model actors were restarted during the run");
    }
    bar.finish_and_clear();
    ledger.flush()?;
    // Submission in split order, metrics by the scorer.
    let order: HashMap<&str, usize> = scoring.episodes.iter().enumerate().map(|(i, e)| (e.instr_id.as_str(), i)).collect();
    let mut sorted = records.clone();
    sorted.sort_by_key(|r| order.get(r.instr_id.as_str()).copied().unwrap_or(usize::MAX));
    let mut entries: Vec<_> = sorted.iter().map(EpisodeRecord::entry).collect();
    // REVERIE scores grounding only when every entry names an object: an episode that ended
    // before locating anything names none (-1).
    if entries.iter().any(|e| e.pred_obj_id.is_some()) {
        for e in &mut entries {
            e.pred_obj_id.get_or_insert_with(|| "-1".to_string());
        }
    }
    let sub = submission::to_json(kind, &entries);
    write_atomic(&opts.out.join("submission.json"), serde_json::to_vec(&sub).unwrap_or_default().as_slice())?;
    let report = score_entries(&scoring, &entries, ScoreOptions { expand: false, allow_missing: entries.len() < scoring.episodes.len() }, "submission.json")?;
    let mut metrics = report.to_json();
    // Results made with ground-truth annotations must say so.
    if config.perception.source != crate::pipeline::config::PerceptionSource::Precomputed {
        metrics["perception_objects"] = "REVERIE ground-truth object annotations (an oracle detector, stronger than the paper's Faster R-CNN)".into();
    }
    write_atomic(&opts.out.join("metrics.json"), serde_json::to_vec_pretty(&metrics).unwrap_or_default().as_slice())?;
    let mut end_reasons = std::collections::BTreeMap::new();
    for r in &records {
        *end_reasons.entry(r.end_reason.clone()).or_insert(0) += 1;
    }
    Ok(EvalSummary { out: opts.out.clone(), episodes: records.len(), metrics, ledger: ledger.summary(), end_reasons, wall_s: started.elapsed().as_secs_f64(), model_restarts })
}
