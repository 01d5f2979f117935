//! `flexvln sweep SWEEP.toml`: a grid of experiments run as one session (one gateway, one
//! response cache, one rate limit), each in its own run directory, resumable as a whole.
//!
//! # The sweep file
//!
//! ```toml
//! [sweep]
//! name = "ablations"          # default: the file's stem; default output: runs/<name>
//! concurrency = 64            # episodes in flight across the sweep (default: the largest run.concurrency)
//! max_usd = 40.0              # optional: the budget of the whole sweep
//! limit = 20                  # optional: only the first N episodes of every run (a smoke test)
//! base = "full"               # optional: the run the summary compares every other run with
//!
//! [set]                       # overrides for every run, dotted keys of the experiment file
//! "run.subset" = "ablation100"
//!
//! [[runs]]                    # one run per experiment file (paths relative to this file)
//! config = "ablation_no_verification.toml"
//! # name = "no_verification" # default: the file's stem
//! # set = { "planner.max_calls" = 12 }
//!
//! [[grid]]                    # a base experiment × the cartesian product of its axes
//! base = "reverie_val_unseen_gpt4o_mini.toml"
//! name = "history"            # prefix of the run names (default: the base's stem)
//! [grid.axes]
//! "planner.history" = ["trajectory1", "trajectory2", "none"]
//! "planner.include_guidances" = [false, true]
//! ```
//!
//! Every key is checked (`deny_unknown_fields` here and in the experiment sections); an
//! override goes through the same parser as the experiment files, so a misspelt key or a
//! bad value is an error naming the sweep file, the run and the key. A value that is a
//! table merges into the experiment's table (`"llm.roles" = [{planner = "gpt4o"}, ...]`).
//! Overrides apply in this order: the experiment file, `[set]`, the run's or grid's own
//! `set`, the grid's axis values.
//!
//! Runs come in file order: the `[[runs]]`, then each `[[grid]]`'s product with its axes in
//! key order (the first axis varies slowest). A grid run is named
//! `<prefix>-<axis>_<value>-...` with `<axis>` the key's last part (the whole key where two
//! axes would share it) and table values by their position (`roles_1`); names must be
//! unique.
//!
//! # The sweep directory
//!
//! ```text
//! <out>/sweep.json          the sweep file (path, hash), the runs with their sources and overrides,
//!                           selection (limit, shard), start and resume times, git revision
//! <out>/summary.json        one row per run (status, episodes, metrics, calls, tokens, cost)
//! <out>/<run>/config.toml   the run's effective experiment (what `eval --resume <out>/<run>` reads)
//! <out>/<run>/...           an ordinary run directory (manifest, episodes, ledger, submission, metrics)
//! ```
//!
//! With a base run (`[sweep] base`, or `flexvln sweep --base NAME`, which wins; a name that is
//! not one of the sweep's runs is an error listing them), the summary gives each other run of
//! the same dataset and split its paired differences to the base over their common episodes
//! (`vs_base` in summary.json: [`crate::benchmark::compare::Comparison`], default intervals;
//! a table after the summary's, `*` where the interval excludes 0 and the test rejects).
//!
//! `flexvln sweep --resume <out>` continues: finished runs are skipped, partial ones resumed
//! (the run directory's own resume: finished episodes kept, fatal ones run again), the rest
//! started. A sweep whose file now expands differently (runs added or removed, an effective
//! config changed, another limit or shard) is refused, naming each difference. A lock file
//! keeps two processes from working on one sweep (or one run) at once.
//!
//! All runs share one gateway, so a model key used by several experiments must mean the
//! same model with the same settings (else the sweep is refused, naming the key, the runs
//! and the settings), and they must agree on `llm.retry` and `llm.cache`. Identical calls
//! of different runs (the same position query, the same first planner prompt) are answered
//! from the shared cache, or wait for the identical call in flight.

use serde::{Deserialize, Serialize};
use serde_json::{json, Value};
use sha2::{Digest, Sha256};
use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::sync::Arc;

use super::config::{ExperimentConfig, Resolved};
use super::dir::{lock_dir, parse_episode_records, read_manifest, stopped_by_fatal, write_atomic};
use super::prepare::{check_limiters, prepare, EvalOptions, SharedData};
use super::session::{union_models, Session, SessionPlan};
use super::EvalError;
use crate::agents::flexvln::followers::spec::FollowerSpec;
use crate::datadir::DataRoot;
use crate::llm::cache::ResponseCache;
use crate::llm::{Ledger, LedgerSummary, LlmConfig};

#[derive(Debug, thiserror::Error)]
pub enum SweepError {
    #[error("{0}")]
    Invalid(String),
    #[error(transparent)]
    Eval(#[from] EvalError),
}

fn invalid(file: &Path, msg: impl std::fmt::Display) -> SweepError {
    SweepError::Invalid(format!("{}: {msg}", file.display()))
}

#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct SweepSection {
    name: Option<String>,
    concurrency: Option<usize>,
    max_usd: Option<f64>,
    limit: Option<usize>,
    base: Option<String>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RunEntry {
    config: PathBuf,
    name: Option<String>,
    #[serde(default)]
    set: toml::Table,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct GridEntry {
    base: PathBuf,
    name: Option<String>,
    axes: toml::Table,
    #[serde(default)]
    set: toml::Table,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct SweepFile {
    #[serde(default)]
    sweep: SweepSection,
    #[serde(default)]
    set: toml::Table,
    #[serde(default)]
    runs: Vec<RunEntry>,
    #[serde(default)]
    grid: Vec<GridEntry>,
}

/// One run of a sweep, expanded and checked.
#[derive(Debug, Clone)]
pub struct PlannedRun {
    pub name: String,
    /// The experiment file it starts from.
    pub source: PathBuf,
    /// The overrides, flattened to dotted keys, in the order they were applied.
    pub overrides: Vec<(String, toml::Value)>,
    pub config: ExperimentConfig,
}

/// A run before its config is built: name, source, overrides, where the file defines it.
type Planned = (String, PathBuf, Vec<(String, toml::Value)>, String);

/// A sweep file, expanded.
#[derive(Debug, Clone)]
pub struct Sweep {
    pub file: PathBuf,
    pub sha256: String,
    pub name: String,
    pub concurrency: Option<usize>,
    pub max_usd: Option<f64>,
    pub limit: Option<usize>,
    /// The run the summary compares the others with (`[sweep] base`).
    pub base: Option<String>,
    pub runs: Vec<PlannedRun>,
    /// The one gateway's configuration: every run's models, the common retry and cache.
    pub llm: LlmConfig,
}

/// Flatten a table to `(dotted key, leaf value)` pairs; a leaf is anything but a table.
fn flatten(prefix: &str, t: &toml::Table, out: &mut Vec<(String, toml::Value)>) {
    for (k, v) in t {
        let key = if prefix.is_empty() {
            k.clone()
        } else {
            format!("{prefix}.{k}")
        };
        match v {
            toml::Value::Table(inner) => flatten(&key, inner, out),
            _ => out.push((key, v.clone())),
        }
    }
}

/// Set `path` (dotted) in `doc`, creating tables on the way; a table value merges.
fn apply(doc: &mut toml::Table, path: &str, value: &toml::Value) -> Result<(), String> {
    if let toml::Value::Table(t) = value {
        let mut leaves = Vec::new();
        flatten(path, t, &mut leaves);
        for (k, v) in leaves {
            apply(doc, &k, &v)?;
        }
        return Ok(());
    }
    let parts: Vec<&str> = path.split('.').collect();
    if parts.iter().any(|p| p.is_empty()) {
        return Err(format!("`{path}` is not a dotted key"));
    }
    let mut cur = doc;
    for (i, part) in parts[..parts.len() - 1].iter().enumerate() {
        let entry = cur
            .entry(part.to_string())
            .or_insert_with(|| toml::Value::Table(toml::Table::new()));
        cur = match entry {
            toml::Value::Table(t) => t,
            _ => return Err(format!("`{}` is a value, not a table", parts[..=i].join("."))),
        };
    }
    cur.insert(parts[parts.len() - 1].to_string(), value.clone());
    Ok(())
}

fn short(v: &toml::Value) -> String {
    match v {
        toml::Value::String(s) => s.clone(),
        other => other.to_string(),
    }
}

/// A run name made safe for a directory name.
fn sanitize(s: &str) -> String {
    s.chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || matches!(c, '.' | '_' | '-') {
                c
            } else {
                '_'
            }
        })
        .collect()
}

/// The axes of a grid: dotted key → its values (an axis must be a non-empty array).
fn axes(file: &Path, i: usize, t: &toml::Table) -> Result<Vec<(String, Vec<toml::Value>)>, SweepError> {
    let mut out = Vec::new();
    fn walk(prefix: &str, t: &toml::Table, out: &mut Vec<(String, toml::Value)>) {
        for (k, v) in t {
            let key = if prefix.is_empty() {
                k.clone()
            } else {
                format!("{prefix}.{k}")
            };
            match v {
                toml::Value::Table(inner) => walk(&key, inner, out),
                _ => out.push((key, v.clone())),
            }
        }
    }
    let mut leaves = Vec::new();
    walk("", t, &mut leaves);
    for (k, v) in leaves {
        match v {
            toml::Value::Array(values) if !values.is_empty() => out.push((k, values)),
            toml::Value::Array(_) => {
                return Err(invalid(file, format!("[[grid]] {}: axis `{k}` has no values", i + 1)))
            }
            other => {
                return Err(invalid(
                    file,
                    format!(
                        "[[grid]] {}: axis `{k}`: expected an array of the values to try, found {} `{}`",
                        i + 1,
                        other.type_str(),
                        short(&other)
                    ),
                ))
            }
        }
    }
    if out.is_empty() {
        return Err(invalid(
            file,
            format!(
                "[[grid]] {}: `axes` is empty (give at least one key with a list of values)",
                i + 1
            ),
        ));
    }
    Ok(out)
}

impl Sweep {
    /// Read, expand and check a sweep file (and every experiment file it names).
    pub fn load(file: &Path) -> Result<Sweep, SweepError> {
        let text = std::fs::read_to_string(file).map_err(|e| invalid(file, format!("cannot read: {e}")))?;
        let parsed: SweepFile = toml::from_str(&text).map_err(|e| invalid(file, e.message()))?;
        let dir = file
            .parent()
            .filter(|d| !d.as_os_str().is_empty())
            .unwrap_or(Path::new("."));
        let name = parsed
            .sweep
            .name
            .clone()
            .unwrap_or_else(|| file.file_stem().and_then(|s| s.to_str()).unwrap_or("sweep").to_string());
        if name.is_empty() || sanitize(&name) != name {
            return Err(invalid(
                file,
                format!("sweep.name `{name}`: expected letters, digits, `.`, `_` or `-`"),
            ));
        }
        if parsed.sweep.concurrency == Some(0) {
            return Err(invalid(
                file,
                "sweep.concurrency: expected a positive number of episodes in flight",
            ));
        }
        if parsed.sweep.limit == Some(0) {
            return Err(invalid(
                file,
                "sweep.limit: expected a positive number of episodes per run",
            ));
        }
        if let Some(v) = parsed.sweep.max_usd {
            if !(v >= 0.0 && v.is_finite()) {
                return Err(invalid(
                    file,
                    "sweep.max_usd: expected a non-negative number of dollars",
                ));
            }
        }
        let mut common = Vec::new();
        flatten("", &parsed.set, &mut common);
        let mut planned: Vec<Planned> = Vec::new();
        for (i, r) in parsed.runs.iter().enumerate() {
            let source = dir.join(&r.config);
            let name = r
                .name
                .clone()
                .unwrap_or_else(|| source.file_stem().and_then(|s| s.to_str()).unwrap_or("run").to_string());
            let mut ov = common.clone();
            flatten("", &r.set, &mut ov);
            planned.push((name, source, ov, format!("[[runs]] {}", i + 1)));
        }
        for (i, g) in parsed.grid.iter().enumerate() {
            let source = dir.join(&g.base);
            let prefix = g.name.clone().unwrap_or_else(|| {
                source
                    .file_stem()
                    .and_then(|s| s.to_str())
                    .unwrap_or("grid")
                    .to_string()
            });
            let axes = axes(file, i, &g.axes)?;
            let last = |k: &str| k.rsplit('.').next().unwrap_or(k).to_string();
            let shared_last: BTreeSet<String> = {
                let mut seen = BTreeSet::new();
                axes.iter()
                    .filter(|(k, _)| !seen.insert(last(k)))
                    .map(|(k, _)| last(k))
                    .collect()
            };
            let mut base = common.clone();
            flatten("", &g.set, &mut base);
            // The cartesian product, first axis slowest.
            let mut combos: Vec<Vec<usize>> = vec![Vec::new()];
            for (_, values) in &axes {
                combos = combos
                    .into_iter()
                    .flat_map(|c| (0..values.len()).map(move |j| [c.clone(), vec![j]].concat()))
                    .collect();
            }
            for combo in combos {
                let mut ov = base.clone();
                let mut parts = vec![prefix.clone()];
                for ((key, values), j) in axes.iter().zip(&combo) {
                    let v = &values[*j];
                    ov.push((key.clone(), v.clone()));
                    let label = if shared_last.contains(&last(key)) {
                        key.clone()
                    } else {
                        last(key)
                    };
                    let value = if v.is_table() || v.is_array() {
                        (j + 1).to_string()
                    } else {
                        short(v)
                    };
                    parts.push(format!("{label}_{value}"));
                }
                planned.push((
                    sanitize(&parts.join("-")),
                    source.clone(),
                    ov,
                    format!("[[grid]] {}", i + 1),
                ));
            }
        }
        if planned.is_empty() {
            return Err(invalid(
                file,
                "no runs: add [[runs]] with `config = \"...\"` or a [[grid]] with `base` and `axes`",
            ));
        }
        let mut names = BTreeSet::new();
        let mut runs = Vec::with_capacity(planned.len());
        for (name, source, overrides, whence) in planned {
            if name.is_empty() || sanitize(&name) != name {
                return Err(invalid(
                    file,
                    format!("{whence}: run name `{name}`: expected letters, digits, `.`, `_` or `-`"),
                ));
            }
            if !names.insert(name.clone()) {
                return Err(invalid(
                    file,
                    format!("{whence}: two runs are named `{name}` (give one a `name`)"),
                ));
            }
            let config = effective_config(file, &name, &whence, &source, &overrides)?;
            runs.push(PlannedRun {
                name,
                source,
                overrides,
                config,
            });
        }
        let llm = session_llm(file, &runs)?;
        if let Some(b) = &parsed.sweep.base {
            check_base(&runs, b).map_err(|e| invalid(file, format!("sweep.base: {e}")))?;
        }
        Ok(Sweep {
            file: file.to_path_buf(),
            sha256: hex::encode(Sha256::digest(text.as_bytes())),
            name,
            concurrency: parsed.sweep.concurrency,
            max_usd: parsed.sweep.max_usd,
            limit: parsed.sweep.limit,
            base: parsed.sweep.base.clone(),
            runs,
            llm,
        })
    }
}

/// `base` must name one of the runs.
fn check_base(runs: &[PlannedRun], base: &str) -> Result<(), String> {
    if runs.iter().any(|r| r.name == base) {
        return Ok(());
    }
    let names: Vec<&str> = runs.iter().map(|r| r.name.as_str()).collect();
    Err(format!(
        "`{base}` is not a run of this sweep (its runs: {})",
        names.join(", ")
    ))
}

/// The experiment `source` with `overrides` applied, parsed and checked like a file.
fn effective_config(
    file: &Path,
    name: &str,
    whence: &str,
    source: &Path,
    overrides: &[(String, toml::Value)],
) -> Result<ExperimentConfig, SweepError> {
    let here = |msg: String| invalid(file, format!("run `{name}` ({whence}): {msg}"));
    // The experiment as `eval` reads it: with the files it extends.
    let base = Resolved::read(source).map_err(|e| here(e.to_string()))?.doc;
    let parse = |doc: &toml::Table| -> Result<ExperimentConfig, String> {
        let text = toml::to_string(doc).map_err(|e| e.to_string())?;
        toml::from_str::<ExperimentConfig>(&text).map_err(|e| e.message().to_string())
    };
    if let Err(e) = parse(&base) {
        return Err(here(format!("{}: {e}", source.display())));
    }
    let mut doc = base.clone();
    for (key, value) in overrides {
        apply(&mut doc, key, value).map_err(|e| here(format!("key `{key}`: {e}")))?;
    }
    let mut config = match parse(&doc) {
        Ok(c) => c,
        Err(e) => {
            // Name the override that causes this error on its own, if one does.
            let culprit = overrides.iter().find(|(key, value)| {
                let mut alone = base.clone();
                apply(&mut alone, key, value).is_ok() && parse(&alone).err().as_deref() == Some(e.as_str())
            });
            return Err(match culprit {
                Some((key, value)) => here(format!("key `{key}` = {value}: {e}")),
                None => here(format!("{e} (with the overrides applied)")),
            });
        }
    };
    // Paths relative to the experiment file, as `eval` reads them, made absolute: the
    // effective config lives in the run directory.
    let source_dir = source.parent().unwrap_or(Path::new("."));
    let anchor = |f: &mut PathBuf| {
        if f.is_relative() {
            *f = std::path::absolute(source_dir.join(&*f)).unwrap_or_else(|_| f.clone());
        }
    };
    if let Some(f) = config.perception.file.as_mut() {
        anchor(f);
    }
    for m in &mut config.follower.models {
        if let FollowerSpec::Onnx(dir) = m {
            anchor(dir);
        }
    }
    let shown = PathBuf::from(format!("{} (run `{name}`)", file.display()));
    config
        .llm
        .validate(&shown)
        .map_err(|e| SweepError::Invalid(e.to_string()))?;
    config
        .validate_pipeline(&shown)
        .map_err(|e| SweepError::Invalid(e.to_string()))?;
    config
        .check_roles(&shown)
        .map_err(|e| SweepError::Invalid(e.to_string()))?;
    Ok(config)
}

/// The one gateway's configuration for all runs.
fn session_llm(file: &Path, runs: &[PlannedRun]) -> Result<LlmConfig, SweepError> {
    let models = union_models(runs.iter().map(|r| (r.name.as_str(), &r.config.llm))).map_err(|e| invalid(file, e))?;
    let first = &runs[0];
    for r in &runs[1..] {
        for (what, same) in [
            ("llm.retry", r.config.llm.retry == first.config.llm.retry),
            ("llm.cache", r.config.llm.cache == first.config.llm.cache),
        ] {
            if !same {
                return Err(invalid(
                    file,
                    format!("runs `{}` and `{}` differ in {what}; one gateway and one cache serve the sweep (set it for all in [set])", first.name, r.name),
                ));
            }
        }
    }
    let llm = LlmConfig {
        models,
        roles: BTreeMap::new(),
        retry: first.config.llm.retry,
        cache: first.config.llm.cache.clone(),
        max_usd: None,
    };
    // Keys of different runs calling one provider model share its limiter: same limits.
    llm.validate(&PathBuf::from(format!("{} (all runs' models)", file.display())))
        .map_err(|e| SweepError::Invalid(e.to_string()))?;
    Ok(llm)
}

/// The text of a run's `config.toml`.
fn config_text(sweep: &Sweep, run: &PlannedRun) -> String {
    let mut head = format!(
        "# Effective experiment of run `{}` of sweep `{}` ({}).\n# From {}",
        run.name,
        sweep.name,
        sweep.file.display(),
        run.source.display()
    );
    if run.overrides.is_empty() {
        head.push_str(", as it is.\n");
    } else {
        head.push_str(" with:\n");
        for (k, v) in &run.overrides {
            head.push_str(&format!("#   {k} = {v}\n"));
        }
    }
    format!("{head}\n{}", effective_experiment_toml(&run.config))
}

/// An experiment as the TOML of a sweep run's `config.toml`: every default spelt out (but a
/// model's `limiter` when it is the local default, and optional keys that are unset).
/// `docs/configuration.md` is checked against it (tests/config_doc.rs).
pub fn effective_experiment_toml(config: &ExperimentConfig) -> String {
    // The agent and NavGPT's section are left out of the experiment's hash when they are the
    // defaults (FlexVLN experiments keep their hashes); here they are spelt out too.
    let Ok(mut t) = toml::Table::try_from(config) else {
        return String::new();
    };
    t.entry("agent").or_insert_with(|| config.agent().name().into());
    if let Ok(n) = toml::Value::try_from(&config.navgpt) {
        t.entry("navgpt").or_insert(n);
    }
    toml::to_string(&t).unwrap_or_default()
}

/// How `flexvln sweep` runs.
#[derive(Debug, Clone, Default)]
pub struct SweepOptions {
    /// The sweep file (fresh sweeps; a resumed one reads it from its `sweep.json`).
    pub file: PathBuf,
    pub out: PathBuf,
    pub resume: bool,
    pub dry_run: bool,
    pub concurrency: Option<usize>,
    pub max_usd: Option<f64>,
    pub limit: Option<usize>,
    pub shard: Option<(usize, usize)>,
    pub progress: bool,
    /// The run to compare the others with (overrides `[sweep] base`).
    pub base: Option<String>,
}

impl SweepOptions {
    /// Options to resume the sweep in `dir`.
    pub fn resuming(dir: &Path) -> Result<SweepOptions, SweepError> {
        let m = read_sweep_manifest(dir)?;
        let file = m["sweep_file"]
            .as_str()
            .map(PathBuf::from)
            .ok_or_else(|| invalid(&dir.join("sweep.json"), "no sweep_file"))?;
        let limit = m["selection"]["limit"].as_u64().map(|n| n as usize);
        let shard = m["selection"]["shard"]
            .as_object()
            .and_then(|s| Some((s.get("index")?.as_u64()? as usize, s.get("count")?.as_u64()? as usize)));
        Ok(SweepOptions {
            file,
            out: dir.to_path_buf(),
            resume: true,
            limit,
            shard,
            ..Default::default()
        })
    }
}

fn read_sweep_manifest(dir: &Path) -> Result<Value, SweepError> {
    let p = dir.join("sweep.json");
    let bytes = std::fs::read(&p).map_err(|e| invalid(&p, format!("{e} (is this a sweep directory?)")))?;
    serde_json::from_slice(&bytes).map_err(|e| invalid(&p, e))
}

/// Where a run of the sweep stands.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum RunState {
    /// Not started.
    New,
    /// Started, not every episode recorded.
    Partial,
    /// Every episode recorded (none stopped by a fatal error).
    Done,
}

/// Every selected episode has a record that a fatal error did not cut short.
fn state_of(dir: &Path) -> Result<(RunState, usize, usize), SweepError> {
    if !dir.join("manifest.json").is_file() {
        return Ok((RunState::New, 0, 0));
    }
    let m = read_manifest(dir)?;
    let selected: BTreeSet<String> = m["episodes"]
        .as_array()
        .into_iter()
        .flatten()
        .filter_map(|v| v.as_str().map(str::to_string))
        .collect();
    // Read only (a dry run writes nothing): a torn last line is left out here and cut by
    // the run's resume; a bad line elsewhere is an error naming it.
    let path = dir.join("episodes.jsonl");
    let text = std::fs::read_to_string(&path).unwrap_or_default();
    let done: BTreeSet<String> = parse_episode_records(&path, &text)?
        .records
        .into_iter()
        .filter(|r| !stopped_by_fatal(r))
        .map(|r| r.instr_id)
        .collect();
    let n = selected.intersection(&done).count();
    let state = if n == selected.len() && dir.join("metrics.json").is_file() {
        RunState::Done
    } else {
        RunState::Partial
    };
    Ok((state, n, selected.len()))
}

/// The differences between what a run directory's `config.toml` holds and what the sweep
/// file now gives.
fn config_differences(stored: &Path, now: &ExperimentConfig) -> Vec<String> {
    let Ok(old) = ExperimentConfig::load(stored) else {
        return vec![format!("{} no longer parses", stored.display())];
    };
    if old == *now {
        return Vec::new();
    }
    let leaves = |c: &ExperimentConfig| -> BTreeMap<String, String> {
        let t: toml::Table = toml::from_str(&toml::to_string(c).unwrap_or_default()).unwrap_or_default();
        let mut out = Vec::new();
        flatten("", &t, &mut out);
        out.into_iter().map(|(k, v)| (k, v.to_string())).collect()
    };
    let (a, b) = (leaves(&old), leaves(now));
    let keys: BTreeSet<&String> = a.keys().chain(b.keys()).collect();
    keys.into_iter()
        .filter(|k| a.get(*k) != b.get(*k))
        .map(|k| {
            format!(
                "{k}: {} -> {}",
                a.get(k).map(String::as_str).unwrap_or("(unset)"),
                b.get(k).map(String::as_str).unwrap_or("(unset)")
            )
        })
        .collect()
}

/// One row of the sweep's summary.
#[derive(Debug, Clone, Serialize)]
pub struct SummaryRow {
    pub name: String,
    /// The agent the run's experiment names (`flexvln`, `navgpt`).
    pub agent: String,
    /// `finished`, `stopped` (some episodes not recorded: a fatal error), `skipped` (done
    /// before this session) or `failed` (its results could not be written).
    pub status: String,
    pub episodes: usize,
    pub selected: usize,
    pub metrics: Value,
    pub calls: u64,
    pub cache_hits: u64,
    pub tokens: u64,
    pub cost_usd: f64,
    pub error: Option<String>,
    /// Paired differences to the base run (absent for the base itself and without a base).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub vs_base: Option<Value>,
}

/// What a sweep did (or, for a dry run, would do).
#[derive(Debug, Clone, Serialize)]
pub struct SweepSummary {
    pub name: String,
    pub out: PathBuf,
    pub rows: Vec<SummaryRow>,
    pub wall_s: f64,
    /// Calls this session sent to the provider (the rest were answered by the cache).
    pub provider_calls: u64,
    /// The run the others are compared with.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub base: Option<String>,
}

/// A dry run's view of one run.
#[derive(Debug, Clone, Serialize)]
pub struct PlanRow {
    pub name: String,
    pub agent: String,
    pub source: String,
    pub overrides: Vec<String>,
    pub dataset: String,
    pub split: String,
    pub episodes: usize,
    pub state: RunState,
    pub recorded: usize,
}

impl SweepSummary {
    /// A text table, one row per run.
    pub fn table(&self) -> String {
        const KEYS: [&str; 9] = ["sr", "spl", "osr", "rgs", "rgspl", "ne", "ndtw", "gp", "tl"];
        let keys: Vec<&str> = KEYS
            .into_iter()
            .filter(|k| {
                self.rows
                    .iter()
                    .any(|r| r.metrics.get(*k).is_some_and(Value::is_number))
            })
            .collect();
        let width = self.rows.iter().map(|r| r.name.len()).max().unwrap_or(3).max(3);
        let mut s = format!("{:<width$}  {:<7} {:<8} {:>9}", "run", "agent", "status", "episodes");
        for k in &keys {
            s.push_str(&format!(" {:>7}", k.to_uppercase()));
        }
        s.push_str(&format!(
            " {:>7} {:>6} {:>10} {:>9}\n",
            "calls", "hits", "tokens", "cost $"
        ));
        for r in &self.rows {
            s.push_str(&format!(
                "{:<width$}  {:<7} {:<8} {:>9}",
                r.name,
                r.agent,
                r.status,
                format!("{}/{}", r.episodes, r.selected)
            ));
            for k in &keys {
                match r.metrics.get(*k).and_then(Value::as_f64) {
                    Some(v) => s.push_str(&format!(" {v:>7.2}")),
                    None => s.push_str(&format!(" {:>7}", "-")),
                }
            }
            s.push_str(&format!(
                " {:>7} {:>6} {:>10} {:>9.4}\n",
                r.calls, r.cache_hits, r.tokens, r.cost_usd
            ));
            if let Some(e) = &r.error {
                s.push_str(&format!("{:<width$}  error: {e}\n", ""));
            }
        }
        if let Some(base) = &self.base {
            s.push_str(&self.differences_table(base, &keys, width));
        }
        s
    }

    /// Each run's paired differences to the base run (from `vs_base`).
    fn differences_table(&self, base: &str, keys: &[&str], width: usize) -> String {
        let keys: Vec<&str> = keys.iter().copied().filter(|k| *k != "tl").collect();
        let mut s = format!(
            "\ndifferences to base `{base}` (B − A over the episodes both recorded; * = the interval excludes 0 and the test rejects at 5 %):\n{:<width$}  {:>9}",
            "run", "common"
        );
        for k in &keys {
            s.push_str(&format!(" {:>22}", k.to_uppercase()));
        }
        s.push('\n');
        let mut described = None;
        for r in self.rows.iter().filter(|r| r.name != base) {
            let Some(v) = &r.vs_base else { continue };
            if let Some(e) = v.get("error").and_then(Value::as_str) {
                s.push_str(&format!("{:<width$}  not compared: {e}\n", r.name));
                continue;
            }
            described.get_or_insert_with(|| {
                format!(
                    "{} % paired bootstrap over {}, {} resamples, seed {}",
                    v["level"]
                        .as_f64()
                        .map(crate::benchmark::stats::fmt_level)
                        .unwrap_or_default(),
                    if v["method"] == "scans" {
                        format!("{} scans", v["clusters"])
                    } else {
                        format!("{} episodes", v["common"])
                    },
                    v["resamples"],
                    v["seed"]
                )
            });
            s.push_str(&format!("{:<width$}  {:>9}", r.name, v["common"].to_string()));
            let metrics = v["metrics"].as_array().cloned().unwrap_or_default();
            for k in &keys {
                match metrics.iter().find(|m| m["key"] == *k) {
                    Some(m) => {
                        let f = |x: &str| m[x].as_f64().unwrap_or(0.0);
                        let mark = if m["significant"] == true { "*" } else { " " };
                        s.push_str(&format!(
                            " {:>22}",
                            format!("{:+.2}{mark} [{:+.1}, {:+.1}]", f("diff"), f("lo"), f("hi"))
                        ));
                    }
                    None => s.push_str(&format!(" {:>22}", "-")),
                }
            }
            s.push('\n');
        }
        if let Some(d) = described {
            s.push_str(&format!("(intervals: {d}; p-values in summary.json)\n"));
        }
        s
    }
}

/// Render a dry run.
pub fn plan_table(rows: &[PlanRow]) -> String {
    let width = rows.iter().map(|r| r.name.len()).max().unwrap_or(3).max(3);
    let mut s = format!(
        "{:<width$}  {:<7} {:<8} {:>9}  {:<28} overrides\n",
        "run", "agent", "state", "episodes", "experiment"
    );
    for r in rows {
        let progress = if r.state == RunState::New {
            r.episodes.to_string()
        } else {
            format!("{}/{}", r.recorded, r.episodes)
        };
        s.push_str(&format!(
            "{:<width$}  {:<7} {:<8} {:>9}  {:<28} {}\n",
            r.name,
            r.agent,
            format!("{:?}", r.state).to_lowercase(),
            progress,
            r.source,
            r.overrides.join(", ")
        ));
    }
    s
}

fn now_s() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs())
        .unwrap_or(0)
}

/// Expand the sweep and, unless `dry_run`, run it. A dry run checks everything that can be
/// checked without calling a model (files, keys, values, roles, models, the shared limiters)
/// and writes nothing.
pub fn plan(root: &DataRoot, opts: &SweepOptions) -> Result<(Sweep, Vec<PlanRow>), SweepError> {
    let sweep = Sweep::load(&opts.file)?;
    let mut shared = SharedData::new(root)?;
    let mut rows = Vec::new();
    for run in &sweep.runs {
        let scoring = shared.scoring(run.config.run.dataset.kind(), &run.config.run.split)?;
        let mut n = run
            .config
            .run
            .subset
            .select(&scoring.episodes, run.config.run.seed)
            .len();
        if let Some(l) = opts.limit {
            n = n.min(l);
        }
        if let Some((i, count)) = opts.shard {
            n = (0..n).filter(|j| j % count == i).count();
        }
        let (state, recorded, selected) = state_of(&opts.out.join(&run.name))?;
        rows.push(PlanRow {
            name: run.name.clone(),
            agent: run.config.agent().name().to_string(),
            source: run.source.display().to_string(),
            overrides: run.overrides.iter().map(|(k, v)| format!("{k} = {v}")).collect(),
            dataset: run.config.run.dataset.kind().name().to_string(),
            split: run.config.run.split.clone(),
            episodes: if state == RunState::New { n } else { selected },
            state,
            recorded,
        });
    }
    if let Some(b) = &opts.base {
        check_base(&sweep.runs, b).map_err(|e| SweepError::Invalid(format!("--base: {e}")))?;
    }
    check_limiters(&sweep.llm)?;
    Ok((sweep, rows))
}

/// Run (or resume) a sweep. Blocks.
pub fn sweep(root: &DataRoot, opts: &SweepOptions) -> Result<SweepSummary, SweepError> {
    let started = std::time::Instant::now();
    let mut sweep = Sweep::load(&opts.file)?;
    if opts.limit.is_some() {
        sweep.limit = opts.limit;
    }
    let base = opts.base.clone().or_else(|| sweep.base.clone());
    if let Some(b) = &opts.base {
        check_base(&sweep.runs, b).map_err(|e| SweepError::Invalid(format!("--base: {e}")))?;
    }
    if let Some((i, n)) = opts.shard {
        if n == 0 || i >= n {
            return Err(SweepError::Invalid(format!(
                "--shard {i}/{n}: expected i/n with 0 <= i < n"
            )));
        }
    }
    std::fs::create_dir_all(&opts.out).map_err(|e| invalid(&opts.out, e))?;
    let _lock = lock_dir(&opts.out, "sweep")?;
    let file_abs = std::path::absolute(&sweep.file).unwrap_or_else(|_| sweep.file.clone());
    let selection = json!({"limit": sweep.limit, "shard": opts.shard.map(|(i, n)| json!({"index": i, "count": n}))});
    let runs_json: Vec<Value> = sweep
        .runs
        .iter()
        .map(|r| {
            json!({
                "name": r.name,
                "source": r.source.display().to_string(),
                "set": r.overrides.iter().map(|(k, v)| (k.clone(), serde_json::to_value(v).unwrap_or(Value::Null))).collect::<serde_json::Map<_, _>>(),
            })
        })
        .collect();
    let mut manifest = json!({
        "name": sweep.name,
        "sweep_file": file_abs.display().to_string(),
        "sweep_sha256": sweep.sha256,
        "selection": selection,
        "runs": runs_json,
        "git_revision": crate::GIT_REVISION,
        "started_unix_s": now_s(),
    });
    let manifest_path = opts.out.join("sweep.json");
    if opts.resume {
        check_resume(&sweep, opts, &mut manifest)?;
    } else if manifest_path.exists() {
        return Err(SweepError::Invalid(format!(
            "{} already holds a sweep: use --resume {} to continue it, or another --out",
            opts.out.display(),
            opts.out.display()
        )));
    }
    write_atomic(
        &manifest_path,
        serde_json::to_vec_pretty(&manifest).unwrap_or_default().as_slice(),
    )?;

    // Prepare every run that has something left to do.
    let mut shared = SharedData::new(root)?;
    let spend = Arc::new(Ledger::open(sweep.name.clone(), None).map_err(EvalError::from)?);
    let mut prepared = Vec::new();
    let mut rows: Vec<Option<SummaryRow>> = vec![None; sweep.runs.len()];
    let mut order = Vec::new();
    for (i, r) in sweep.runs.iter().enumerate() {
        let dir = opts.out.join(&r.name);
        let (state, recorded, selected) = state_of(&dir)?;
        if state == RunState::Done {
            rows[i] = Some(skipped_row(r, &dir, recorded, selected));
            continue;
        }
        std::fs::create_dir_all(&dir).map_err(|e| invalid(&dir, e))?;
        let config_path = std::path::absolute(dir.join("config.toml")).unwrap_or_else(|_| dir.join("config.toml"));
        if state == RunState::New {
            write_atomic(&config_path, config_text(&sweep, r).as_bytes())?;
        }
        let mut eval_opts = match state {
            RunState::New => EvalOptions {
                config: config_path,
                out: dir.clone(),
                limit: sweep.limit,
                shard: opts.shard,
                ..Default::default()
            },
            _ => EvalOptions::resuming(&dir)?,
        };
        eval_opts.config = std::path::absolute(&eval_opts.config).unwrap_or(eval_opts.config);
        let mut run = prepare(&mut shared, &eval_opts, Some(spend.clone()))?;
        run.max_usd = r.config.llm.max_usd;
        if state == RunState::Partial {
            tracing::info!(run = %r.name, recorded, selected, "resuming a partial run");
        }
        order.push(i);
        prepared.push(run);
    }
    let concurrency = opts
        .concurrency
        .or(sweep.concurrency)
        .unwrap_or_else(|| sweep.runs.iter().map(|r| r.config.run.concurrency).max().unwrap_or(64))
        .max(1);
    let paid_before = spend.summary().total;
    let outcomes = if prepared.is_empty() {
        Vec::new()
    } else {
        let plan = SessionPlan {
            cache: Arc::new(ResponseCache::new(sweep.llm.cache.mode, sweep.llm.cache.dir.clone())),
            llm: sweep.llm.clone(),
            spend: spend.clone(),
            max_usd: opts.max_usd.or(sweep.max_usd),
            limit_share: opts.shard.map(|(_, n)| n as u32),
            concurrency,
            progress: opts.progress,
            chaos: None,
        };
        Session::run(&shared, prepared, plan)?
    };
    for (i, outcome) in order.iter().zip(outcomes) {
        let r = &sweep.runs[*i];
        let dir = opts.out.join(&r.name);
        let (_, recorded, selected) = state_of(&dir).unwrap_or((RunState::Partial, 0, 0));
        rows[*i] = Some(match outcome {
            Ok(s) => {
                let t = &s.ledger.total;
                SummaryRow {
                    name: r.name.clone(),
                    agent: r.config.agent().name().to_string(),
                    status: if recorded == selected {
                        "finished".into()
                    } else {
                        "stopped".into()
                    },
                    episodes: recorded,
                    selected,
                    metrics: s.metrics.clone(),
                    calls: t.calls,
                    cache_hits: t.cache_hits,
                    tokens: t.total_tokens(),
                    cost_usd: t.cost_usd,
                    error: None,
                    vs_base: None,
                }
            }
            Err(e) => SummaryRow {
                status: "failed".into(),
                error: Some(e.to_string()),
                ..skipped_row(r, &dir, recorded, selected)
            },
        });
    }
    let paid = spend.summary().total;
    let mut rows: Vec<SummaryRow> = rows.into_iter().flatten().collect();
    if let Some(base) = &base {
        super::compare::differences_to_base(&mut shared, &opts.out, base, &mut rows);
    }
    let summary = SweepSummary {
        name: sweep.name.clone(),
        out: opts.out.clone(),
        base,
        rows,
        wall_s: started.elapsed().as_secs_f64(),
        provider_calls: (paid.calls - paid.cache_hits).saturating_sub(paid_before.calls - paid_before.cache_hits),
    };
    write_atomic(
        &opts.out.join("summary.json"),
        serde_json::to_vec_pretty(&summary).unwrap_or_default().as_slice(),
    )?;
    Ok(summary)
}

/// A resumed sweep must expand as it did: the same runs, selection and effective configs.
/// Keeps the first start time and adds this resume's.
fn check_resume(sweep: &Sweep, opts: &SweepOptions, manifest: &mut Value) -> Result<(), SweepError> {
    let old = read_sweep_manifest(&opts.out)?;
    let mut differences = Vec::new();
    let old_names: Vec<&str> = old["runs"]
        .as_array()
        .into_iter()
        .flatten()
        .filter_map(|r| r["name"].as_str())
        .collect();
    let new_names: Vec<&str> = sweep.runs.iter().map(|r| r.name.as_str()).collect();
    for n in old_names.iter().filter(|n| !new_names.contains(n)) {
        differences.push(format!("run `{n}` is no longer in the sweep"));
    }
    for n in new_names.iter().filter(|n| !old_names.contains(n)) {
        differences.push(format!("run `{n}` is new"));
    }
    if old["selection"] != manifest["selection"] {
        differences.push(format!(
            "the selection changed: {} -> {}",
            old["selection"], manifest["selection"]
        ));
    }
    for r in &sweep.runs {
        let stored = opts.out.join(&r.name).join("config.toml");
        if old_names.contains(&r.name.as_str()) && stored.is_file() {
            for d in config_differences(&stored, &r.config) {
                differences.push(format!("run `{}`: {d}", r.name));
            }
        }
    }
    if !differences.is_empty() {
        return Err(SweepError::Invalid(format!(
            "{}: resume refused: the sweep changed since it started ({}):\n  {}\n(restore it, or start a new sweep in another directory)",
            opts.out.display(),
            sweep.file.display(),
            differences.join("\n  ")
        )));
    }
    manifest["started_unix_s"] = old["started_unix_s"].clone();
    let mut resumed = old["resumed_unix_s"].as_array().cloned().unwrap_or_default();
    resumed.push(json!(now_s()));
    manifest["resumed_unix_s"] = json!(resumed);
    Ok(())
}

/// The row of a run this session did not execute, from its directory.
fn skipped_row(run: &PlannedRun, dir: &Path, recorded: usize, selected: usize) -> SummaryRow {
    let metrics = std::fs::read(dir.join("metrics.json"))
        .ok()
        .and_then(|b| serde_json::from_slice(&b).ok())
        .unwrap_or(Value::Null);
    let ledger = Ledger::read(&dir.join("ledger.jsonl"))
        .map(|c| LedgerSummary::from_records(&c))
        .unwrap_or_default();
    let t = &ledger.total;
    SummaryRow {
        name: run.name.clone(),
        agent: run.config.agent().name().to_string(),
        status: "skipped".into(),
        episodes: recorded,
        selected,
        metrics,
        calls: t.calls,
        cache_hits: t.cache_hits,
        tokens: t.total_tokens(),
        cost_usd: t.cost_usd,
        error: None,
        vs_base: None,
    }
}
