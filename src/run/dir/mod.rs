//! The run directory, the one module that creates, locks, reads and writes it. `eval`,
//! `eval --resume`, `sweep`, `merge` and `report` all go through it.
//!
//! ```text
//! <out>/manifest.json     the typed [`Manifest`]: effective config and its hash, prompt hashes, models,
//!                         git revision, episode list, settings, absolute input paths, start/resume times
//! <out>/episodes.jsonl    one EpisodeRecord per episode the agent finished (appended, fsynced);
//!                         never an outage: see failures.jsonl
//! <out>/failures.jsonl    one line per episode that ended without an outcome (infrastructure or a
//!                         fatal stop): not scored, run again by `--resume`
//! <out>/ledger.jsonl      the gateway's per-call ledger
//! <out>/submission.json   the official submission file of the dataset
//! <out>/metrics.json      `flexvln score --json` of the submission (same code), with the run's
//!                         `selection`: selected, scored, not run, complete
//! <out>/engine-<key>.log  the log of each local engine the run started (`spawn = true`)
//! <out>/.lock             held by the process working on the run
//! ```
//!
//! The rules it enforces (nothing is overwritten):
//!
//! - [`RunDir::create`] claims a directory for a new run, sweep or merge: it must not exist,
//!   or be empty; never a run, a file, a directory inside a run, or a locked one.
//! - [`RunDir::open`] takes an existing run (or sweep) for `--resume`, under its lock.
//! - A fresh directory whose run never started (a setup error after it was claimed) is
//!   removed again ([`RunDir::abandon`]), so the same `--out` works once the error is fixed.
//! - [`check_output_file`] is the rule for single output files (`report --out`, `score
//!   --per-episode`, `baseline --out`, ...): never inside a run, never one of the command's
//!   inputs, never an existing file unless `--force`.
//! - Every write is atomic and fsynced ([`crate::files`]); records are appended and fsynced,
//!   and a failed append is an error that stops the run.

pub mod manifest;

pub use manifest::{Manifest, Purpose, RunPaths, RunSettings, Shard};

use serde::{Deserialize, Serialize};
use std::collections::{HashMap, HashSet};
use std::io::Write;
use std::path::{Path, PathBuf};

use crate::agents::{EndReason, EpisodeRecord};
use crate::benchmark::score::{score_entries, ScoreOptions, ScoringContext};
use crate::benchmark::submission;

/// What went wrong with a run directory or an output path.
#[derive(Debug, thiserror::Error)]
pub enum DirError {
    #[error("{path}: {message}")]
    Io { path: PathBuf, message: String },
    #[error("{path}: {message}")]
    Invalid { path: PathBuf, message: String },
    #[error("{}: not a {what} directory (it has no {})", path.display(), if *what == "sweep" { "sweep.json" } else { "manifest.json" })]
    NotARun { path: PathBuf, what: &'static str },
    #[error("{} already holds a {what}: {hint}", path.display())]
    Exists {
        path: PathBuf,
        what: &'static str,
        hint: String,
    },
    #[error("{}: another flexvln process is working on this {what} (it holds {}/.lock)", path.display(), path.display())]
    Locked { path: PathBuf, what: &'static str },
    #[error("{}: the directory is not empty and holds no {what} of flexvln ({entries}); give an empty or new directory", path.display())]
    NotEmpty {
        path: PathBuf,
        what: &'static str,
        entries: String,
    },
    #[error("{}: not a directory", path.display())]
    NotADir { path: PathBuf },
    #[error("{}: inside the run directory {} (a command never writes into a run it did not make)", path.display(), run.display())]
    InsideRun { path: PathBuf, run: PathBuf },
    #[error("{}: is {input}, an input of this command (give another output path)", path.display())]
    IsInput { path: PathBuf, input: String },
    #[error("{}: exists (give another path, or --force to replace it)", path.display())]
    FileExists { path: PathBuf },
    #[error("{path}: {message}")]
    Records { path: PathBuf, message: String },
}

impl DirError {
    pub fn io(path: &Path, e: impl std::fmt::Display) -> DirError {
        DirError::Io {
            path: path.to_path_buf(),
            message: e.to_string(),
        }
    }
}

/// What a directory holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DirKind {
    /// An `eval` run (`manifest.json`).
    Run,
    /// A sweep (`sweep.json`, with one run directory per run).
    Sweep,
    /// The output of `merge` (`manifest.json` with `merged_from`).
    Merge,
}

impl DirKind {
    fn what(self) -> &'static str {
        match self {
            DirKind::Run => "run",
            DirKind::Sweep => "sweep",
            DirKind::Merge => "merged run",
        }
    }
    fn manifest(self) -> &'static str {
        match self {
            DirKind::Sweep => "sweep.json",
            DirKind::Run | DirKind::Merge => Manifest::FILE,
        }
    }
}

/// The files that make a directory a run or a sweep.
const MARKERS: [&str; 2] = [Manifest::FILE, "sweep.json"];
const LOCK: &str = ".lock";

/// `path` made absolute, with its existing part resolved (symbolic links, `..`), so that
/// two spellings of one place compare equal.
pub fn resolved(path: &Path) -> PathBuf {
    let abs = std::path::absolute(path).unwrap_or_else(|_| path.to_path_buf());
    let mut existing = abs.as_path();
    let mut rest: Vec<&std::ffi::OsStr> = Vec::new();
    loop {
        if let Ok(c) = std::fs::canonicalize(existing) {
            let mut out = c;
            for r in rest.iter().rev() {
                out.push(r);
            }
            return out;
        }
        match (existing.parent(), existing.file_name()) {
            (Some(p), Some(name)) => {
                rest.push(name);
                existing = p;
            }
            _ => return abs,
        }
    }
}

/// The nearest run or sweep directory that holds `path` (not `path` itself), stopping at
/// `within` (a sweep creating its own runs).
pub fn enclosing_run(path: &Path, within: Option<&Path>) -> Option<PathBuf> {
    let p = resolved(path);
    let stop = within.map(resolved);
    for a in p.ancestors().skip(1) {
        if stop.as_deref() == Some(a) {
            return None;
        }
        if MARKERS.iter().any(|m| a.join(m).is_file()) {
            return Some(a.to_path_buf());
        }
    }
    None
}

fn entries_of(dir: &Path) -> Result<Vec<String>, DirError> {
    let mut names: Vec<String> = std::fs::read_dir(dir)
        .map_err(|e| DirError::io(dir, e))?
        .filter_map(|e| e.ok())
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| n != LOCK)
        .collect();
    names.sort();
    Ok(names)
}

fn lock(dir: &Path, what: &'static str) -> Result<std::fs::File, DirError> {
    let p = dir.join(LOCK);
    let f = std::fs::OpenOptions::new()
        .create(true)
        .truncate(false)
        .write(true)
        .open(&p)
        .map_err(|e| DirError::io(&p, e))?;
    match f.try_lock() {
        Ok(()) => Ok(f),
        Err(std::fs::TryLockError::WouldBlock) => Err(DirError::Locked {
            path: dir.to_path_buf(),
            what,
        }),
        Err(std::fs::TryLockError::Error(e)) => Err(DirError::io(&p, e)),
    }
}

/// Whether another process holds `dir`'s lock now.
pub fn is_locked(dir: &Path) -> bool {
    let p = dir.join(LOCK);
    match std::fs::OpenOptions::new().write(true).open(&p) {
        Ok(f) => matches!(f.try_lock(), Err(std::fs::TryLockError::WouldBlock)),
        Err(_) => false,
    }
}

/// A run, sweep or merge directory this process holds (its lock lives as long as this value;
/// the OS drops it when the process dies, SIGKILL included).
#[derive(Debug)]
pub struct RunDir {
    path: PathBuf,
    kind: DirKind,
    _lock: std::fs::File,
    /// Claimed for a new run by this process (so everything in it is this process's).
    fresh: bool,
    /// This process made the directory itself (an empty one given by the user stays).
    made: bool,
}

impl RunDir {
    /// Claim `path` for a new directory of `kind`. `within`: the sweep directory a sweep's
    /// run is made in (the only run directory another may hold).
    pub fn create(path: &Path, kind: DirKind, within: Option<&Path>) -> Result<RunDir, DirError> {
        if path.is_file() {
            return Err(DirError::NotADir {
                path: path.to_path_buf(),
            });
        }
        if let Some(run) = enclosing_run(path, within) {
            return Err(DirError::InsideRun {
                path: path.to_path_buf(),
                run,
            });
        }
        if let Some(parent) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
            std::fs::create_dir_all(parent).map_err(|e| DirError::io(parent, e))?;
        }
        let made = match std::fs::create_dir(path) {
            Ok(()) => true,
            Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => false,
            Err(e) => return Err(DirError::io(path, e)),
        };
        let refuse_contents = |names: &[String]| -> Result<(), DirError> {
            if let Some(m) = MARKERS.iter().find(|m| names.iter().any(|n| n == *m)) {
                let held = if *m == "sweep.json" { "sweep" } else { "run" };
                let hint = match (kind, held) {
                    (DirKind::Run, "run") => {
                        format!("use --resume {} to continue it, or another --out", path.display())
                    }
                    (DirKind::Sweep, "sweep") => {
                        format!("use --resume {} to continue it, or another --out", path.display())
                    }
                    (DirKind::Merge, "run") => {
                        "give another --out (or --force to replace an earlier merge)".to_string()
                    }
                    _ => "give another --out".to_string(),
                };
                return Err(DirError::Exists {
                    path: path.to_path_buf(),
                    what: held,
                    hint,
                });
            }
            if !names.is_empty() {
                let shown: Vec<&str> = names.iter().take(5).map(String::as_str).collect();
                let more = if names.len() > 5 { ", …" } else { "" };
                return Err(DirError::NotEmpty {
                    path: path.to_path_buf(),
                    what: kind.what(),
                    entries: format!("{}{more}", shown.join(", ")),
                });
            }
            Ok(())
        };
        if !made {
            if !path.is_dir() {
                return Err(DirError::NotADir {
                    path: path.to_path_buf(),
                });
            }
            refuse_contents(&entries_of(path)?)?;
        }
        let l = lock(path, kind.what())?;
        // Another process may have claimed it between the check and the lock.
        refuse_contents(&entries_of(path)?)?;
        Ok(RunDir {
            path: path.to_path_buf(),
            kind,
            _lock: l,
            fresh: true,
            made,
        })
    }

    /// Take the existing `kind` directory `path` (for `--resume`), under its lock.
    pub fn open(path: &Path, kind: DirKind) -> Result<RunDir, DirError> {
        if !path.join(kind.manifest()).is_file() {
            return Err(DirError::NotARun {
                path: path.to_path_buf(),
                what: if kind == DirKind::Sweep { "sweep" } else { "run" },
            });
        }
        let l = lock(path, kind.what())?;
        Ok(RunDir {
            path: path.to_path_buf(),
            kind,
            _lock: l,
            fresh: false,
            made: false,
        })
    }

    /// Replace an earlier merge's output (`merge --force`): only a directory that holds a
    /// merged run (never a run of `eval`), not locked, and holding none of `inputs`.
    pub fn replace_merge(path: &Path, inputs: &[PathBuf]) -> Result<RunDir, DirError> {
        let m = Manifest::read(path)?;
        if m.merged_from.is_none() {
            return Err(DirError::Exists {
                path: path.to_path_buf(),
                what: "run",
                hint: "it is a run of `eval`, not a merge: --force replaces only an earlier merge".into(),
            });
        }
        for i in inputs {
            if resolved(i).starts_with(resolved(path)) {
                return Err(DirError::IsInput {
                    path: path.to_path_buf(),
                    input: format!("or holds, the run {}", i.display()),
                });
            }
        }
        let l = lock(path, DirKind::Merge.what())?;
        Ok(RunDir {
            path: path.to_path_buf(),
            kind: DirKind::Merge,
            _lock: l,
            fresh: false,
            made: false,
        })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    pub fn kind(&self) -> DirKind {
        self.kind
    }

    /// Whether this process claimed the directory for a new run.
    pub fn is_fresh(&self) -> bool {
        self.fresh
    }

    pub fn file(&self, name: &str) -> PathBuf {
        self.path.join(name)
    }

    /// Write `<dir>/<name>` atomically and durably.
    pub fn write(&self, name: &str, bytes: &[u8]) -> Result<(), DirError> {
        let p = self.file(name);
        crate::files::write_atomic(&p, bytes).map_err(|e| DirError::io(&p, e))
    }

    /// Write the manifest.
    pub fn write_manifest(&self, m: &Manifest) -> Result<(), DirError> {
        let bytes = serde_json::to_vec_pretty(m).map_err(|e| DirError::io(&self.file(Manifest::FILE), e))?;
        self.write(Manifest::FILE, &bytes)
    }

    /// The run never started: a fresh directory is removed again (what this process wrote in
    /// it, and the directory itself if this process made it), so that the same `--out` can
    /// be given once the error is fixed. A resumed run's directory is left as it is.
    pub fn abandon(self) {
        if !self.fresh {
            return;
        }
        if let Ok(names) = entries_of(&self.path) {
            for n in names {
                let p = self.path.join(n);
                let _ = if p.is_dir() {
                    std::fs::remove_dir_all(&p)
                } else {
                    std::fs::remove_file(&p)
                };
            }
        }
        let _ = std::fs::remove_file(self.path.join(LOCK));
        if self.made {
            let _ = std::fs::remove_dir(&self.path);
        }
    }
}

/// The rule for a single output file: never inside a run or sweep directory, never a
/// directory, never one of `inputs` (the command's own input files), never an existing file
/// unless `force`.
pub fn check_output_file(path: &Path, inputs: &[&Path], force: bool) -> Result<(), DirError> {
    if path.is_dir() {
        return Err(DirError::NotADir {
            path: path.to_path_buf(),
        });
    }
    if let Some(run) = enclosing_run(path, None) {
        return Err(DirError::InsideRun {
            path: path.to_path_buf(),
            run,
        });
    }
    let me = resolved(path);
    for i in inputs {
        let r = resolved(i);
        if r == me || me.starts_with(&r) {
            return Err(DirError::IsInput {
                path: path.to_path_buf(),
                input: format!("or is inside, {}", i.display()),
            });
        }
    }
    if !force && std::fs::symlink_metadata(path).is_ok() {
        return Err(DirError::FileExists {
            path: path.to_path_buf(),
        });
    }
    Ok(())
}

/// Write an output file by the rule of [`check_output_file`] (atomically; without `force`
/// the write itself refuses a file that appeared after the check).
pub fn write_output_file(path: &Path, bytes: &[u8], inputs: &[&Path], force: bool) -> Result<(), DirError> {
    check_output_file(path, inputs, force)?;
    if let Some(parent) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent).map_err(|e| DirError::io(parent, e))?;
    }
    let r = if force {
        crate::files::write_atomic(path, bytes)
    } else {
        crate::files::write_new(path, bytes)
    };
    r.map_err(|e| match e.kind() {
        std::io::ErrorKind::AlreadyExists => DirError::FileExists {
            path: path.to_path_buf(),
        },
        _ => DirError::io(path, e),
    })
}

// ---------------------------------------------------------------------------------------
// Records.

/// What [`parse_episode_records`] found in the text of an `episodes.jsonl`.
#[derive(Debug, Clone)]
pub struct ParsedRecords {
    pub records: Vec<EpisodeRecord>,
    /// Bytes of the text that hold whole records (less than its length after a torn line).
    pub whole_len: usize,
    /// The 1-based number of a torn last line (a crash or a write in progress), left out.
    pub torn_line: Option<usize>,
    /// The 1-based line of each record, in order.
    pub lines: Vec<usize>,
}

/// Parse the text of `episodes.jsonl` without touching the file (readers of a run still in
/// progress must not). An unparseable last line is torn and left out; a bad line before it
/// is an error naming the line.
pub fn parse_episode_records(path: &Path, text: &str) -> Result<ParsedRecords, DirError> {
    let mut records = Vec::new();
    let mut numbers = Vec::new();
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
                numbers.push(i + 1);
                whole_len = offset;
            }
            Err(_) if i + 1 == lines.len() => torn_line = Some(i + 1),
            Err(e) => {
                return Err(DirError::Records {
                    path: path.to_path_buf(),
                    message: format!("line {}: not an episode record: {e}", i + 1),
                })
            }
        }
    }
    Ok(ParsedRecords {
        records,
        whole_len,
        torn_line,
        lines: numbers,
    })
}

/// Read `episodes.jsonl` without changing it (a torn last line is left out).
pub fn read_records_readonly(path: &Path) -> Result<ParsedRecords, DirError> {
    match std::fs::read_to_string(path) {
        Ok(t) => parse_episode_records(path, &t),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(ParsedRecords {
            records: Vec::new(),
            whole_len: 0,
            torn_line: None,
            lines: Vec::new(),
        }),
        Err(e) => Err(DirError::io(path, e)),
    }
}

/// Read `episodes.jsonl` of a run this process holds; a torn last line (a crash mid-write)
/// is dropped with a warning and cut from the file. A bad line elsewhere is an error.
pub fn read_episode_records(path: &Path) -> Result<Vec<EpisodeRecord>, DirError> {
    let text = match std::fs::read_to_string(path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(e) => return Err(DirError::io(path, e)),
    };
    let parsed = parse_episode_records(path, &text)?;
    if parsed.torn_line.is_some() {
        tracing::warn!(path = %path.display(), "dropping a torn last line of episodes.jsonl");
    }
    if parsed.whole_len < text.len() {
        let f = std::fs::OpenOptions::new()
            .write(true)
            .open(path)
            .map_err(|e| DirError::io(path, e))?;
        f.set_len(parsed.whole_len as u64).map_err(|e| DirError::io(path, e))?;
        f.sync_all().map_err(|e| DirError::io(path, e))?;
    } else if !text.is_empty() && !text.ends_with('\n') {
        // A complete last record without its newline: end the line before appending more.
        let mut f = std::fs::OpenOptions::new()
            .append(true)
            .open(path)
            .map_err(|e| DirError::io(path, e))?;
        f.write_all(b"\n").map_err(|e| DirError::io(path, e))?;
        f.sync_all().map_err(|e| DirError::io(path, e))?;
    }
    Ok(parsed.records)
}

/// Records that are outcomes of the agent; a record a fatal stop or an outage cut short
/// (written by versions before failures.jsonl existed) is not, and its episode runs again.
pub fn is_outcome(r: &EpisodeRecord) -> bool {
    r.end_reason.is_outcome()
}

/// Check records against the run's selection before anything is written: every record an
/// episode of `selected`, none twice. The error names the file, the line and the episode.
pub fn check_records(path: &Path, parsed: &ParsedRecords, selected: &[String]) -> Result<(), DirError> {
    let known: HashSet<&str> = selected.iter().map(String::as_str).collect();
    let mut first: HashMap<&str, usize> = HashMap::new();
    for (r, line) in parsed.records.iter().zip(&parsed.lines) {
        if !known.contains(r.instr_id.as_str()) {
            return Err(DirError::Records {
                path: path.to_path_buf(),
                message: format!(
                    "line {line}: episode {} is not one of the {} episodes the manifest selected",
                    shown(&r.instr_id),
                    selected.len()
                ),
            });
        }
        if let Some(earlier) = first.insert(r.instr_id.as_str(), *line) {
            return Err(DirError::Records {
                path: path.to_path_buf(),
                message: format!(
                    "line {line}: episode {} is recorded twice (also line {earlier}); remove one of the lines to resume",
                    shown(&r.instr_id)
                ),
            });
        }
    }
    Ok(())
}

/// An id from a file, safe to print (control characters escaped).
pub fn shown(id: &str) -> String {
    crate::redact::escape_control(id).into_owned()
}

/// Appends records to a run's `episodes.jsonl`, fsynced; a failed write is an error.
#[derive(Debug)]
pub struct RecordLog {
    path: PathBuf,
    file: std::fs::File,
}

impl RecordLog {
    pub fn open(path: &Path) -> Result<RecordLog, DirError> {
        let file = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(path)
            .map_err(|e| DirError::io(path, e))?;
        Ok(RecordLog {
            path: path.to_path_buf(),
            file,
        })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    pub fn append<T: Serialize>(&mut self, value: &T) -> Result<(), DirError> {
        let line = serde_json::to_string(value).map_err(|e| DirError::io(&self.path, e))?;
        crate::files::append_synced(&mut self.file, &line)
            .map_err(|e| DirError::io(&self.path, format!("cannot append a record: {e}")))
    }
}

/// One line of `failures.jsonl`: an episode that ended without an outcome.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct FailureLine {
    pub instr_id: String,
    /// `infrastructure` or `fatal`.
    pub end_reason: EndReason,
    pub error: Option<String>,
    pub unix_s: u64,
    pub elapsed_s: f64,
}

/// The official submission, the scorer's metrics and the run's coverage, written into `out`
/// (submission in split order). The records are scored before anything is written: a bad
/// record set writes neither file.
pub(crate) fn write_results(
    scoring: &ScoringContext,
    records: &mut [EpisodeRecord],
    selected: usize,
    config: &serde_json::Value,
    out: &Path,
) -> Result<serde_json::Value, crate::run::EvalError> {
    let order: HashMap<&str, usize> = scoring
        .episodes
        .iter()
        .enumerate()
        .map(|(i, e)| (e.instr_id.as_str(), i))
        .collect();
    records.sort_by_key(|r| order.get(r.instr_id.as_str()).copied().unwrap_or(usize::MAX));
    let entries = submission_entries(records);
    let sub = submission::to_json(scoring.dataset, &entries);
    let opts = ScoreOptions {
        expand: false,
        allow_missing: entries.len() < scoring.episodes.len(),
    };
    let mut metrics = score_entries(scoring, &entries, opts, "submission.json")?.to_json();
    // Results made with ground truth or with stand-ins must say so.
    for (k, v) in labels(config) {
        metrics[k] = v.into();
    }
    metrics["selection"] = serde_json::json!({
        "selected": selected,
        "scored": records.len(),
        "not_run": selected.saturating_sub(records.len()),
        "complete": records.len() >= selected,
    });
    let write = |name: &str, bytes: Vec<u8>| {
        let p = out.join(name);
        crate::files::write_atomic(&p, &bytes).map_err(|e| DirError::io(&p, e))
    };
    write("submission.json", serde_json::to_vec(&sub).unwrap_or_default())?;
    write("metrics.json", serde_json::to_vec_pretty(&metrics).unwrap_or_default())?;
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

/// The labels `metrics.json` carries for a run's effective configuration (the manifest's
/// `config`): what its results are made of where that is not the paper's method.
///
/// - `perception_objects`: every source but `precomputed` reads REVERIE's ground-truth
///   objects ([`ORACLE_NOTE`]).
/// - `verifier_evidence`: the verifier judged text, not the image of the chosen view (every
///   perception source but `vlm`) ([`TEXT_VERIFIER_NOTE`]).
/// - `planner_source`: the oracle planner wrote the guidance
///   ([`crate::agents::flexvln::planner::oracle::ORACLE_PLANNER_NOTE`]).
pub fn labels(config: &serde_json::Value) -> Vec<(&'static str, &'static str)> {
    let mut out = Vec::new();
    if config["perception"]["source"] != "precomputed" {
        out.push(("perception_objects", ORACLE_NOTE));
    }
    let verifies = config["verifier"]["enabled"] != false
        && config["planner"]["source"] != "oracle"
        && config["run"]["mode"] != "follower";
    if verifies && config["perception"]["source"] != "vlm" {
        out.push(("verifier_evidence", TEXT_VERIFIER_NOTE));
    }
    if config_uses_scenes(config) {
        out.push(("perception_scenes", SCENES_NOTE));
    }
    if config["planner"]["source"] == "oracle" {
        out.push((
            "planner_source",
            crate::agents::flexvln::planner::oracle::ORACLE_PLANNER_NOTE,
        ));
    }
    out
}

/// What `metrics.json` says when the verifier saw text instead of an image.
pub const TEXT_VERIFIER_NOTE: &str = "the verifier judged the text of the chosen view's ground-truth objects, not its image (the paper's Qwen2-VL sees the image; perception.source = \"vlm\" gives it)";

/// What `metrics.json` says when the prompts' scene descriptions came from the house regions.
pub const SCENES_NOTE: &str =
    "scene descriptions from CVDN's house regions and REVERIE's object annotations (ground truth, not an MLLM's description)";

/// Whether a run's effective config (the manifest's `config`) put the house regions' scenes
/// into its prompts (see [`crate::run::config::ExperimentConfig::uses_scenes`]). A manifest
/// from before scenes existed has no `perception.scenes`: its prompts had none.
pub fn config_uses_scenes(config: &serde_json::Value) -> bool {
    // The agent key is left out for FlexVLN, the default.
    config["perception"]["scenes"] == "regions"
        && config["run"]["mode"] != "follower"
        && config.get("agent").is_none_or(|a| a == "flexvln")
}

/// What `metrics.json` says when perception used ground-truth annotations.
pub const ORACLE_NOTE: &str =
    "REVERIE ground-truth object annotations (an oracle detector, stronger than the paper's Faster R-CNN)";

pub(crate) fn now_unix_s() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs())
        .unwrap_or(0)
}
