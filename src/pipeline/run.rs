//! `flexvln eval`: run a split with the FlexVLN pipeline into a run directory.
//!
//! ```text
//! <out>/manifest.json     config (and its hash), prompt hashes, models, git revision, episode list, start time
//! <out>/episodes.jsonl    one EpisodeRecord per finished episode (appended, fsynced)
//! <out>/ledger.jsonl      the gateway's per-call ledger
//! <out>/submission.json   the official submission file of the dataset
//! <out>/metrics.json      `flexvln score --json` of the submission (same code)
//! <out>/engine-<key>.log  the log of each local engine the run started (`spawn = true`)
//! ```
//!
//! Local engines (`spawn = true` models) are started before the first episode and stopped
//! when the session ends; a crash of one during the run is recovered by its supervisor (see
//! [`crate::llm::engine`]).

use serde_json::json;
use sha2::{Digest, Sha256};
use std::collections::HashMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use crate::benchmark::objects::ObjectIndex;
use crate::benchmark::score::{score_entries, ScoreOptions, ScoringContext};
use crate::benchmark::submission;
use crate::datadir::DataRoot;
use crate::llm::cache::ResponseCache;
use crate::llm::{ExperimentConfig, Ledger};
use crate::models::embedding::TextEmbedder;
use crate::pipeline::config::Ranker;
use crate::pipeline::episode::{EpisodeRecord, ModelActors};
use crate::pipeline::session::{Session, SessionPlan};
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
    #[error(transparent)]
    Engine(#[from] crate::llm::engine::EngineError),
    #[error("{0}")]
    Embedding(String),
    #[error("{path}: {message}")]
    Io { path: PathBuf, message: String },
    #[error("{0}")]
    Selection(String),
}

fn io(path: &Path, e: impl std::fmt::Display) -> EvalError {
    EvalError::Io {
        path: path.to_path_buf(),
        message: e.to_string(),
    }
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
    /// Run only shard `index` of `count` of the selected episodes (round-robin, so every
    /// shard gets a mix of scans).
    pub shard: Option<(usize, usize)>,
    /// Continue the run in `out` (its manifest must match): finished episodes are kept,
    /// the others (and those a fatal error stopped) run.
    pub resume: bool,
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
pub(crate) fn spawn_chaos(models: ModelActors, plan: ChaosPlan) {
    use crate::actors::models::InjectPanic;
    actix::spawn(async move {
        for _ in 0..plan.times {
            tokio::time::sleep(plan.every).await;
            models.perception.do_send(InjectPanic);
            for f in &models.followers {
                f.inject_panic();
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

impl EvalOptions {
    /// Options to resume the run in `dir`: the experiment file is the one its manifest names.
    pub fn resuming(dir: &Path) -> Result<EvalOptions, EvalError> {
        let m = read_manifest(dir)?;
        let config = m["config_file"]
            .as_str()
            .map(PathBuf::from)
            .ok_or_else(|| EvalError::Selection(format!("{}: manifest.json has no config_file", dir.display())))?;
        // The run's own episode selection (it may have been --limit or --episodes).
        let episodes = manifest_episodes(&m);
        Ok(EvalOptions {
            config,
            out: dir.to_path_buf(),
            resume: true,
            episodes,
            ..Default::default()
        })
    }
}

pub(crate) fn read_manifest(dir: &Path) -> Result<serde_json::Value, EvalError> {
    let p = dir.join("manifest.json");
    let bytes = std::fs::read(&p).map_err(|e| io(&p, format!("{e} (is this a run directory?)")))?;
    serde_json::from_slice(&bytes).map_err(|e| io(&p, e))
}

/// The episode ids a manifest selected (`manifest.episodes`), in selection order.
pub(crate) fn manifest_episodes(m: &serde_json::Value) -> Option<Vec<String>> {
    m["episodes"]
        .as_array()
        .map(|a| a.iter().filter_map(|v| v.as_str().map(str::to_string)).collect())
}

/// Read `episodes.jsonl`; a torn last line (a crash mid-write) is dropped with a warning and
/// cut from the file. A bad line elsewhere is an error.
pub fn read_episode_records(path: &Path) -> Result<Vec<EpisodeRecord>, EvalError> {
    let text = match std::fs::read_to_string(path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(e) => return Err(io(path, e)),
    };
    let parsed = parse_episode_records(path, &text)?;
    if parsed.torn_line.is_some() {
        tracing::warn!(path = %path.display(), "dropping a torn last line of episodes.jsonl");
    }
    if parsed.whole_len < text.len() {
        let f = std::fs::OpenOptions::new()
            .write(true)
            .open(path)
            .map_err(|e| io(path, e))?;
        f.set_len(parsed.whole_len as u64).map_err(|e| io(path, e))?;
    } else if !text.is_empty() && !text.ends_with('\n') {
        // A complete last record without its newline: end the line before appending more.
        let mut f = std::fs::OpenOptions::new()
            .append(true)
            .open(path)
            .map_err(|e| io(path, e))?;
        f.write_all(b"\n").map_err(|e| io(path, e))?;
    }
    Ok(parsed.records)
}

/// What [`parse_episode_records`] found in the text of an `episodes.jsonl`.
#[derive(Debug, Clone)]
pub struct ParsedRecords {
    pub records: Vec<EpisodeRecord>,
    /// Bytes of the text that hold whole records (less than its length after a torn line).
    pub whole_len: usize,
    /// The 1-based number of a torn last line (a crash or a write in progress), left out.
    pub torn_line: Option<usize>,
}

/// Parse the text of `episodes.jsonl` without touching the file (readers of a run still in
/// progress must not). An unparseable last line is torn and left out; a bad line before it
/// is an error naming the line.
pub fn parse_episode_records(path: &Path, text: &str) -> Result<ParsedRecords, EvalError> {
    let mut records = Vec::new();
    let (mut whole_len, mut offset, mut torn_line) = (0, 0, None);
    let lines: Vec<&str> = text.split_inclusive('\n').collect();
    for (i, line) in lines.iter().enumerate() {
        offset += line.len();
        if line.trim().is_empty() {
            whole_len = offset;
            continue;
        }
        match serde_json::from_str::<EpisodeRecord>(line.trim_end()) {
            Ok(r) => {
                records.push(r);
                whole_len = offset;
            }
            Err(_) if i + 1 == lines.len() => torn_line = Some(i + 1),
            Err(e) => return Err(io(path, format!("line {}: not an episode record: {e}", i + 1))),
        }
    }
    Ok(ParsedRecords {
        records,
        whole_len,
        torn_line,
    })
}

/// Put `records` in split order and write `submission.json` and `metrics.json` (the
/// scorer's own output, over all the records) into `out`; returns the metrics. Used by
/// `eval` and `merge` alike.
pub(crate) fn write_results(
    scoring: &ScoringContext,
    records: &mut [EpisodeRecord],
    oracle: bool,
    out: &Path,
) -> Result<serde_json::Value, EvalError> {
    let order: HashMap<&str, usize> = scoring
        .episodes
        .iter()
        .enumerate()
        .map(|(i, e)| (e.instr_id.as_str(), i))
        .collect();
    records.sort_by_key(|r| order.get(r.instr_id.as_str()).copied().unwrap_or(usize::MAX));
    let entries = submission_entries(records);
    let sub = submission::to_json(scoring.dataset, &entries);
    write_atomic(
        &out.join("submission.json"),
        serde_json::to_vec(&sub).unwrap_or_default().as_slice(),
    )?;
    let opts = ScoreOptions {
        expand: false,
        allow_missing: entries.len() < scoring.episodes.len(),
    };
    let mut metrics = score_entries(scoring, &entries, opts, "submission.json")?.to_json();
    // Results made with ground-truth annotations must say so.
    if oracle {
        metrics["perception_objects"] = ORACLE_NOTE.into();
    }
    write_atomic(
        &out.join("metrics.json"),
        serde_json::to_vec_pretty(&metrics).unwrap_or_default().as_slice(),
    )?;
    Ok(metrics)
}

/// The submission entries of `records`, in their order, as a run scores them.
pub fn submission_entries(records: &[EpisodeRecord]) -> Vec<crate::benchmark::submission::Entry> {
    let mut entries: Vec<_> = records.iter().map(EpisodeRecord::entry).collect();
    // REVERIE scores grounding only when every entry names an object: an episode that ended
    // before locating anything names none (-1).
    if entries.iter().any(|e| e.pred_obj_id.is_some()) {
        for e in &mut entries {
            e.pred_obj_id.get_or_insert_with(|| "-1".to_string());
        }
    }
    entries
}

/// What `metrics.json` says when perception used ground-truth annotations.
pub const ORACLE_NOTE: &str =
    "REVERIE ground-truth object annotations (an oracle detector, stronger than the paper's Faster R-CNN)";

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
    /// Crashes of local engines recovered during the session.
    pub engine_restarts: u32,
    /// Mean seconds per episode of the episodes run now (from start to record).
    pub mean_episode_s: f64,
    /// Episodes that were in flight at once.
    pub concurrency: usize,
}

/// Total restarts of the model actors and the gateway.
pub(crate) async fn restarts(m: &ModelActors) -> u32 {
    use crate::actors::models::Restarts;
    let mut n = m.perception.send(Restarts).await.unwrap_or(0)
        + m.ensemble.send(Restarts).await.unwrap_or(0)
        + m.planner.send(Restarts).await.unwrap_or(0)
        + m.verifier.send(Restarts).await.unwrap_or(0);
    for f in &m.followers {
        n += f.restarts().await;
    }
    if let Some(l) = &m.locator {
        n += l.send(Restarts).await.unwrap_or(0);
    }
    n + m
        .gateway
        .send(crate::actors::gateway::Status)
        .await
        .map(|s| s.restarts)
        .unwrap_or(0)
}

/// Write `bytes` to `path` atomically.
pub(crate) fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), EvalError> {
    let tmp = path.with_extension("tmp");
    std::fs::write(&tmp, bytes).map_err(|e| io(&tmp, e))?;
    std::fs::rename(&tmp, path).map_err(|e| io(path, e))
}

/// Hold `<dir>/.lock` exclusively for as long as the returned file lives (the OS drops it
/// when the process dies, SIGKILL included).
pub(crate) fn lock_dir(dir: &Path, what: &str) -> Result<std::fs::File, EvalError> {
    let p = dir.join(".lock");
    let f = std::fs::OpenOptions::new()
        .create(true)
        .truncate(false)
        .write(true)
        .open(&p)
        .map_err(|e| EvalError::Io {
            path: p.clone(),
            message: e.to_string(),
        })?;
    match f.try_lock() {
        Ok(()) => Ok(f),
        Err(std::fs::TryLockError::WouldBlock) => Err(EvalError::Selection(format!(
            "{}: another flexvln process is working on this {what}",
            dir.display()
        ))),
        Err(std::fs::TryLockError::Error(e)) => Err(EvalError::Io {
            path: p,
            message: e.to_string(),
        }),
    }
}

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

/// A run ready to execute: its directory holds its manifest, the episodes still to run are
/// chosen, what an earlier process recorded is read back (on `--resume`).
pub struct PreparedRun {
    pub name: String,
    pub out: PathBuf,
    pub config: ExperimentConfig,
    pub scoring: Arc<ScoringContext>,
    pub objects: Arc<ObjectIndex>,
    pub precomputed: Option<Arc<crate::agent::flexvln::precomputed::PrecomputedObservations>>,
    pub embedder: Option<crate::actors::models::EmbedderFactory>,
    /// What the trained followers read (objects by heading, house regions), when any runs.
    pub follower_world: Option<Arc<crate::follower::world::FollowerWorld>>,
    /// The experiment file (relative `onnx:` follower paths start from its directory).
    pub config_path: PathBuf,
    /// The episodes to run now (finished ones left out on resume).
    pub episodes: Vec<crate::benchmark::Episode>,
    /// Records kept from earlier processes.
    pub previous: Vec<EpisodeRecord>,
    pub ledger: Arc<Ledger>,
    /// Overrides the config's `llm.max_usd` for this run.
    pub max_usd: Option<f64>,
    pub episodes_path: PathBuf,
    pub episodes_file: std::fs::File,
    pub started: std::time::Instant,
    /// Held while the run executes: no second process works on this directory meanwhile.
    _lock: std::fs::File,
    /// Position of each episode id in the split (for the progress line's SR).
    index: HashMap<String, usize>,
}

/// What the runs of a session load once: prompts, splits with their graphs and objects, the
/// embedding model.
pub struct SharedData {
    pub root: DataRoot,
    pub prompts: PromptSet,
    scoring: HashMap<(crate::benchmark::DatasetKind, String), Arc<ScoringContext>>,
    bboxes: Option<Arc<ObjectIndex>>,
    embedder: Option<crate::actors::models::EmbedderFactory>,
    /// What the trained followers read, per split (a sweep's runs share one).
    follower_worlds: HashMap<(crate::benchmark::DatasetKind, String), Arc<crate::follower::world::FollowerWorld>>,
}

impl SharedData {
    pub fn new(root: &DataRoot) -> Result<SharedData, EvalError> {
        Ok(SharedData {
            root: root.clone(),
            prompts: PromptSet::load(&PromptSet::default_dir())?,
            scoring: HashMap::new(),
            bboxes: None,
            embedder: None,
            follower_worlds: HashMap::new(),
        })
    }

    pub fn scoring(
        &mut self,
        kind: crate::benchmark::DatasetKind,
        split: &str,
    ) -> Result<Arc<ScoringContext>, EvalError> {
        if let Some(s) = self.scoring.get(&(kind, split.to_string())) {
            return Ok(s.clone());
        }
        let s = Arc::new(ScoringContext::load(&self.root, kind, split)?);
        self.scoring.insert((kind, split.to_string()), s.clone());
        Ok(s)
    }

    fn objects(&mut self, scoring: &ScoringContext) -> Result<Arc<ObjectIndex>, EvalError> {
        if let Some(o) = &scoring.objects {
            return Ok(o.clone());
        }
        if self.bboxes.is_none() {
            self.bboxes = Some(Arc::new(ObjectIndex::load(&self.root.reverie_bboxes())?));
        }
        Ok(self.bboxes.clone().unwrap_or_default())
    }

    /// What the trained followers read for a split (objects by heading, house regions), built
    /// once per session.
    fn follower_world(
        &mut self,
        scoring: &ScoringContext,
        objects: &ObjectIndex,
    ) -> Result<Arc<crate::follower::world::FollowerWorld>, EvalError> {
        let key = (scoring.dataset, scoring.split.clone());
        if let Some(w) = self.follower_worlds.get(&key) {
            return Ok(w.clone());
        }
        let regions = crate::follower::world::RegionIndex::load(&self.root)?;
        let w = Arc::new(crate::follower::world::FollowerWorld::build(
            &scoring.graphs,
            objects,
            &regions,
        ));
        self.follower_worlds.insert(key, w.clone());
        Ok(w)
    }

    fn embedder(&mut self) -> Result<crate::actors::models::EmbedderFactory, EvalError> {
        if let Some(e) = &self.embedder {
            return Ok(e.clone());
        }
        // Load once here so that a missing model is an error before any episode runs;
        // the actor reuses it, and reloads only after a crash.
        let first = Arc::new(
            TextEmbedder::load(&TextEmbedder::default_dir()).map_err(|e| EvalError::Embedding(e.to_string()))?,
        );
        let f: crate::actors::models::EmbedderFactory = Arc::new(move || Ok(first.clone()));
        self.embedder = Some(f.clone());
        Ok(f)
    }
}

/// Check, before anything runs, that every shared (Redis) limiter the config names is
/// reachable and agrees with the other processes' limits.
pub fn check_limiters(llm: &crate::llm::LlmConfig) -> Result<(), EvalError> {
    for (key, m) in &llm.models {
        if m.limiter.backend == crate::llm::config::LimiterBackend::Redis {
            crate::llm::limiter::redis::check(key, m, m.rpm, m.tpm)
                .map_err(|e| EvalError::Llm(crate::llm::LlmError::Config(e)))?;
        }
    }
    Ok(())
}

/// Load and check the experiment, choose the episodes, write the manifest, read back what
/// an earlier process recorded (`opts.resume`). `parent` is the session's ledger when the run
/// is one of several.
pub fn prepare(
    shared: &mut SharedData,
    opts: &EvalOptions,
    parent: Option<Arc<Ledger>>,
) -> Result<PreparedRun, EvalError> {
    let started = std::time::Instant::now();
    let config = ExperimentConfig::load(&opts.config)?;
    config.check_roles(&opts.config)?;
    let config_text = std::fs::read(&opts.config).map_err(|e| io(&opts.config, e))?;
    let prompts = shared.prompts.clone();
    let kind = config.run.dataset.kind();
    let scoring = shared.scoring(kind, &config.run.split)?;
    let objects = shared.objects(&scoring)?;
    // Episode selection.
    let mut episodes = config.run.subset.select(&scoring.episodes, config.run.seed);
    if let Some(ids) = &opts.episodes {
        let known: std::collections::HashSet<&str> = episodes.iter().map(|e| e.instr_id.as_str()).collect();
        if let Some(bad) = ids.iter().find(|i| !known.contains(i.as_str())) {
            return Err(EvalError::Selection(format!(
                "--episodes: `{bad}` is not an episode of {kind} {}",
                config.run.split
            )));
        }
        let wanted: std::collections::HashSet<&str> = ids.iter().map(String::as_str).collect();
        episodes.retain(|e| wanted.contains(e.instr_id.as_str()));
    }
    if let Some(n) = opts.limit {
        episodes.truncate(n);
    }
    if config.run.instructions == crate::pipeline::config::InstructionSource::Fine {
        // REVERIE `instructions_l`: the first fine-grained instruction of each episode.
        for e in &mut episodes {
            let Some(fine) = e.fine_instructions.first() else {
                return Err(EvalError::Selection(format!(
                    "run.instructions = \"fine\": episode {} of {} has no instructions_l (the v1 REVERIE split files carry them; data_v2 does not)",
                    e.instr_id, config.run.split
                )));
            };
            e.instruction = fine.clone();
        }
    }
    let selection_sha256 = hex::encode(Sha256::digest(
        episodes
            .iter()
            .map(|e| e.instr_id.as_str())
            .collect::<Vec<_>>()
            .join("\n")
            .as_bytes(),
    ));
    if let Some((index, count)) = opts.shard {
        if count == 0 || index >= count {
            return Err(EvalError::Selection(format!(
                "--shard {index}/{count}: expected i/n with 0 <= i < n"
            )));
        }
        episodes = episodes
            .into_iter()
            .enumerate()
            .filter(|(i, _)| i % count == index)
            .map(|(_, e)| e)
            .collect();
    }
    let embedder = match (config.locator.ranker, kind) {
        (Ranker::Minilm, crate::benchmark::DatasetKind::Reverie) => Some(shared.embedder()?),
        _ => None,
    };
    let precomputed = match (&config.perception.source, &config.perception.file) {
        (crate::pipeline::config::PerceptionSource::Precomputed, Some(f)) => {
            // Relative to the experiment file.
            let f = if f.is_relative() {
                opts.config.parent().unwrap_or(Path::new(".")).join(f)
            } else {
                f.clone()
            };
            Some(Arc::new(
                crate::agent::flexvln::precomputed::PrecomputedObservations::load(&f)?,
            ))
        }
        _ => None,
    };
    check_limiters(&config.llm)?;
    std::fs::create_dir_all(&opts.out).map_err(|e| io(&opts.out, e))?;
    let lock = lock_dir(&opts.out, "run")?;
    // Keys inside base URLs never reach the run directory.
    let mut shown_config = config.clone();
    shown_config.llm = config.llm.redacted();
    let mut manifest = json!({
        "config_file": opts.config.display().to_string(),
        "config_sha256": hex::encode(Sha256::digest(&config_text)),
        "config": shown_config,
        "prompts": prompts.hashes(),
        "models": config.llm.models.iter().map(|(k, m)| (k.clone(), m.describe())).collect::<serde_json::Map<_, _>>(),
        "git_revision": crate::GIT_REVISION,
        "dataset": kind.name(),
        "split": config.run.split,
        "episodes": episodes.iter().map(|e| e.instr_id.clone()).collect::<Vec<_>>(),
        "selection_sha256": selection_sha256,
        "shard": opts.shard.map(|(i, n)| json!({"index": i, "count": n})),
        "started_unix_s": std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_secs()).unwrap_or(0),
        "perception_note": "annotations perception uses REVERIE's ground-truth object annotations (an oracle detector)",
    });
    let episodes_path = opts.out.join("episodes.jsonl");
    let mut previous: Vec<EpisodeRecord> = Vec::new();
    if opts.resume {
        let old = read_manifest(&opts.out)?;
        let differences: Vec<&str> = ["config_sha256", "prompts", "models", "dataset", "split", "episodes"]
            .into_iter()
            .filter(|k| old[*k] != manifest[*k])
            .collect();
        if !differences.is_empty() {
            return Err(EvalError::Selection(format!(
                "{}: resume refused: {} differ from the run's manifest (start a new run, or restore them)",
                opts.out.display(),
                differences.join(", ")
            )));
        }
        manifest["started_unix_s"] = old["started_unix_s"].clone();
        manifest["selection_sha256"] = old["selection_sha256"].clone();
        manifest["shard"] = old["shard"].clone();
        let mut resumed = old["resumed_unix_s"].as_array().cloned().unwrap_or_default();
        resumed.push(json!(std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_secs())
            .unwrap_or(0)));
        manifest["resumed_unix_s"] = json!(resumed);
        // Episodes a fatal error stopped were not evaluated: they run again.
        let all = read_episode_records(&episodes_path)?;
        let kept: Vec<EpisodeRecord> = all.iter().filter(|r| r.end_reason != "fatal").cloned().collect();
        if kept.len() != all.len() {
            let text: String = kept
                .iter()
                .filter_map(|r| serde_json::to_string(r).ok())
                .map(|l| l + "\n")
                .collect();
            write_atomic(&episodes_path, text.as_bytes())?;
        }
        let done: std::collections::HashSet<&str> = kept.iter().map(|r| r.instr_id.as_str()).collect();
        episodes.retain(|e| !done.contains(e.instr_id.as_str()));
        tracing::info!(
            kept = kept.len(),
            to_run = episodes.len(),
            "resuming {}",
            opts.out.display()
        );
        previous = kept;
    } else if episodes_path.exists() {
        return Err(EvalError::Selection(format!(
            "{} already holds a run: use --resume {} to continue it, or another --out",
            opts.out.display(),
            opts.out.display()
        )));
    }
    write_atomic(
        &opts.out.join("manifest.json"),
        serde_json::to_vec_pretty(&manifest).unwrap_or_default().as_slice(),
    )?;

    // What the trained followers read: objects by heading and house regions, per viewpoint.
    let trained = config.follower.models.iter().any(|m| match m {
        crate::follower::spec::FollowerSpec::Http(_) => false,
        crate::follower::spec::FollowerSpec::Builtin(n) => !crate::follower::spec::KEYWORD.contains(&n.as_str()),
        crate::follower::spec::FollowerSpec::Onnx(_) => true,
    });
    let follower_world = if trained {
        Some(shared.follower_world(&scoring, &objects)?)
    } else {
        None
    };

    let ledger_path = opts.out.join("ledger.jsonl");
    let earlier_calls = if opts.resume && ledger_path.exists() {
        Ledger::repair(&ledger_path)?;
        Ledger::read(&ledger_path)?
    } else {
        Vec::new()
    };
    let name = opts
        .out
        .file_name()
        .and_then(|n| n.to_str())
        .unwrap_or("run")
        .to_string();
    let mut ledger = Ledger::open(name.clone(), Some(&ledger_path))?;
    if let Some(p) = parent {
        ledger = ledger.with_parent(p);
    }
    let ledger = Arc::new(ledger);
    ledger.absorb(&earlier_calls);
    let episodes_file = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&episodes_path)
        .map_err(|e| io(&episodes_path, e))?;
    let index = scoring
        .episodes
        .iter()
        .enumerate()
        .map(|(i, e)| (e.instr_id.clone(), i))
        .collect();
    Ok(PreparedRun {
        name,
        out: opts.out.clone(),
        max_usd: None,
        config,
        scoring,
        objects,
        precomputed,
        embedder,
        follower_world,
        config_path: opts.config.clone(),
        episodes,
        previous,
        ledger,
        episodes_path,
        episodes_file,
        started,
        _lock: lock,
        index,
    })
}

impl PreparedRun {
    /// Whether an episode's record scores as a success (for the progress line; the same
    /// metric code as `score`).
    pub(crate) fn success(&self, rec: &EpisodeRecord) -> Option<bool> {
        let scoring = &self.scoring;
        let ep = scoring.episodes.get(*self.index.get(&rec.instr_id)?)?;
        let g = scoring.graphs.get(&ep.scan)?;
        let mut path: Vec<_> = rec.trajectory.iter().filter_map(|s| g.ix(&s.viewpoint)).collect();
        path.dedup();
        let outcome = crate::benchmark::metrics::Outcome {
            path: &path,
            pred_obj_id: rec.pred_obj_id.as_deref(),
            obj_heading: None,
            obj_elevation: None,
        };
        crate::benchmark::metrics::evaluate(g, scoring.objects.as_deref(), ep, &outcome)
            .ok()?
            .sr
            .map(|sr| sr > 0.5)
    }

    /// Append a finished episode's record (with its calls, tokens and cost from the ledger)
    /// to `episodes.jsonl`, fsynced.
    pub(crate) fn append(&mut self, rec: &mut EpisodeRecord) {
        if let Some(t) = self.ledger.episode_totals(&rec.instr_id) {
            rec.llm_calls = t.calls;
            rec.tokens = t.total_tokens();
            rec.cost_usd = t.cost_usd;
        }
        if let Ok(line) = serde_json::to_string(&rec) {
            if writeln!(self.episodes_file, "{line}")
                .and_then(|_| self.episodes_file.sync_data())
                .is_err()
            {
                tracing::error!(path = %self.episodes_path.display(), "cannot append to episodes.jsonl");
            }
        }
    }

    /// Write the submission and metrics over every record (earlier and new).
    pub fn finish(self, records: Vec<EpisodeRecord>, model_restarts: u32) -> Result<EvalSummary, EvalError> {
        if model_restarts > 0 {
            tracing::warn!(run = %self.name, model_restarts, "model actors were restarted during the run");
        }
        self.ledger.flush()?;
        let mean_episode_s = records.iter().map(|r| r.elapsed_s).sum::<f64>() / records.len().max(1) as f64;
        // Submission in split order, metrics by the scorer.
        let mut sorted = self.previous;
        sorted.extend(records);
        let oracle = self.config.perception.source != crate::pipeline::config::PerceptionSource::Precomputed;
        let metrics = write_results(&self.scoring, &mut sorted, oracle, &self.out)?;
        let mut end_reasons = std::collections::BTreeMap::new();
        for r in &sorted {
            *end_reasons.entry(r.end_reason.clone()).or_insert(0) += 1;
        }
        Ok(EvalSummary {
            out: self.out,
            episodes: sorted.len(),
            metrics,
            ledger: self.ledger.summary(),
            end_reasons,
            wall_s: self.started.elapsed().as_secs_f64(),
            model_restarts,
            engine_restarts: 0,
            mean_episode_s,
            concurrency: 0,
        })
    }
}
