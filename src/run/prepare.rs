//! Preparing a run: the experiment loaded and checked, the episodes chosen, the manifest
//! written, what an earlier process recorded read back ([`prepare`]); and finishing it
//! ([`PreparedRun::finish`]: submission and metrics). [`SharedData`] is what the runs of a
//! session load once. The session ([`super::session`]) executes prepared runs; nothing here
//! depends on it.

use sha2::{Digest, Sha256};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use super::config::{ExperimentConfig, InstructionSource};
use super::dir::{
    check_records, is_outcome, now_unix_s, read_episode_records, read_records_readonly, resolved, write_results,
    DirError, DirKind, FailureLine, Manifest, Purpose, RecordLog, RunDir, RunPaths, RunSettings, Shard,
};
use super::EvalError;
use crate::actors::flexvln::locator::EmbedderFactory;
use crate::agents::flexvln::followers::spec::{FollowerSpec, KEYWORD};
use crate::agents::flexvln::followers::world::{FollowerWorld, RegionIndex};
use crate::agents::flexvln::locator::Ranker;
use crate::agents::flexvln::perception::precomputed::PrecomputedObservations;
use crate::agents::flexvln::perception::{PerceptionSource, SceneSource, Scenes};
use crate::agents::{AgentKind, EpisodeRecord};
use crate::benchmark::objects::ObjectIndex;
use crate::benchmark::score::ScoringContext;
use crate::datadir::DataRoot;
use crate::llm::Ledger;
use crate::models::embedding::TextEmbedder;
use crate::prompts::PromptSet;

#[derive(Debug, Clone, Default)]
pub struct EvalOptions {
    pub config: PathBuf,
    pub out: PathBuf,
    pub limit: Option<usize>,
    pub episodes: Option<Vec<String>>,
    /// `--concurrency` (stored in the manifest; a resume applies it again).
    pub concurrency: Option<usize>,
    /// `--max-usd` (stored in the manifest; a resume applies it again).
    pub max_usd: Option<f64>,
    pub progress: bool,
    /// Run only shard `index` of `count` of the selected episodes (round-robin, so every
    /// shard gets a mix of scans).
    pub shard: Option<(usize, usize)>,
    /// Continue the run in `out` (its manifest must match): finished episodes are kept,
    /// the others (and those an outage or a fatal stop cut short) run.
    pub resume: bool,
    /// The prompt directory (default: [`PromptSet::default_dir`]; a resume: the run's).
    pub prompts_dir: Option<PathBuf>,
    /// The response cache directory (default: `llm.cache.dir` from the working directory;
    /// a resume: the run's).
    pub cache_dir: Option<PathBuf>,
    /// The data root the run read (a resume: the run's, unless `--data-dir` is given).
    pub data_dir: Option<PathBuf>,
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

impl EvalOptions {
    /// Options to resume the run in `dir`: the experiment file, the episode selection, the
    /// settings (`--max-usd`, `--concurrency`) and the input paths its manifest stores.
    pub fn resuming(dir: &Path) -> Result<EvalOptions, EvalError> {
        let m = Manifest::read(dir)?;
        Ok(EvalOptions {
            config: m.config_file.clone(),
            out: dir.to_path_buf(),
            resume: true,
            episodes: Some(m.episodes.clone()),
            concurrency: m.settings.concurrency,
            max_usd: m.settings.max_usd,
            prompts_dir: m.paths.prompts_dir.clone(),
            cache_dir: m.paths.cache_dir.clone(),
            data_dir: m.paths.data_dir.clone(),
            ..Default::default()
        })
    }
}

/// How a run ended.
#[derive(Debug, Clone, PartialEq)]
pub enum RunEnd {
    /// Every selected episode has an outcome.
    Complete,
    /// Every episode was tried, but some ended without an outcome (an outage, a missing
    /// input): they are in `failures.jsonl` and `--resume` runs them again.
    Incomplete { not_run: usize },
    /// The run stopped before trying every episode.
    Stopped(StopCause),
}

/// Why a run (or a whole session) stopped early.
#[derive(Debug, Clone, PartialEq)]
pub enum StopCause {
    /// The budget (`--max-usd`, `llm.max_usd`, a sweep's `max_usd`) was reached.
    Budget(String),
    /// A fatal provider error: bad key, no quota, unknown model, a shared limiter gone.
    Fatal(String),
    /// The circuit breaker: this many consecutive episodes failed on infrastructure.
    Breaker { failures: u32, last: String },
    /// SIGINT or SIGTERM (the signal's number).
    Signal(i32),
    /// A record could not be written.
    Write(String),
}

impl std::fmt::Display for StopCause {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            StopCause::Budget(m) => write!(f, "the budget was reached ({m})"),
            StopCause::Fatal(m) => write!(f, "a fatal error: {m}"),
            StopCause::Breaker { failures, last } => write!(
                f,
                "the circuit breaker: {failures} episodes in a row failed on infrastructure (the last: {last})"
            ),
            StopCause::Signal(n) => write!(f, "signal {}", signal_name(*n)),
            StopCause::Write(m) => write!(f, "a record could not be written: {m}"),
        }
    }
}

/// `SIGINT`, `SIGTERM`, or the number.
pub fn signal_name(n: i32) -> String {
    match n {
        2 => "SIGINT".into(),
        15 => "SIGTERM".into(),
        n => format!("{n}"),
    }
}

/// What a finished run reports.
#[derive(Debug, Clone)]
pub struct EvalSummary {
    pub out: PathBuf,
    /// Episodes with an outcome (recorded and scored).
    pub episodes: usize,
    /// Episodes the run selected.
    pub selected: usize,
    pub end: RunEnd,
    pub metrics: serde_json::Value,
    pub ledger: crate::llm::LedgerSummary,
    /// End reasons of the recorded episodes, and of this process's episodes that ended
    /// without an outcome (`infrastructure`, `fatal`, `budget`).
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

/// A run ready to execute: its directory is claimed (or, on `--resume`, taken) and holds its
/// manifest, the episodes still to run are chosen, what an earlier process recorded is read
/// back.
pub struct PreparedRun {
    pub name: String,
    pub out: PathBuf,
    pub config: ExperimentConfig,
    pub scoring: Arc<ScoringContext>,
    pub objects: Arc<ObjectIndex>,
    pub precomputed: Option<Arc<PrecomputedObservations>>,
    pub embedder: Option<EmbedderFactory>,
    /// What the trained followers read (objects by heading, house regions), when any runs.
    pub follower_world: Option<Arc<FollowerWorld>>,
    /// The house regions' scenes, with `perception.scenes = "regions"`.
    pub scenes: Option<Arc<Scenes>>,
    /// The experiment file, absolute (relative `onnx:` follower paths start from its directory).
    pub config_path: PathBuf,
    /// The episodes to run now (finished ones left out on resume).
    pub episodes: Vec<crate::benchmark::Episode>,
    /// How many episodes the run selected (its manifest's `episodes`).
    pub selected: usize,
    /// Records kept from earlier processes.
    pub previous: Vec<EpisodeRecord>,
    pub ledger: Arc<Ledger>,
    /// The run's budget (`--max-usd`, else the config's `llm.max_usd`).
    pub max_usd: Option<f64>,
    /// Episodes in flight (`--concurrency`, else `run.concurrency`).
    pub concurrency: usize,
    /// The response cache directory (absolute).
    pub cache_dir: PathBuf,
    pub started: std::time::Instant,
    /// The directory, held (locked) while the run executes.
    pub(crate) dir: RunDir,
    pub(crate) records: RecordLog,
    pub(crate) failures: RecordLog,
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
    embedder: Option<EmbedderFactory>,
    /// What the trained followers read, per split (a sweep's runs share one).
    follower_worlds: HashMap<(crate::benchmark::DatasetKind, String), Arc<FollowerWorld>>,
    scenes: HashMap<(crate::benchmark::DatasetKind, String), Arc<Scenes>>,
}

impl SharedData {
    pub fn new(root: &DataRoot) -> Result<SharedData, EvalError> {
        SharedData::with_prompts(root, &PromptSet::default_dir())
    }

    /// The same, with the prompts of `prompts_dir`.
    pub fn with_prompts(root: &DataRoot, prompts_dir: &Path) -> Result<SharedData, EvalError> {
        Ok(SharedData {
            root: root.clone(),
            prompts: PromptSet::load(prompts_dir)?,
            scoring: HashMap::new(),
            bboxes: None,
            embedder: None,
            follower_worlds: HashMap::new(),
            scenes: HashMap::new(),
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
    ) -> Result<Arc<FollowerWorld>, EvalError> {
        let key = (scoring.dataset, scoring.split.clone());
        if let Some(w) = self.follower_worlds.get(&key) {
            return Ok(w.clone());
        }
        let regions = RegionIndex::load(&self.root)?;
        let w = Arc::new(FollowerWorld::build(&scoring.graphs, objects, &regions));
        self.follower_worlds.insert(key, w.clone());
        Ok(w)
    }

    /// The house regions' scenes of a split's graphs, built once per session.
    fn scenes(&mut self, scoring: &ScoringContext, objects: &ObjectIndex) -> Result<Arc<Scenes>, EvalError> {
        let key = (scoring.dataset, scoring.split.clone());
        if let Some(s) = self.scenes.get(&key) {
            return Ok(s.clone());
        }
        let regions = RegionIndex::load(&self.root)?;
        let s = Arc::new(Scenes::build(&scoring.graphs, objects, &regions));
        self.scenes.insert(key, s.clone());
        Ok(s)
    }

    fn embedder(&mut self) -> Result<EmbedderFactory, EvalError> {
        if let Some(e) = &self.embedder {
            return Ok(e.clone());
        }
        // Load once here so that a missing model is an error before any episode runs;
        // the actor reuses it, and reloads only after a crash.
        let first = Arc::new(
            TextEmbedder::load(&TextEmbedder::default_dir()).map_err(|e| EvalError::Embedding(e.to_string()))?,
        );
        let f: EmbedderFactory = Arc::new(move || Ok(first.clone()));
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

/// The episodes `opts` selects of the experiment's split (subset, `--episodes`, `--limit`,
/// fine instructions, then the shard), and the hash of the selection before sharding.
fn select_episodes(
    config: &ExperimentConfig,
    scoring: &ScoringContext,
    opts: &EvalOptions,
) -> Result<(Vec<crate::benchmark::Episode>, String), EvalError> {
    let mut episodes = config.run.subset.select(&scoring.episodes, config.run.seed);
    if let Some(ids) = &opts.episodes {
        let known: std::collections::HashSet<&str> = episodes.iter().map(|e| e.instr_id.as_str()).collect();
        if let Some(bad) = ids.iter().find(|i| !known.contains(i.as_str())) {
            return Err(EvalError::Selection(format!(
                "--episodes: `{bad}` is not an episode of {} {}",
                config.run.dataset.kind(),
                config.run.split
            )));
        }
        let wanted: std::collections::HashSet<&str> = ids.iter().map(String::as_str).collect();
        episodes.retain(|e| wanted.contains(e.instr_id.as_str()));
    }
    if let Some(n) = opts.limit {
        episodes.truncate(n);
    }
    if config.run.instructions == InstructionSource::Fine {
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
    Ok((episodes, selection_sha256))
}

/// Load and check the experiment, choose the episodes, run the setup checks, claim the run
/// directory (or take it, on `--resume`), write the manifest, read back what an earlier
/// process recorded. `parent` is the session's ledger when the run is one of several;
/// `within` the sweep directory that holds the run.
pub fn prepare(
    shared: &mut SharedData,
    opts: &EvalOptions,
    parent: Option<Arc<Ledger>>,
    within: Option<&Path>,
) -> Result<PreparedRun, EvalError> {
    let started = std::time::Instant::now();
    let config = ExperimentConfig::load(&opts.config)?;
    let config_path = resolved(&opts.config);
    config.check_roles(&opts.config)?;
    let kind = config.run.dataset.kind();
    let scoring = shared.scoring(kind, &config.run.split)?;
    let objects = shared.objects(&scoring)?;
    let (mut episodes, selection_sha256) = select_episodes(&config, &scoring, opts)?;
    let embedder = match (config.locator.ranker, kind) {
        (Ranker::Minilm, crate::benchmark::DatasetKind::Reverie | crate::benchmark::DatasetKind::Soon) => {
            Some(shared.embedder()?)
        }
        _ => None,
    };
    let precomputed = match (&config.perception.source, &config.perception.file) {
        (PerceptionSource::Precomputed, Some(f)) => {
            // Relative to the experiment file.
            let f = if f.is_relative() {
                config_path.parent().unwrap_or(Path::new(".")).join(f)
            } else {
                f.clone()
            };
            Some(Arc::new(PrecomputedObservations::load(&f)?))
        }
        _ => None,
    };
    check_limiters(&config.llm)?;
    // Mistakes that would fail every episode, before the directory is claimed.
    super::preflight::check(
        &config,
        &opts.config,
        &shared.prompts,
        super::preflight::Checks::Everything,
    )?;

    let dir = if opts.resume {
        RunDir::open(&opts.out, DirKind::Run)?
    } else {
        RunDir::create(&opts.out, DirKind::Run, within)?
    };
    let cache_dir = opts
        .cache_dir
        .clone()
        .filter(|_| config.llm.cache.dir.is_relative())
        .unwrap_or_else(|| resolved(&config.llm.cache.dir));
    let mut shown_config = config.clone();
    shown_config.llm = config.llm.redacted();
    let manifest = Manifest {
        config_file: config_path.clone(),
        agent: config.agent().name().to_string(),
        config_sha256: config.sha256(),
        config_hash: Some("effective".into()),
        // Keys inside base URLs never reach the run directory.
        config: serde_json::to_value(&shown_config).unwrap_or_default(),
        prompts: shared.prompts.hashes_where(|name| config.agent().reads_prompt(name)),
        models: describe_models(&config.llm)?,
        git_revision: Some(crate::GIT_REVISION.to_string()),
        dataset: kind.name().to_string(),
        split: config.run.split.clone(),
        episodes: episodes.iter().map(|e| e.instr_id.clone()).collect(),
        selection_sha256,
        shard: opts.shard.map(|(index, count)| Shard { index, count }),
        started_unix_s: now_unix_s(),
        resumed_unix_s: Vec::new(),
        perception_note: Some(
            "annotations perception uses REVERIE's ground-truth object annotations (an oracle detector)".into(),
        ),
        settings: RunSettings {
            max_usd: opts.max_usd,
            concurrency: opts.concurrency,
        },
        paths: RunPaths {
            data_dir: Some(resolved(shared.root.path())),
            cache_dir: Some(cache_dir.clone()),
            prompts_dir: Some(resolved(shared.prompts.dir())),
        },
        merged_from: None,
        merged_shards: None,
        missing_episodes: None,
        other: Default::default(),
    };
    // From here on the directory is held: a fresh one is removed again on an error.
    let rest = (|| {
        let (manifest, previous) = if opts.resume {
            resume_records(&dir, manifest, &mut episodes)?
        } else {
            (manifest, Vec::new())
        };
        dir.write_manifest(&manifest)?;
        Ok::<_, EvalError>(previous)
    })();
    let previous = match rest {
        Ok(p) => p,
        Err(e) => {
            dir.abandon();
            return Err(e);
        }
    };
    match finish_prepare(
        shared,
        opts,
        parent,
        config,
        config_path,
        scoring,
        objects,
        precomputed,
        embedder,
        episodes,
        previous,
        dir,
        cache_dir,
        started,
    ) {
        Ok(r) => Ok(r),
        Err((e, dir)) => {
            dir.abandon();
            Err(e)
        }
    }
}

/// The manifest's `models`: each model as [`crate::llm::config::ModelConfig::describe`] says,
/// and for a spawned engine the SHA-256 of its binary and model file, so that a resume or a
/// merge with another build or another file is refused (their replies differ).
fn describe_models(llm: &crate::llm::LlmConfig) -> Result<serde_json::Map<String, serde_json::Value>, EvalError> {
    let mut out = serde_json::Map::new();
    for (k, m) in &llm.models {
        let mut d = m.describe();
        if m.spawn {
            let id = crate::llm::engine::EngineIdentity::of(k, m)?;
            d["engine_sha256"] = id.engine_sha256.into();
            d["model_sha256"] = id.model_sha256.into();
        }
        out.insert(k.clone(), d);
    }
    Ok(out)
}

/// `--resume`: the run's manifest must describe the same experiment and selection; the
/// records are checked (every one an episode of the selection, none twice) before anything
/// is written; records that are no outcome (an outage or a fatal stop, written by versions
/// before `failures.jsonl`) are dropped, so their episodes run again. Returns the manifest to
/// write (the old start, this resume's time, the settings now in force) and the records kept.
fn resume_records(
    dir: &RunDir,
    mut manifest: Manifest,
    episodes: &mut Vec<crate::benchmark::Episode>,
) -> Result<(Manifest, Vec<EpisodeRecord>), EvalError> {
    let old = Manifest::read(dir.path())?;
    let differences = old.differences(&manifest, Purpose::Resume);
    if !differences.is_empty() {
        return Err(EvalError::Selection(format!(
            "{}: resume refused: {} differ from the run's manifest (start a new run, or restore them)",
            dir.path().display(),
            differences.join(", ")
        )));
    }
    let episodes_path = dir.file("episodes.jsonl");
    // Checked before anything is written (a torn last line is left out here, cut below).
    let parsed = read_records_readonly(&episodes_path)?;
    check_records(&episodes_path, &parsed, &old.episodes)?;
    let all = read_episode_records(&episodes_path)?;
    let kept: Vec<EpisodeRecord> = all.iter().filter(|r| is_outcome(r)).cloned().collect();
    if kept.len() != all.len() {
        let text: String = kept
            .iter()
            .filter_map(|r| serde_json::to_string(r).ok())
            .map(|l| l + "\n")
            .collect();
        dir.write("episodes.jsonl", text.as_bytes())?;
    }
    let done: std::collections::HashSet<&str> = kept.iter().map(|r| r.instr_id.as_str()).collect();
    episodes.retain(|e| !done.contains(e.instr_id.as_str()));
    tracing::info!(
        kept = kept.len(),
        to_run = episodes.len(),
        "resuming {}",
        dir.path().display()
    );
    if old.settings != manifest.settings {
        tracing::info!(
            "settings of {} changed by this resume: max_usd {:?} -> {:?}, concurrency {:?} -> {:?}",
            dir.path().display(),
            old.settings.max_usd,
            manifest.settings.max_usd,
            old.settings.concurrency,
            manifest.settings.concurrency
        );
    }
    if old.paths.data_dir.is_some() && old.paths.data_dir != manifest.paths.data_dir {
        tracing::warn!(
            "{}: the data root is {} now (the run started with {})",
            dir.path().display(),
            manifest.paths.data_dir.as_deref().unwrap_or(Path::new("?")).display(),
            old.paths.data_dir.as_deref().unwrap_or(Path::new("?")).display()
        );
    }
    manifest.started_unix_s = old.started_unix_s;
    manifest.selection_sha256 = old.selection_sha256.clone();
    manifest.shard = old.shard;
    manifest.resumed_unix_s = old.resumed_unix_s.clone();
    manifest.resumed_unix_s.push(now_unix_s());
    // What a newer version wrote is kept.
    for (k, v) in old.other {
        manifest.other.entry(k).or_insert(v);
    }
    Ok((manifest, kept))
}

/// The rest of [`prepare`], once the manifest is written: followers' world, ledger, logs.
// The directory comes back with the error so that the caller abandons it (a fresh one is
// removed); an error is rare and returned once, so its size does not matter.
#[allow(clippy::too_many_arguments, clippy::result_large_err)]
fn finish_prepare(
    shared: &mut SharedData,
    opts: &EvalOptions,
    parent: Option<Arc<Ledger>>,
    config: ExperimentConfig,
    config_path: PathBuf,
    scoring: Arc<ScoringContext>,
    objects: Arc<ObjectIndex>,
    precomputed: Option<Arc<PrecomputedObservations>>,
    embedder: Option<EmbedderFactory>,
    episodes: Vec<crate::benchmark::Episode>,
    previous: Vec<EpisodeRecord>,
    dir: RunDir,
    cache_dir: PathBuf,
    started: std::time::Instant,
) -> Result<PreparedRun, (EvalError, RunDir)> {
    macro_rules! tri {
        ($e:expr) => {
            match $e {
                Ok(v) => v,
                Err(e) => return Err((EvalError::from(e), dir)),
            }
        };
    }
    // What the trained followers read: objects by heading and house regions, per viewpoint.
    let trained = config.agent() == AgentKind::Flexvln
        && config.follower.models.iter().any(|m| match m {
            FollowerSpec::Http(_) => false,
            FollowerSpec::Builtin(n) => !KEYWORD.contains(&n.as_str()),
            FollowerSpec::Onnx(_) => true,
        });
    let follower_world = if trained {
        Some(tri!(shared.follower_world(&scoring, &objects)))
    } else {
        None
    };

    let scenes = match config.perception.scenes {
        SceneSource::Regions if config.uses_scenes() => Some(tri!(shared.scenes(&scoring, &objects))),
        _ => None,
    };

    let ledger_path = dir.file("ledger.jsonl");
    let earlier_calls = if opts.resume && ledger_path.exists() {
        tri!(Ledger::repair(&ledger_path));
        tri!(Ledger::read(&ledger_path))
    } else {
        Vec::new()
    };
    let name = opts
        .out
        .file_name()
        .and_then(|n| n.to_str())
        .unwrap_or("run")
        .to_string();
    let mut ledger = tri!(Ledger::open(name.clone(), Some(&ledger_path)));
    if let Some(p) = parent {
        ledger = ledger.with_parent(p);
    }
    let ledger = Arc::new(ledger);
    ledger.absorb(&earlier_calls);
    let records = tri!(RecordLog::open(&dir.file("episodes.jsonl")));
    let failures = tri!(RecordLog::open(&dir.file("failures.jsonl")));
    let index = scoring
        .episodes
        .iter()
        .enumerate()
        .map(|(i, e)| (e.instr_id.clone(), i))
        .collect();
    let selected = episodes.len() + previous.len();
    Ok(PreparedRun {
        name,
        out: opts.out.clone(),
        max_usd: opts.max_usd.or(config.llm.max_usd),
        concurrency: opts.concurrency.unwrap_or(config.run.concurrency).max(1),
        config,
        scoring,
        objects,
        precomputed,
        embedder,
        follower_world,
        scenes,
        config_path,
        episodes,
        selected,
        previous,
        ledger,
        cache_dir,
        started,
        dir,
        records,
        failures,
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

    /// Record an episode that ended: an outcome is appended to `episodes.jsonl`, anything
    /// else (an outage, a fatal stop) to `failures.jsonl`; both fsynced. Its calls, tokens
    /// and cost come from the ledger. A failed write is an error (the run must stop).
    pub(crate) fn append(&mut self, rec: &mut EpisodeRecord) -> Result<(), DirError> {
        if let Some(t) = self.ledger.episode_totals(&rec.instr_id) {
            rec.llm_calls = t.calls;
            rec.tokens = t.total_tokens();
            rec.cost_usd = t.cost_usd;
        }
        if rec.end_reason.is_outcome() {
            self.records.append(rec)
        } else {
            self.failures.append(&FailureLine {
                instr_id: rec.instr_id.clone(),
                end_reason: rec.end_reason,
                error: rec.error.clone(),
                unix_s: now_unix_s(),
                elapsed_s: rec.elapsed_s,
            })
        }
    }

    /// The run never started (the session could not start its agent): a fresh directory is
    /// removed again.
    pub(crate) fn abandon(self) {
        self.dir.abandon();
    }

    /// Write the submission and metrics over every outcome (earlier and new). `failed`:
    /// this process's episodes that ended without an outcome; `stopped`: why the run ended
    /// early, if it did.
    pub fn finish(
        self,
        records: Vec<EpisodeRecord>,
        failed: Vec<EpisodeRecord>,
        stopped: Option<StopCause>,
        model_restarts: u32,
    ) -> Result<EvalSummary, EvalError> {
        if model_restarts > 0 {
            tracing::warn!(run = %self.name, model_restarts, "model actors were restarted during the run");
        }
        self.ledger.flush()?;
        let mean_episode_s = records.iter().map(|r| r.elapsed_s).sum::<f64>() / records.len().max(1) as f64;
        // Submission in split order, metrics by the scorer.
        let mut sorted = self.previous;
        sorted.extend(records);
        let config = serde_json::to_value(&self.config).unwrap_or_default();
        let metrics = write_results(&self.scoring, &mut sorted, self.selected, &config, &self.out)?;
        let mut end_reasons = std::collections::BTreeMap::new();
        for r in sorted.iter().chain(&failed) {
            *end_reasons.entry(r.end_reason.as_str().to_string()).or_insert(0) += 1;
        }
        let not_run = self.selected.saturating_sub(sorted.len());
        let end = match (stopped, not_run) {
            (Some(cause), n) if n > 0 => RunEnd::Stopped(cause),
            (_, 0) => RunEnd::Complete,
            (_, n) => RunEnd::Incomplete { not_run: n },
        };
        Ok(EvalSummary {
            out: self.out,
            episodes: sorted.len(),
            selected: self.selected,
            end,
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
