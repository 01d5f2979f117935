//! An experiment file: what `flexvln eval --config` runs. It belongs to the run layer: it
//! puts together the gateway's `[llm]` ([`crate::llm::config`]), the run's `[run]` (here),
//! which agent runs (`agent`, default `flexvln`) and the agents' sections, each defined in
//! its room (FlexVLN's `[perception]`, `[planner]`, `[verifier]`, `[follower]`, `[locator]`:
//! see [`crate::agents::flexvln`]; NavGPT's `[navgpt]`, which also reads `[perception]` and
//! `[locator]`: see [`crate::agents::navgpt`]). Every section is optional (defaults are the
//! paper's settings); every key is checked (`deny_unknown_fields`).
//!
//! ```toml
//! extends = "reverie_val_unseen_gpt4o_mini.toml"   # optional: start from this experiment
//! agent = "navgpt"            # flexvln (default) | navgpt
//!
//! [run]
//! dataset = "reverie"         # reverie | r2r | cvdn | soon
//! split = "val_unseen"
//! concurrency = 64            # episodes in flight
//! # max_steps = 30            # an extra cap on moves per episode; unset: none beyond the budgets (follower mode: 30)
//! seed = 0
//! subset = "all"             # all | ablation100 (10 scenes x 10 episodes, seeded by `seed`)
//! mode = "flexvln"            # flexvln: the pipeline; follower: the followers alone, no LLM ("IF only")
//! instructions = "default"    # default: the dataset's; fine: REVERIE instructions_l (R2R-style)
//! breaker_consecutive_failures = 5  # stop after this many episodes in a row failed on infrastructure (0: never)
//! stop_grace_s = 30           # after SIGINT/SIGTERM, seconds the episodes in flight may still finish
//! ```
//!
//! The last two change when a run stops, never what an episode sends: they are left out of
//! the experiment's hash, and a resume may change them.
//!
//! # `extends`
//!
//! A file that names `extends = "<file>"` (relative to itself) is that experiment with its own
//! keys on top: tables merge key by key, any other value (arrays included) replaces the
//! base's. Bases may extend further bases; a cycle is an error naming the chain. Every file
//! of the chain is still an experiment of its own (`eval --config` runs it). Relative paths a
//! base gives (`perception.file`, `onnx:` followers) stay relative to the base: they are made
//! absolute when the base lives in another directory. An error names the file that holds
//! the bad key. The manifest's `config` is the effective experiment and `config_sha256` its
//! hash ([`ExperimentConfig::sha256`]): changing a base changes the hash of every file that
//! extends it, and `--resume` and sweeps compare effective experiments.

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use std::path::{Path, PathBuf};

use crate::agents::flexvln::followers::{EnsembleMode, FollowerConfig};
use crate::agents::flexvln::locator::LocatorConfig;
use crate::agents::flexvln::perception::{PerceptionConfig, PerceptionSource};
use crate::agents::flexvln::planner::{PlannerConfig, PlannerSource};
use crate::agents::flexvln::verifier::VerifierConfig;
use crate::agents::navgpt::NavGptConfig;
use crate::agents::AgentKind;
use crate::benchmark::DatasetKind;
use crate::llm::config::{ConfigError, LlmConfig};

fn d_split() -> String {
    "val_unseen".into()
}
fn d_concurrency() -> usize {
    64
}
fn d_breaker() -> u32 {
    5
}
fn d_grace() -> f64 {
    30.0
}

#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct RunConfig {
    #[serde(default = "d_dataset")]
    pub dataset: DatasetName,
    #[serde(default = "d_split")]
    pub split: String,
    #[serde(default = "d_concurrency")]
    pub concurrency: usize,
    /// An extra cap on the moves of an episode. Unset (the paper): FlexVLN runs end only at
    /// the budgets (`planner.max_calls` guidances of at most `follower.max_moves` moves);
    /// follower-only runs stop after
    /// [`crate::agents::flexvln::FOLLOWER_MAX_STEPS`].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub max_steps: Option<usize>,
    #[serde(default)]
    pub seed: u64,
    /// `all` or `ablation100` (the paper's 100-episode ablation split, seeded by `seed`).
    #[serde(default)]
    pub subset: crate::benchmark::subset::Subset,
    /// `flexvln` (the pipeline) or `follower` (followers alone, no LLM).
    #[serde(default)]
    pub mode: RunMode,
    /// `default` or `fine` (REVERIE `instructions_l`).
    #[serde(default)]
    pub instructions: InstructionSource,
    /// The circuit breaker: stop after this many consecutive episodes that failed on
    /// infrastructure (an outage, a missing input); 0 never stops.
    #[serde(default = "d_breaker")]
    pub breaker_consecutive_failures: u32,
    /// After SIGINT or SIGTERM, how many seconds the episodes in flight may still finish.
    #[serde(default = "d_grace")]
    pub stop_grace_s: f64,
}

fn d_dataset() -> DatasetName {
    DatasetName::Reverie
}

/// A dataset name as written in config files.
#[derive(Debug, Clone, Copy, Deserialize, Serialize, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum DatasetName {
    Reverie,
    R2r,
    Cvdn,
    Soon,
}

impl DatasetName {
    pub fn kind(self) -> DatasetKind {
        match self {
            DatasetName::Reverie => DatasetKind::Reverie,
            DatasetName::R2r => DatasetKind::R2r,
            DatasetName::Cvdn => DatasetKind::Cvdn,
            DatasetName::Soon => DatasetKind::Soon,
        }
    }
}

impl Default for RunConfig {
    fn default() -> Self {
        RunConfig {
            dataset: d_dataset(),
            split: d_split(),
            concurrency: d_concurrency(),
            max_steps: None,
            seed: 0,
            subset: Default::default(),
            mode: RunMode::Flexvln,
            instructions: InstructionSource::Default,
            breaker_consecutive_failures: d_breaker(),
            stop_grace_s: d_grace(),
        }
    }
}

#[derive(Debug, Clone, Copy, Deserialize, Serialize, PartialEq, Eq, Default)]
#[serde(rename_all = "lowercase")]
pub enum RunMode {
    /// The whole FlexVLN pipeline.
    #[default]
    Flexvln,
    /// Followers alone on the dataset's instruction (no LLM): the paper's "IF only" rows.
    Follower,
}

/// Which instruction the episodes get.
#[derive(Debug, Clone, Copy, Deserialize, Serialize, PartialEq, Eq, Default)]
#[serde(rename_all = "lowercase")]
pub enum InstructionSource {
    /// The dataset's own (REVERIE/SOON/CVDN-target high-level; R2R fine-grained).
    #[default]
    Default,
    /// REVERIE `instructions_l` (data_v2): R2R-style instructions on REVERIE paths.
    Fine,
}

/// An experiment, as its file (and the files it extends) say: the gateway's `[llm]`, the run's
/// `[run]`, the agent, and the agents' sections, one per room.
#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ExperimentConfig {
    /// `agent = "navgpt"`: which agent runs (default `flexvln`). Left out of the effective
    /// experiment when it is the default, so FlexVLN experiments keep the hash they had before
    /// agents were chosen. First: a plain value must come before the tables when the
    /// experiment is written back as TOML (a sweep's `config.toml`).
    #[serde(default, skip_serializing_if = "AgentKind::is_default")]
    pub agent: AgentKind,
    /// Optional only for follower-only runs (`run.mode = "follower"`), which call no LLM.
    #[serde(default)]
    pub llm: LlmConfig,
    #[serde(default)]
    pub run: RunConfig,
    #[serde(default)]
    pub perception: PerceptionConfig,
    #[serde(default)]
    pub planner: PlannerConfig,
    #[serde(default)]
    pub verifier: VerifierConfig,
    #[serde(default)]
    pub follower: FollowerConfig,
    #[serde(default)]
    pub locator: LocatorConfig,
    /// NavGPT's section (left out of the effective experiment when it is the default).
    #[serde(default, skip_serializing_if = "NavGptConfig::is_default")]
    pub navgpt: NavGptConfig,
}

impl ExperimentConfig {
    /// Read, parse and validate an experiment file, with the files it `extends`.
    pub fn load(path: &Path) -> Result<ExperimentConfig, ConfigError> {
        let resolved = Resolved::read(path)?;
        let cfg = resolved.parse()?;
        resolved.locate(cfg.llm.validate(path))?;
        resolved.locate(cfg.validate_pipeline(path))?;
        Ok(cfg)
    }

    /// SHA-256 of the effective experiment (every key with its value, defaults included, as
    /// the manifest's `config` holds it): the same for two files that say the same, different
    /// when a file it extends changes. The keys that only say when a run stops
    /// (`run.breaker_consecutive_failures`, `run.stop_grace_s`) are left out.
    pub fn sha256(&self) -> String {
        let value = super::dir::manifest::without_operational(&serde_json::to_value(self).unwrap_or_default());
        let canonical = serde_json::to_vec(&value).unwrap_or_default();
        hex::encode(Sha256::digest(&canonical))
    }

    /// The agent the experiment runs.
    pub fn agent(&self) -> AgentKind {
        self.agent
    }

    /// The NavGPT agent's part of the experiment.
    pub fn navgpt(&self) -> crate::agents::navgpt::Settings {
        crate::agents::navgpt::Settings {
            llm: self.llm.clone(),
            perception: self.perception.clone(),
            locator: self.locator.clone(),
            navgpt: self.navgpt.clone(),
            max_steps: self.run.max_steps,
        }
    }

    /// The FlexVLN agent's part of the experiment.
    pub fn flexvln(&self) -> crate::agents::flexvln::Settings {
        crate::agents::flexvln::Settings {
            llm: self.llm.clone(),
            perception: self.perception.clone(),
            planner: self.planner.clone(),
            verifier: self.verifier.clone(),
            follower: self.follower.clone(),
            locator: self.locator.clone(),
            max_steps: self.run.max_steps,
            seed: self.run.seed,
            followers_only: self.run.mode == RunMode::Follower,
        }
    }

    /// Whether the agent's prompts carry the house regions' scenes (ground truth): the FlexVLN
    /// agent's pipeline (not NavGPT, not the followers alone) with `perception.scenes = "regions"`.
    pub fn uses_scenes(&self) -> bool {
        self.agent == crate::agents::AgentKind::Flexvln
            && self.run.mode != RunMode::Follower
            && self.perception.scenes == crate::agents::flexvln::perception::SceneSource::Regions
    }

    /// The pipeline sections' values, and that every role the pipeline calls has a model.
    pub fn validate_pipeline(&self, path: &Path) -> Result<(), ConfigError> {
        let bad = |field: &str, expected: String| ConfigError::Field {
            path: path.to_path_buf(),
            field: field.to_string(),
            expected,
        };
        if self.run.concurrency == 0 {
            return Err(bad("run.concurrency", "a positive number of episodes in flight".into()));
        }
        if self.run.max_steps == Some(0) {
            return Err(bad("run.max_steps", "a positive number of moves".into()));
        }
        if !(self.run.stop_grace_s.is_finite() && self.run.stop_grace_s >= 0.0) {
            return Err(bad("run.stop_grace_s", "a non-negative number of seconds".into()));
        }
        if self.planner.max_calls == 0 {
            return Err(bad("planner.max_calls", "at least 1".into()));
        }
        if self.perception.source == PerceptionSource::Precomputed && self.perception.file.is_none() {
            return Err(bad(
                "perception.file",
                "the observations file of the precomputed source".into(),
            ));
        }
        if self.perception.source == PerceptionSource::Vlm && self.perception.images.is_none() {
            return Err(bad(
                "perception.images",
                "the MP3D skybox root of the vlm source".into(),
            ));
        }
        if !(32..=2048).contains(&self.perception.image_size) {
            return Err(bad(
                "perception.image_size",
                "a view size between 32 and 2048 pixels".into(),
            ));
        }
        if self.agent() == AgentKind::Navgpt {
            if self.run.mode == RunMode::Follower {
                return Err(bad(
                    "run.mode",
                    "\"flexvln\" with agent = \"navgpt\" (run.mode = \"follower\" runs FlexVLN's followers alone)"
                        .into(),
                ));
            }
            if let Err((field, expected)) = self.navgpt.check() {
                return Err(bad(field, expected.into()));
            }
            if self.run.instructions == InstructionSource::Fine && self.run.dataset != DatasetName::Reverie {
                return Err(bad(
                    "run.instructions",
                    "\"default\" unless run.dataset = \"reverie\" (only REVERIE has instructions_l)".into(),
                ));
            }
            // The followers' sections are FlexVLN's: NavGPT has none.
            return Ok(());
        }
        if self.follower.max_moves == 0 {
            return Err(bad("follower.max_moves", "at least 1".into()));
        }
        self.validate_followers(path)
    }

    fn validate_followers(&self, path: &Path) -> Result<(), ConfigError> {
        let bad = |field: &str, expected: String| ConfigError::Field {
            path: path.to_path_buf(),
            field: field.to_string(),
            expected,
        };
        if self.follower.models.is_empty() {
            return Err(bad(
                "follower.models",
                "at least one follower (`builtin:<name>`, `onnx:<dir>` or `http://host:port`)".into(),
            ));
        }
        if self.follower.workers == 0 {
            return Err(bad(
                "follower.workers",
                "at least 1 ONNX Runtime session per model".into(),
            ));
        }
        if self.follower.queue == 0 {
            return Err(bad("follower.queue", "at least 1 waiting step per model".into()));
        }
        if self.follower.http_timeout_s == 0 {
            return Err(bad("follower.http_timeout_s", "a positive number of seconds".into()));
        }
        if self.run.mode == RunMode::Follower && self.follower.ensemble == EnsembleMode::Arbiter {
            return Err(bad(
                "follower.ensemble",
                "\"summed\" in a follower-only run (run.mode = \"follower\" calls no LLM, so there is no arbiter)"
                    .into(),
            ));
        }
        if self.planner.source == PlannerSource::Oracle {
            if self.run.mode == RunMode::Follower {
                return Err(bad(
                    "planner.source",
                    "\"llm\" in a follower-only run (run.mode = \"follower\" has no planner; the oracle planner runs in the default mode)".into(),
                ));
            }
            if self.verifier.enabled {
                return Err(bad(
                    "verifier.enabled",
                    "false with planner.source = \"oracle\" (the oracle's guidance is feasible by construction: nothing to verify)".into(),
                ));
            }
        }
        if self.run.instructions == InstructionSource::Fine && self.run.dataset != DatasetName::Reverie {
            return Err(bad(
                "run.instructions",
                "\"default\" unless run.dataset = \"reverie\" (only REVERIE has instructions_l)".into(),
            ));
        }
        Ok(())
    }

    /// The roles this experiment calls an LLM for.
    pub fn roles_needed(&self) -> Vec<&'static str> {
        // The datasets whose episodes end with FlexVLN's Object Locator.
        let grounded = matches!(self.run.dataset, DatasetName::Reverie | DatasetName::Soon);
        let reverie = self.run.dataset == DatasetName::Reverie;
        match self.agent() {
            AgentKind::Flexvln => self.flexvln().roles_needed(grounded),
            AgentKind::Navgpt => self.navgpt().roles_needed(reverie),
        }
    }

    /// Check that every needed role resolves to a model key (`[llm.roles]` or a model of
    /// the role's name).
    pub fn check_roles(&self, path: &Path) -> Result<(), ConfigError> {
        for role in self.roles_needed() {
            if self.llm.model_for_role(role).is_none() {
                return Err(ConfigError::Field {
                    path: path.to_path_buf(),
                    field: format!("llm.roles.{role}"),
                    expected: format!(
                        "a model key for the `{role}` role (the {} agent calls it with this configuration)",
                        self.agent()
                    ),
                });
            }
        }
        Ok(())
    }
}

/// An experiment file and the chain of files it extends, read and merged.
#[derive(Debug, Clone)]
pub struct Resolved {
    /// The files, the first base first and the file itself last, each table without `extends`.
    pub chain: Vec<(PathBuf, toml::Table)>,
    /// The merged table: the effective experiment before parsing.
    pub doc: toml::Table,
    /// The file's own text (parsed directly when it extends nothing, so errors keep their
    /// line and column).
    text: String,
}

impl Resolved {
    /// Read `path` and every file it extends.
    pub fn read(path: &Path) -> Result<Resolved, ConfigError> {
        let mut chain = Vec::new();
        let mut text = String::new();
        read_chain(path, &mut Vec::new(), &mut chain, &mut text)?;
        // Relative paths of a base in another directory are anchored to that base.
        let top_dir = dir_of(path);
        for (file, table) in chain.iter_mut() {
            let dir = dir_of(file);
            if dir != top_dir {
                anchor_paths(table, &dir);
            }
        }
        let mut doc = toml::Table::new();
        for (_, t) in &chain {
            merge(&mut doc, t);
        }
        Ok(Resolved { chain, doc, text })
    }

    fn file(&self) -> &Path {
        &self.chain[self.chain.len() - 1].0
    }

    /// Parse the effective experiment; an error names the file whose keys cause it.
    pub fn parse(&self) -> Result<ExperimentConfig, ConfigError> {
        if self.chain.len() == 1 {
            return toml::from_str(&self.text).map_err(|e| ConfigError::Parse {
                path: self.file().to_path_buf(),
                message: e.to_string(),
            });
        }
        let parse = |doc: &toml::Table| ExperimentConfig::deserialize(toml::Value::Table(doc.clone()));
        match parse(&self.doc) {
            Ok(c) => Ok(c),
            Err(e) => {
                // The first file whose keys, on top of its bases, no longer parse.
                let mut doc = toml::Table::new();
                let mut culprit = self.file().to_path_buf();
                for (file, t) in &self.chain {
                    merge(&mut doc, t);
                    if parse(&doc).is_err() {
                        culprit.clone_from(file);
                        break;
                    }
                }
                Err(ConfigError::Parse {
                    path: culprit,
                    message: e.message().to_string(),
                })
            }
        }
    }

    /// A validation error of the effective experiment, naming the file that holds its field
    /// (the last one of the chain that sets it; the file itself when none does).
    pub fn locate(&self, r: Result<(), ConfigError>) -> Result<(), ConfigError> {
        match r {
            Err(ConfigError::Field { field, expected, .. }) => Err(ConfigError::Field {
                path: self.holder(&field).to_path_buf(),
                field,
                expected,
            }),
            other => other,
        }
    }

    fn holder(&self, field: &str) -> &Path {
        let parts: Vec<&str> = field.split('.').collect();
        for n in (1..=parts.len()).rev() {
            if let Some((file, _)) = self.chain.iter().rev().find(|(_, t)| holds(t, &parts[..n])) {
                return file;
            }
        }
        self.file()
    }
}

fn dir_of(path: &Path) -> PathBuf {
    let d = path
        .parent()
        .filter(|d| !d.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    std::fs::canonicalize(d)
        .or_else(|_| std::path::absolute(d))
        .unwrap_or_else(|_| d.to_path_buf())
}

fn read_chain(
    path: &Path,
    seen: &mut Vec<PathBuf>,
    chain: &mut Vec<(PathBuf, toml::Table)>,
    own_text: &mut String,
) -> Result<(), ConfigError> {
    let canonical = std::fs::canonicalize(path).unwrap_or_else(|_| path.to_path_buf());
    if seen.contains(&canonical) {
        let names: Vec<String> = seen
            .iter()
            .chain([&canonical])
            .map(|p| p.display().to_string())
            .collect();
        return Err(ConfigError::Field {
            path: path.to_path_buf(),
            field: "extends".into(),
            expected: format!("a chain of bases without a cycle, found {}", names.join(" -> ")),
        });
    }
    seen.push(canonical);
    let text = std::fs::read_to_string(path).map_err(|e| ConfigError::Io {
        path: path.to_path_buf(),
        message: e.to_string(),
    })?;
    let mut table: toml::Table = toml::from_str(&text).map_err(|e| ConfigError::Parse {
        path: path.to_path_buf(),
        message: e.to_string(),
    })?;
    match table.remove("extends") {
        None => {}
        Some(toml::Value::String(base)) if !base.trim().is_empty() => {
            let base_path = path.parent().unwrap_or(Path::new(".")).join(base);
            read_chain(&base_path, seen, chain, &mut String::new())?;
        }
        Some(other) => {
            return Err(ConfigError::Field {
                path: path.to_path_buf(),
                field: "extends".into(),
                expected: format!("the path of the base experiment file, relative to this file (found {other})"),
            })
        }
    }
    chain.push((path.to_path_buf(), table));
    *own_text = text;
    Ok(())
}

/// `over`'s keys on top of `doc`'s: tables merge, other values replace.
fn merge(doc: &mut toml::Table, over: &toml::Table) {
    for (k, v) in over {
        match (doc.get_mut(k), v) {
            (Some(toml::Value::Table(d)), toml::Value::Table(o)) => merge(d, o),
            _ => {
                doc.insert(k.clone(), v.clone());
            }
        }
    }
}

fn holds(t: &toml::Table, path: &[&str]) -> bool {
    match path {
        [] => true,
        [k, rest @ ..] => match t.get(*k) {
            Some(toml::Value::Table(inner)) => holds(inner, rest),
            Some(_) => rest.is_empty(),
            None => false,
        },
    }
}

/// Make the file-relative paths of `table` absolute (from `dir`).
fn anchor_paths(table: &mut toml::Table, dir: &Path) {
    let abs = |p: &str| dir.join(p).display().to_string();
    if let Some(toml::Value::Table(p)) = table.get_mut("perception") {
        if let Some(toml::Value::String(f)) = p.get_mut("file") {
            if Path::new(f.as_str()).is_relative() {
                *f = abs(f);
            }
        }
    }
    if let Some(toml::Value::Table(f)) = table.get_mut("follower") {
        if let Some(toml::Value::Array(models)) = f.get_mut("models") {
            for m in models.iter_mut() {
                if let toml::Value::String(s) = m {
                    if let Some(rest) = s.strip_prefix("onnx:") {
                        if Path::new(rest).is_relative() {
                            *s = format!("onnx:{}", abs(rest));
                        }
                    }
                }
            }
        }
    }
}
