//! The cost and latency ledger: one [`CallRecord`] per gateway call, appended to a JSON-lines
//! file and summarised by role, model, episode and run.
//!
//! Writes go through a dedicated writer thread that appends every pending record and then
//! fsyncs once (group commit), so the gateway's event loop never waits on the disk;
//! [`Ledger::flush`] waits until everything recorded so far is durable. Totals are also kept
//! in memory, so the `max_usd` budget is checked without reading the file.
//!
//! A ledger can count into a parent ([`Ledger::with_parent`]): each run of a sweep has its
//! own file, and the sweep's in-memory ledger sums them all for the sweep's budget and
//! progress.

use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Mutex;

/// One call as the ledger records it. Cache hits cost $0; failed calls carry `error`.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq, Default)]
pub struct CallRecord {
    pub run_id: String,
    /// The request's opaque tag (an episode id, for the per-episode totals).
    pub episode_id: Option<String>,
    pub role: String,
    /// The model key of the config.
    pub model: String,
    /// The provider's model name.
    pub provider_model: String,
    pub prompt_tokens: u64,
    pub completion_tokens: u64,
    pub cached_tokens: u64,
    /// HTTP attempts (0 for a cache hit).
    pub attempts: u32,
    /// 429 answers seen during this call.
    pub rate_limited: u32,
    /// The caller's re-ask count (0 = first ask).
    pub reask: u32,
    pub queue_wait_ms: f64,
    pub latency_ms: f64,
    pub http_status: Option<u16>,
    pub cache_hit: bool,
    pub cost_usd: f64,
    pub error: Option<String>,
    /// Unix time in milliseconds when the call finished.
    pub ts_ms: u64,
}

/// Sums over a set of records.
#[derive(Debug, Clone, Default, Serialize, PartialEq)]
pub struct Totals {
    /// Every call (successful, failed, cache hits).
    pub calls: u64,
    pub cache_hits: u64,
    pub failed: u64,
    pub attempts: u64,
    pub rate_limited: u64,
    pub reasks: u64,
    pub prompt_tokens: u64,
    pub completion_tokens: u64,
    pub cached_tokens: u64,
    pub cost_usd: f64,
    /// Seconds spent in provider calls (cache hits excluded), summed over calls.
    pub inference_s: f64,
    pub queue_wait_s: f64,
}

impl Totals {
    pub fn add(&mut self, r: &CallRecord) {
        self.calls += 1;
        self.cache_hits += u64::from(r.cache_hit);
        self.failed += u64::from(r.error.is_some());
        self.attempts += u64::from(r.attempts);
        self.rate_limited += u64::from(r.rate_limited);
        self.reasks += u64::from(r.reask > 0);
        if !r.cache_hit {
            self.prompt_tokens += r.prompt_tokens;
            self.completion_tokens += r.completion_tokens;
            self.cached_tokens += r.cached_tokens;
            self.inference_s += r.latency_ms / 1000.0;
        }
        self.cost_usd += r.cost_usd;
        self.queue_wait_s += r.queue_wait_ms / 1000.0;
    }

    /// Tokens paid for (prompt + completion of non-cached calls): Table XII's "total tokens".
    pub fn total_tokens(&self) -> u64 {
        self.prompt_tokens + self.completion_tokens
    }
}

/// Summaries of a ledger: the paper's Table XII columns per run, role, model and episode.
#[derive(Debug, Clone, Default, Serialize, PartialEq)]
pub struct LedgerSummary {
    pub total: Totals,
    pub by_role: BTreeMap<String, Totals>,
    pub by_model: BTreeMap<String, Totals>,
    pub by_episode: BTreeMap<String, Totals>,
}

impl LedgerSummary {
    pub fn add(&mut self, r: &CallRecord) {
        self.total.add(r);
        self.by_role.entry(r.role.clone()).or_default().add(r);
        self.by_model.entry(r.model.clone()).or_default().add(r);
        if let Some(e) = &r.episode_id {
            self.by_episode.entry(e.clone()).or_default().add(r);
        }
    }

    pub fn from_records<'a>(records: impl IntoIterator<Item = &'a CallRecord>) -> LedgerSummary {
        let mut s = LedgerSummary::default();
        for r in records {
            s.add(r);
        }
        s
    }

    /// A plain-text table: one row per role and model, then the run total.
    pub fn table(&self) -> String {
        let mut out = format!(
            "{:<22} {:>7} {:>6} {:>6} {:>10} {:>10} {:>11} {:>10}\n",
            "", "calls", "hits", "failed", "tokens", "cost $", "inference s", "queue s"
        );
        let row = |name: &str, t: &Totals| {
            format!(
                "{:<22} {:>7} {:>6} {:>6} {:>10} {:>10.4} {:>11.1} {:>10.1}\n",
                name,
                t.calls,
                t.cache_hits,
                t.failed,
                t.total_tokens(),
                t.cost_usd,
                t.inference_s,
                t.queue_wait_s
            )
        };
        for (k, t) in &self.by_role {
            out.push_str(&row(&format!("role {k}"), t));
        }
        for (k, t) in &self.by_model {
            out.push_str(&row(&format!("model {k}"), t));
        }
        out.push_str(&row("total", &self.total));
        out
    }
}

#[derive(Debug, thiserror::Error)]
pub enum LedgerError {
    #[error("{path}: {message}")]
    Io { path: PathBuf, message: String },
    #[error("{path}: line {line}: not a ledger record: {message}")]
    Record {
        path: PathBuf,
        line: usize,
        message: String,
    },
}

enum Msg {
    Line(String),
    Flush(crossbeam_channel::Sender<()>),
}

/// The append-only ledger of a run.
pub struct Ledger {
    run_id: String,
    path: Option<PathBuf>,
    tx: Option<crossbeam_channel::Sender<Msg>>,
    writer: Mutex<Option<std::thread::JoinHandle<()>>>,
    summary: Mutex<LedgerSummary>,
    write_error: std::sync::Arc<Mutex<Option<String>>>,
    parent: Option<std::sync::Arc<Ledger>>,
}

impl std::fmt::Debug for Ledger {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Ledger")
            .field("run_id", &self.run_id)
            .field("path", &self.path)
            .finish()
    }
}

impl Ledger {
    /// A ledger appending to `path` (created with its directories), or in memory only.
    pub fn open(run_id: impl Into<String>, path: Option<&Path>) -> Result<Ledger, LedgerError> {
        let run_id = run_id.into();
        let write_error = std::sync::Arc::new(Mutex::new(None));
        let (tx, writer) = match path {
            None => (None, None),
            Some(p) => {
                if let Some(dir) = p.parent().filter(|d| !d.as_os_str().is_empty()) {
                    std::fs::create_dir_all(dir).map_err(|e| LedgerError::Io {
                        path: dir.to_path_buf(),
                        message: e.to_string(),
                    })?;
                }
                let file = std::fs::OpenOptions::new()
                    .create(true)
                    .append(true)
                    .open(p)
                    .map_err(|e| LedgerError::Io {
                        path: p.to_path_buf(),
                        message: e.to_string(),
                    })?;
                let (tx, rx) = crossbeam_channel::unbounded::<Msg>();
                let err = write_error.clone();
                let path = p.to_path_buf();
                let h = std::thread::Builder::new()
                    .name("flexvln-ledger".into())
                    .spawn(move || writer_loop(file, rx, path, err))
                    .map_err(|e| LedgerError::Io {
                        path: p.to_path_buf(),
                        message: e.to_string(),
                    })?;
                (Some(tx), Some(h))
            }
        };
        Ok(Ledger {
            run_id,
            path: path.map(Path::to_path_buf),
            tx,
            writer: Mutex::new(writer),
            summary: Mutex::new(LedgerSummary::default()),
            write_error,
            parent: None,
        })
    }

    /// Also count every record (written here, or absorbed) in `parent`'s totals.
    pub fn with_parent(mut self, parent: std::sync::Arc<Ledger>) -> Ledger {
        self.parent = Some(parent);
        self
    }

    pub fn run_id(&self) -> &str {
        &self.run_id
    }

    pub fn path(&self) -> Option<&Path> {
        self.path.as_deref()
    }

    /// Record a call (the run id is filled in).
    pub fn record(&self, mut r: CallRecord) {
        r.run_id.clone_from(&self.run_id);
        if let Some(tx) = &self.tx {
            match serde_json::to_string(&r) {
                Ok(line) => {
                    let _ = tx.send(Msg::Line(line));
                }
                Err(e) => tracing::error!("cannot serialise a ledger record: {e}"),
            }
        }
        self.summary.lock().unwrap_or_else(|p| p.into_inner()).add(&r);
        if let Some(p) = &self.parent {
            p.absorb(std::slice::from_ref(&r));
        }
    }

    /// Count records written by an earlier process (a resumed run) in the totals, without
    /// writing them again.
    pub fn absorb(&self, records: &[CallRecord]) {
        let mut s = self.summary.lock().unwrap_or_else(|p| p.into_inner());
        for r in records {
            s.add(r);
        }
        drop(s);
        if let Some(p) = &self.parent {
            p.absorb(records);
        }
    }

    /// Block until every record so far is written and fsynced; the first write error, if any.
    pub fn flush(&self) -> Result<(), LedgerError> {
        if let Some(tx) = &self.tx {
            let (ack, done) = crossbeam_channel::bounded(1);
            if tx.send(Msg::Flush(ack)).is_ok() {
                let _ = done.recv();
            }
        }
        match self.write_error.lock().unwrap_or_else(|p| p.into_inner()).clone() {
            Some(message) => Err(LedgerError::Io {
                path: self.path.clone().unwrap_or_default(),
                message,
            }),
            None => Ok(()),
        }
    }

    pub fn summary(&self) -> LedgerSummary {
        self.summary.lock().unwrap_or_else(|p| p.into_inner()).clone()
    }

    /// Totals of one episode so far.
    pub fn episode_totals(&self, episode_id: &str) -> Option<Totals> {
        self.summary
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .by_episode
            .get(episode_id)
            .cloned()
    }

    pub fn total_cost(&self) -> f64 {
        self.summary.lock().unwrap_or_else(|p| p.into_inner()).total.cost_usd
    }

    /// Cut a torn last line (a crash mid-write) from a ledger file before appending to it,
    /// and end a complete last line that lacks its newline. Returns whether it changed.
    pub fn repair(path: &Path) -> Result<bool, LedgerError> {
        let io = |e: std::io::Error| LedgerError::Io {
            path: path.to_path_buf(),
            message: e.to_string(),
        };
        let text = match std::fs::read_to_string(path) {
            Ok(t) => t,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(false),
            Err(e) => return Err(io(e)),
        };
        if text.is_empty() || text.ends_with('\n') {
            return Ok(false);
        }
        let last_start = text.rfind('\n').map(|i| i + 1).unwrap_or(0);
        if serde_json::from_str::<CallRecord>(&text[last_start..]).is_ok() {
            let mut f = std::fs::OpenOptions::new().append(true).open(path).map_err(io)?;
            f.write_all(b"\n").map_err(io)?;
        } else {
            tracing::warn!(path = %path.display(), "dropping a torn last ledger line");
            let f = std::fs::OpenOptions::new().write(true).open(path).map_err(io)?;
            f.set_len(last_start as u64).map_err(io)?;
        }
        Ok(true)
    }

    /// Read a ledger file. A torn last line (a crash mid-write) is dropped with a warning;
    /// a bad line elsewhere is an error.
    pub fn read(path: &Path) -> Result<Vec<CallRecord>, LedgerError> {
        let text = std::fs::read_to_string(path).map_err(|e| LedgerError::Io {
            path: path.to_path_buf(),
            message: e.to_string(),
        })?;
        let lines: Vec<&str> = text.lines().collect();
        let mut out = Vec::with_capacity(lines.len());
        for (i, line) in lines.iter().enumerate() {
            if line.trim().is_empty() {
                continue;
            }
            match serde_json::from_str::<CallRecord>(line) {
                Ok(r) => out.push(r),
                Err(e) if i + 1 == lines.len() && !text.ends_with('\n') => {
                    tracing::warn!(path = %path.display(), "dropping a torn last ledger line: {e}");
                }
                Err(e) => {
                    return Err(LedgerError::Record {
                        path: path.to_path_buf(),
                        line: i + 1,
                        message: e.to_string(),
                    })
                }
            }
        }
        Ok(out)
    }
}

impl Drop for Ledger {
    fn drop(&mut self) {
        let _ = self.flush();
        self.tx.take();
        if let Some(h) = self.writer.lock().unwrap_or_else(|p| p.into_inner()).take() {
            let _ = h.join();
        }
    }
}

fn writer_loop(
    mut file: std::fs::File,
    rx: crossbeam_channel::Receiver<Msg>,
    path: PathBuf,
    err: std::sync::Arc<Mutex<Option<String>>>,
) {
    let fail = |e: std::io::Error| {
        tracing::error!(path = %path.display(), "ledger write failed: {e}");
        err.lock()
            .unwrap_or_else(|p| p.into_inner())
            .get_or_insert(e.to_string());
    };
    while let Ok(first) = rx.recv() {
        let mut acks = Vec::new();
        let mut buf = String::new();
        for msg in std::iter::once(first).chain(rx.try_iter()) {
            match msg {
                Msg::Line(l) => {
                    buf.push_str(&l);
                    buf.push('\n');
                }
                Msg::Flush(a) => acks.push(a),
            }
        }
        if !buf.is_empty() {
            if let Err(e) = file.write_all(buf.as_bytes()).and_then(|_| file.sync_data()) {
                fail(e);
            }
        }
        for a in acks {
            let _ = a.send(());
        }
    }
}
