//! A local LLM engine that flexvln runs itself: llama.cpp's `llama-server`.
//!
//! A model with `provider = "llama-server"` and `spawn = true` gets a [`LocalEngine`]:
//!
//! - **start**: the binary is found (`engine.binary`, else `$FLEXVLN_LLAMA_SERVER`, else
//!   `<models root>/llama/llama-server` as `scripts/setup_llm.sh` installs it, else
//!   `llama-server` on `PATH`), a free loopback port is taken, and the process is started with
//!   the model file, `--parallel`, `--ctx-size` and `--threads`; [`LocalEngine::start`]
//!   returns once `GET /health` answers 200 (llama-server answers 503 while it loads).
//! - **supervision**: one thread per engine owns the child process and polls it. When it
//!   exits without being asked to (a crash, an OOM kill, a `kill -9`), the thread starts a
//!   new one on a fresh port and bumps the engine's *generation*. The gateway's retry path
//!   (see [`super::gateway`]) waits for the new generation before it retries a call that
//!   failed on the old one, so calls in flight during a crash are retried to success. More
//!   than `engine.max_restarts` crashes within a minute mark the engine failed: every call
//!   then fails with a fatal error naming the engine's log file.
//! - **stop**: dropping the engine (or [`LocalEngine::stop`]) sends SIGTERM to the engine's
//!   process group, then SIGKILL after two seconds. The child is started in its own process
//!   group with `PR_SET_PDEATHSIG = SIGKILL`, tied to the supervising thread, so even a
//!   flexvln killed with SIGKILL leaves no engine behind.
//!
//! - **identity**: what the engine's replies depend on besides the request is its model file
//!   and its binary, so [`EngineIdentity`] names both by SHA-256. The run manifest records it
//!   (a resume with another build or another file is refused), the response cache keys on it
//!   (one build's reply is never served as another's: the same source compiled for other CPU
//!   instructions rounds differently, and greedy decoding can then choose other tokens), and
//!   a restart after a crash checks it (a binary replaced while the run goes fails the engine
//!   instead of mixing two builds in one run).
//!
//! The engine's stdout and stderr are appended to a log file (`engine-<key>.log` in the run
//! directory for `flexvln eval`); its last lines are quoted in start-up errors.
//!
//! Why these defaults, on a small CPU machine: `--parallel 2` lets two calls share each
//! forward pass (llama.cpp batches the slots' tokens): four calls took 34 s instead of 40 s
//! with one slot on 2 busy cores; `--ctx-size 8192` gives each slot 4,096 tokens, more than
//! the largest planner prompt plus its reply; `--threads` is one fewer than the CPUs (see
//! [`default_threads`]); prompt caching (`cache_prompt: true` in every request, and the
//! server's host-memory prompt cache) keeps the shared system prompt of each role, so a call
//! pays mostly for its new tokens.

use serde::{Deserialize, Serialize};
use std::io::{Read, Write};
use std::net::{SocketAddr, TcpListener, TcpStream};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};

use super::config::{LlmConfig, ModelConfig};

/// `[llm.models.<key>.engine]`: how a spawned `llama-server` is run.
#[derive(Debug, Clone, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct EngineConfig {
    /// The `llama-server` binary (default: see the module docs).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub binary: Option<PathBuf>,
    /// Server slots: calls decoded together. Keep the model's `max_in_flight` equal.
    #[serde(default = "d_parallel")]
    pub parallel: u32,
    /// KV-cache size in tokens, shared by the slots.
    #[serde(default = "d_ctx")]
    pub ctx_size: u32,
    /// CPU threads (default: one fewer than the CPUs available, see [`default_threads`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub threads: Option<u32>,
    /// More command-line arguments, passed as they are.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub args: Vec<String>,
    /// How long a start may take before it is an error.
    #[serde(default = "d_startup")]
    pub startup_timeout_s: f64,
    /// Crashes within a minute after which the engine is given up.
    #[serde(default = "d_restarts")]
    pub max_restarts: u32,
}

fn d_parallel() -> u32 {
    2
}
fn d_ctx() -> u32 {
    8192
}
fn d_startup() -> f64 {
    120.0
}
fn d_restarts() -> u32 {
    5
}

impl Default for EngineConfig {
    fn default() -> Self {
        EngineConfig {
            binary: None,
            parallel: d_parallel(),
            ctx_size: d_ctx(),
            threads: None,
            args: Vec::new(),
            startup_timeout_s: d_startup(),
            max_restarts: d_restarts(),
        }
    }
}

impl EngineConfig {
    /// Check the values; `prefix` is the dotted path of this table. The error is the field
    /// and what was expected.
    pub fn validate(&self, prefix: &str) -> Result<(), (String, String)> {
        let bad = |f: &str, e: &str| Err((format!("{prefix}.{f}"), e.to_string()));
        if self.parallel == 0 {
            return bad("parallel", "at least 1 server slot");
        }
        if self.ctx_size < 512 {
            return bad("ctx_size", "at least 512 tokens");
        }
        if self.threads == Some(0) {
            return bad("threads", "at least 1 thread (omit it for all CPUs)");
        }
        if !(self.startup_timeout_s > 0.0 && self.startup_timeout_s.is_finite()) {
            return bad("startup_timeout_s", "a positive number of seconds");
        }
        Ok(())
    }
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum EngineError {
    #[error("model `{key}`: {what} not found (looked at {looked}); run `bash scripts/setup_llm.sh`{hint}")]
    NotFound {
        key: String,
        what: String,
        looked: String,
        hint: String,
    },
    #[error("model `{key}`: cannot start {binary}: {message}")]
    Spawn {
        key: String,
        binary: String,
        message: String,
    },
    #[error("model `{key}`: cannot read {what} {path} to identify the engine: {message}")]
    Identity {
        key: String,
        what: String,
        path: String,
        message: String,
    },
    #[error("model `{key}`: the local engine did not start: {message} (log: {log}){tail}")]
    Startup {
        key: String,
        message: String,
        log: String,
        tail: String,
    },
}

/// Where a supervised engine stands.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum EnginePhase {
    /// Started, not healthy yet (at first, or after a crash).
    Starting,
    Ready,
    /// Given up: the message says why.
    Failed(String),
    Stopped,
}

/// A snapshot of the engine: its phase, address and process.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct EngineStatus {
    pub phase: EnginePhase,
    pub port: u16,
    pub pid: Option<u32>,
    /// Starts so far, the first included: a call that failed on generation `g` is retried
    /// once the generation is past `g` (or the same process answers `/health` again).
    pub generation: u64,
    pub restarts: u32,
}

struct Shared {
    status: Mutex<EngineStatus>,
    changed: Condvar,
    stop: AtomicBool,
}

impl Shared {
    fn status(&self) -> std::sync::MutexGuard<'_, EngineStatus> {
        self.status.lock().unwrap_or_else(|p| p.into_inner())
    }
    fn set(&self, f: impl FnOnce(&mut EngineStatus)) {
        f(&mut self.status());
        self.changed.notify_all();
    }
}

/// What the supervisor needs to (re)start the process.
#[derive(Debug, Clone)]
struct Spec {
    key: String,
    binary: PathBuf,
    model: PathBuf,
    /// What the first start ran; a restart must run the same.
    identity: EngineIdentity,
    args: Vec<String>,
    log: PathBuf,
    startup_timeout: Duration,
    max_restarts: u32,
}

/// A supervised `llama-server` process. Dropping it stops the process.
pub struct LocalEngine {
    key: String,
    log: PathBuf,
    identity: EngineIdentity,
    shared: Arc<Shared>,
    supervisor: Mutex<Option<std::thread::JoinHandle<()>>>,
}

impl std::fmt::Debug for LocalEngine {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("LocalEngine")
            .field("key", &self.key)
            .field("status", &self.status())
            .finish()
    }
}

/// The binary to run: configured, else `$FLEXVLN_LLAMA_SERVER`, else the models root's,
/// else `llama-server` on `PATH`.
pub fn find_binary(key: &str, cfg: &EngineConfig) -> Result<PathBuf, EngineError> {
    let mut looked = Vec::new();
    let mut candidates: Vec<PathBuf> = Vec::new();
    if let Some(b) = &cfg.binary {
        candidates.push(b.clone());
    } else {
        if let Some(b) = std::env::var_os("FLEXVLN_LLAMA_SERVER").filter(|b| !b.is_empty()) {
            candidates.push(PathBuf::from(b));
        }
        candidates.push(
            crate::models::embedding::models_root()
                .join("llama")
                .join("llama-server"),
        );
        if let Some(path) = std::env::var_os("PATH") {
            candidates.extend(std::env::split_paths(&path).map(|d| d.join("llama-server")));
        }
    }
    for c in candidates {
        if c.is_file() {
            return Ok(c);
        }
        looked.push(c.display().to_string());
    }
    let shown = if looked.len() > 3 {
        format!("{}, and llama-server on PATH", looked[..2].join(", "))
    } else {
        looked.join(", ")
    };
    Err(EngineError::NotFound {
        key: key.to_string(),
        what: "the llama-server binary".into(),
        looked: shown,
        hint: format!(" (or set llm.models.{key}.engine.binary or $FLEXVLN_LLAMA_SERVER)"),
    })
}

/// The model file: absolute as given, relative under the models root.
pub fn resolve_model_path(p: &Path) -> PathBuf {
    if p.is_absolute() {
        p.to_path_buf()
    } else {
        crate::models::embedding::models_root().join(p)
    }
}

/// The content of what a spawned engine runs: its binary and its model file (see the module
/// docs for why replies depend on both).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct EngineIdentity {
    /// SHA-256 of the `llama-server` binary.
    pub engine_sha256: String,
    /// SHA-256 of the model file.
    pub model_sha256: String,
}

impl EngineIdentity {
    /// The identity of model `key`'s engine as it would start now: the binary
    /// [`find_binary`] finds and the model file, hashed (about 0.3 s per 100 MB).
    pub fn of(key: &str, cfg: &ModelConfig) -> Result<EngineIdentity, EngineError> {
        let binary = find_binary(key, &cfg.engine)?;
        let model = resolve_model_path(cfg.model_path.as_deref().unwrap_or(Path::new("")));
        Self::of_files(key, &binary, &model)
    }

    fn of_files(key: &str, binary: &Path, model: &Path) -> Result<EngineIdentity, EngineError> {
        let hash = |what: &str, p: &Path| {
            crate::files::sha256_of(p)
                .map(|(_, sum)| sum)
                .map_err(|e| EngineError::Identity {
                    key: key.into(),
                    what: what.into(),
                    path: p.display().to_string(),
                    message: e.to_string(),
                })
        };
        Ok(EngineIdentity {
            engine_sha256: hash("the llama-server binary", binary)?,
            model_sha256: hash("the model file", model)?,
        })
    }

    /// What the response cache keys on instead of the bare model name.
    pub fn cache_model(&self, model: &str) -> String {
        format!(
            "{model}#model-sha256:{}#engine-sha256:{}",
            self.model_sha256, self.engine_sha256
        )
    }
}

/// One thread fewer than the CPUs available (at least one). The engine's threads wait for
/// each other at every layer, so a thread descheduled by other work on the machine stalls all
/// of them: on 2 busy cores, 2 threads decoded SmolLM2 at 0.5–10 tokens/s where 1 thread did
/// 13–18. The spare CPU also serves flexvln itself (followers, embeddings, the gateway).
pub fn default_threads() -> usize {
    std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(2)
        .saturating_sub(1)
        .max(1)
}

/// A port nobody listens on now (the engine binds it a moment later).
fn free_port() -> std::io::Result<u16> {
    Ok(TcpListener::bind("127.0.0.1:0")?.local_addr()?.port())
}

/// `GET /health` answered 200.
fn healthy(port: u16) -> bool {
    let addr = SocketAddr::from(([127, 0, 0, 1], port));
    let Ok(mut s) = TcpStream::connect_timeout(&addr, Duration::from_millis(500)) else {
        return false;
    };
    let _ = s.set_read_timeout(Some(Duration::from_secs(2)));
    if s.write_all(b"GET /health HTTP/1.1\r\nHost: 127.0.0.1\r\nConnection: close\r\n\r\n")
        .is_err()
    {
        return false;
    }
    let mut head = [0u8; 16];
    let mut n = 0;
    while n < head.len() {
        match s.read(&mut head[n..]) {
            Ok(0) | Err(_) => break,
            Ok(k) => n += k,
        }
    }
    head[..n].starts_with(b"HTTP/1.1 200") || head[..n].starts_with(b"HTTP/1.0 200")
}

/// The last `n` lines of the log, for error messages.
fn log_tail(log: &Path, n: usize) -> String {
    let text = std::fs::read(log)
        .map(|b| String::from_utf8_lossy(&b).into_owned())
        .unwrap_or_default();
    let lines: Vec<&str> = text.lines().filter(|l| !l.trim().is_empty()).collect();
    lines[lines.len().saturating_sub(n)..].join("\n")
}

impl LocalEngine {
    /// Start the engine of model `key` and wait until it is healthy. The log goes to
    /// `<log_dir>/engine-<key>.log`.
    pub fn start(key: &str, cfg: &ModelConfig, log_dir: &Path) -> Result<LocalEngine, EngineError> {
        let binary = find_binary(key, &cfg.engine)?;
        let model_path = resolve_model_path(cfg.model_path.as_deref().unwrap_or(Path::new("")));
        if !model_path.is_file() {
            return Err(EngineError::NotFound {
                key: key.into(),
                what: "the model file".into(),
                looked: model_path.display().to_string(),
                hint: format!(
                    " (or fix llm.models.{key}.model_path; relative paths are under $FLEXVLN_MODELS, default models/)"
                ),
            });
        }
        let identity = EngineIdentity::of_files(key, &binary, &model_path)?;
        let threads = cfg.engine.threads.map(|t| t as usize).unwrap_or_else(default_threads);
        let mut args: Vec<String> = vec![
            "--model".into(),
            model_path.display().to_string(),
            "--alias".into(),
            cfg.model.clone(),
            "--host".into(),
            "127.0.0.1".into(),
            "--ctx-size".into(),
            cfg.engine.ctx_size.to_string(),
            "--parallel".into(),
            cfg.engine.parallel.to_string(),
            "--threads".into(),
            threads.to_string(),
            "--no-webui".into(),
        ];
        args.extend(cfg.engine.args.iter().cloned());
        std::fs::create_dir_all(log_dir).map_err(|e| EngineError::Spawn {
            key: key.into(),
            binary: binary.display().to_string(),
            message: format!("{}: {e}", log_dir.display()),
        })?;
        let spec = Spec {
            key: key.to_string(),
            binary,
            model: model_path,
            identity: identity.clone(),
            args,
            log: log_dir.join(format!("engine-{key}.log")),
            startup_timeout: Duration::from_secs_f64(cfg.engine.startup_timeout_s),
            max_restarts: cfg.engine.max_restarts,
        };
        let shared = Arc::new(Shared {
            status: Mutex::new(EngineStatus {
                phase: EnginePhase::Starting,
                port: 0,
                pid: None,
                generation: 0,
                restarts: 0,
            }),
            changed: Condvar::new(),
            stop: AtomicBool::new(false),
        });
        let (first_tx, first_rx) = std::sync::mpsc::channel();
        let thread_shared = shared.clone();
        let thread_spec = spec.clone();
        let handle = std::thread::Builder::new()
            .name(format!("engine-{key}"))
            .spawn(move || supervise(thread_spec, thread_shared, first_tx))
            .map_err(|e| EngineError::Spawn {
                key: key.into(),
                binary: spec.binary.display().to_string(),
                message: e.to_string(),
            })?;
        let engine = LocalEngine {
            key: key.to_string(),
            log: spec.log.clone(),
            identity,
            shared,
            supervisor: Mutex::new(Some(handle)),
        };
        match first_rx.recv() {
            Ok(Ok(())) => {
                tracing::info!(model = key, port = engine.status().port, log = %engine.log.display(), "local engine ready");
                Ok(engine)
            }
            Ok(Err(e)) => Err(e),
            Err(_) => Err(EngineError::Startup {
                key: key.into(),
                message: "the supervisor thread ended".into(),
                log: spec.log.display().to_string(),
                tail: String::new(),
            }),
        }
    }

    pub fn key(&self) -> &str {
        &self.key
    }

    pub fn log_path(&self) -> &Path {
        &self.log
    }

    /// The binary and model file this engine runs, by content.
    pub fn identity(&self) -> &EngineIdentity {
        &self.identity
    }

    pub fn status(&self) -> EngineStatus {
        self.shared.status().clone()
    }

    /// The OpenAI-compatible base URL of the current process (`http://127.0.0.1:PORT/v1`).
    pub fn base_url(&self) -> String {
        format!("http://127.0.0.1:{}/v1", self.status().port)
    }

    /// The engine's process id while one runs.
    pub fn pid(&self) -> Option<u32> {
        self.status().pid
    }

    /// Crashes the supervisor has recovered from.
    pub fn restarts(&self) -> u32 {
        self.status().restarts
    }

    /// Wait (blocking) until the engine is ready at a generation past `generation`, or
    /// failed, or `timeout` passes. For tests and tools; the gateway polls asynchronously.
    pub fn wait_generation(&self, generation: u64, timeout: Duration) -> EngineStatus {
        let deadline = Instant::now() + timeout;
        let mut st = self.shared.status();
        loop {
            let done = (st.phase == EnginePhase::Ready && st.generation > generation)
                || matches!(st.phase, EnginePhase::Failed(_) | EnginePhase::Stopped);
            let now = Instant::now();
            if done || now >= deadline {
                return st.clone();
            }
            st = self
                .shared
                .changed
                .wait_timeout(st, deadline - now)
                .unwrap_or_else(|p| p.into_inner())
                .0;
        }
    }

    /// After a call failed on `generation`: wait until a new process is ready, or the same
    /// one is healthy again (the failure was not a crash). `Err` when the engine is failed
    /// or stopped, or nothing is ready within its start-up timeout.
    pub async fn recover(&self, generation: u64, timeout: Duration) -> Result<(), String> {
        let deadline = Instant::now() + timeout;
        loop {
            let st = self.status();
            match &st.phase {
                EnginePhase::Failed(m) => return Err(m.clone()),
                EnginePhase::Stopped => return Err(format!("the local engine of `{}` was stopped", self.key)),
                EnginePhase::Ready if st.generation > generation => return Ok(()),
                EnginePhase::Ready => {
                    let port = st.port;
                    if tokio::task::spawn_blocking(move || healthy(port))
                        .await
                        .unwrap_or(false)
                    {
                        return Ok(());
                    }
                }
                EnginePhase::Starting => {}
            }
            if Instant::now() >= deadline {
                return Err(format!(
                    "the local engine of `{}` is not ready after {:.0} s (log: {})",
                    self.key,
                    timeout.as_secs_f64(),
                    self.log.display()
                ));
            }
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    }

    /// Stop the process and the supervisor (also done on drop).
    pub fn stop(&self) {
        self.shared.stop.store(true, Ordering::SeqCst);
        self.shared.changed.notify_all();
        let handle = self.supervisor.lock().unwrap_or_else(|p| p.into_inner()).take();
        if let Some(h) = handle {
            let _ = h.join();
        }
    }
}

impl Drop for LocalEngine {
    fn drop(&mut self) {
        self.stop();
    }
}

fn spawn_child(spec: &Spec, port: u16) -> std::io::Result<Child> {
    use std::os::unix::process::CommandExt;
    let log = std::fs::OpenOptions::new().create(true).append(true).open(&spec.log)?;
    let mut cmd = Command::new(&spec.binary);
    cmd.args(&spec.args)
        .arg("--port")
        .arg(port.to_string())
        .stdin(Stdio::null())
        .stdout(log.try_clone()?)
        .stderr(log)
        .process_group(0);
    let parent = std::process::id();
    // SAFETY: only async-signal-safe calls (prctl, getppid, _exit) between fork and exec.
    unsafe {
        cmd.pre_exec(move || {
            // Die with the supervising thread (and so with flexvln, even on SIGKILL).
            if libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGKILL as libc::c_ulong, 0, 0, 0) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            // The parent may have died before prctl took effect.
            if libc::getppid() as u32 != parent {
                libc::_exit(1);
            }
            Ok(())
        });
    }
    cmd.spawn()
}

/// SIGTERM to the child's process group, SIGKILL after `grace`; reaps it.
fn terminate(child: &mut Child, grace: Duration) {
    let pgid = child.id() as libc::pid_t;
    // SAFETY: plain kill(2) on the group this child leads.
    unsafe {
        libc::kill(-pgid, libc::SIGTERM);
    }
    let deadline = Instant::now() + grace;
    while Instant::now() < deadline {
        if let Ok(Some(_)) = child.try_wait() {
            return;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    // SAFETY: as above.
    unsafe {
        libc::kill(-pgid, libc::SIGKILL);
    }
    let _ = child.wait();
}

enum Started {
    Healthy,
    Exited(String),
    TimedOut,
    Stopping,
}

fn wait_healthy(spec: &Spec, shared: &Shared, child: &mut Child, port: u16) -> Started {
    let deadline = Instant::now() + spec.startup_timeout;
    loop {
        if shared.stop.load(Ordering::SeqCst) {
            return Started::Stopping;
        }
        if let Ok(Some(status)) = child.try_wait() {
            return Started::Exited(status.to_string());
        }
        if healthy(port) {
            return Started::Healthy;
        }
        if Instant::now() >= deadline {
            return Started::TimedOut;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// The supervisor thread: start, watch, restart, stop.
fn supervise(spec: Spec, shared: Arc<Shared>, first: std::sync::mpsc::Sender<Result<(), EngineError>>) {
    let mut first = Some(first);
    let mut crashes: std::collections::VecDeque<Instant> = std::collections::VecDeque::new();
    let startup_error = |message: String| EngineError::Startup {
        key: spec.key.clone(),
        message,
        log: spec.log.display().to_string(),
        tail: {
            let t = log_tail(&spec.log, 8);
            if t.is_empty() {
                String::new()
            } else {
                format!("; last lines:\n{t}")
            }
        },
    };
    let give_up = |shared: &Shared, message: String| {
        tracing::error!(model = %spec.key, "{message}");
        shared.set(|s| {
            s.phase = EnginePhase::Failed(message);
            s.pid = None;
        });
    };
    'run: loop {
        if shared.stop.load(Ordering::SeqCst) {
            break;
        }
        let port = match free_port() {
            Ok(p) => p,
            Err(e) => {
                let m = format!("no free loopback port: {e}");
                if let Some(tx) = first.take() {
                    let _ = tx.send(Err(startup_error(m.clone())));
                }
                give_up(&shared, m);
                return;
            }
        };
        // A restart runs the files the first start hashed, or none: a binary rebuilt or a
        // model replaced while the run goes would mix two engines' replies in one run.
        if first.is_none() {
            match EngineIdentity::of_files(&spec.key, &spec.binary, &spec.model) {
                Ok(now) if now == spec.identity => {}
                Ok(now) => {
                    let changed: Vec<&str> = [
                        (now.engine_sha256 != spec.identity.engine_sha256).then_some("the llama-server binary"),
                        (now.model_sha256 != spec.identity.model_sha256).then_some("the model file"),
                    ]
                    .into_iter()
                    .flatten()
                    .collect();
                    give_up(
                        &shared,
                        format!(
                            "the local engine of `{}` exited and {} changed since it started ({}, {}); not restarted, so that one run never mixes two engines (log: {})",
                            spec.key,
                            changed.join(" and "),
                            spec.binary.display(),
                            spec.model.display(),
                            spec.log.display()
                        ),
                    );
                    return;
                }
                Err(e) => {
                    give_up(&shared, format!("{e}; not restarted (log: {})", spec.log.display()));
                    return;
                }
            }
        }
        let mut child = match spawn_child(&spec, port) {
            Ok(c) => c,
            Err(e) => {
                let err = EngineError::Spawn {
                    key: spec.key.clone(),
                    binary: spec.binary.display().to_string(),
                    message: e.to_string(),
                };
                give_up(&shared, err.to_string());
                if let Some(tx) = first.take() {
                    let _ = tx.send(Err(err));
                }
                return;
            }
        };
        let pid = child.id();
        shared.set(|s| {
            s.phase = EnginePhase::Starting;
            s.port = port;
            s.pid = Some(pid);
        });
        let outcome = wait_healthy(&spec, &shared, &mut child, port);
        let failure = match outcome {
            Started::Healthy => None,
            Started::Stopping => {
                terminate(&mut child, Duration::from_secs(2));
                break 'run;
            }
            Started::TimedOut => {
                terminate(&mut child, Duration::from_secs(2));
                Some(format!(
                    "not healthy within {:.0} s",
                    spec.startup_timeout.as_secs_f64()
                ))
            }
            Started::Exited(status) => Some(format!("exited during start-up ({status})")),
        };
        if let Some(why) = failure {
            // A first start that fails is the caller's error; a restart that fails counts
            // as one more crash.
            if let Some(tx) = first.take() {
                let err = startup_error(why.clone());
                give_up(&shared, err.to_string());
                let _ = tx.send(Err(err));
                return;
            }
            crashes.push_back(Instant::now());
        } else {
            shared.set(|s| {
                s.phase = EnginePhase::Ready;
                s.generation += 1;
            });
            if let Some(tx) = first.take() {
                let _ = tx.send(Ok(()));
            }
            // Watch the process until it exits or we are told to stop.
            let status = loop {
                if shared.stop.load(Ordering::SeqCst) {
                    terminate(&mut child, Duration::from_secs(2));
                    break 'run;
                }
                match child.try_wait() {
                    Ok(Some(status)) => break status.to_string(),
                    Ok(None) => {}
                    Err(e) => break format!("cannot wait for it: {e}"),
                }
                std::thread::sleep(Duration::from_millis(25));
            };
            tracing::warn!(model = %spec.key, pid, %status, log = %spec.log.display(), "local engine exited; restarting it");
            crashes.push_back(Instant::now());
        }
        while crashes.front().is_some_and(|t| t.elapsed() > Duration::from_secs(60)) {
            crashes.pop_front();
        }
        if crashes.len() as u32 > spec.max_restarts {
            give_up(
                &shared,
                format!(
                    "the local engine of `{}` crashed {} times within a minute; given up (log: {})",
                    spec.key,
                    crashes.len(),
                    spec.log.display()
                ),
            );
            return;
        }
        shared.set(|s| {
            s.phase = EnginePhase::Starting;
            s.pid = None;
            s.restarts += 1;
        });
        // A short pause, longer after each crash in the window.
        std::thread::sleep(Duration::from_millis(100 * crashes.len() as u64));
    }
    shared.set(|s| {
        s.phase = EnginePhase::Stopped;
        s.pid = None;
    });
}

/// The engines of a run, one per model with `spawn = true`, by model key. Cheap to clone.
#[derive(Debug, Clone, Default)]
pub struct Engines(std::collections::BTreeMap<String, Arc<LocalEngine>>);

impl Engines {
    /// Start every engine the config asks for (none: an empty set), logs in `log_dir`.
    pub fn start(llm: &LlmConfig, log_dir: &Path) -> Result<Engines, EngineError> {
        let mut map = std::collections::BTreeMap::new();
        for (key, m) in llm.models.iter().filter(|(_, m)| m.spawn) {
            map.insert(key.clone(), Arc::new(LocalEngine::start(key, m, log_dir)?));
        }
        Ok(Engines(map))
    }

    /// A set holding these engines (tests, tools).
    pub fn from_engines(engines: impl IntoIterator<Item = Arc<LocalEngine>>) -> Engines {
        Engines(engines.into_iter().map(|e| (e.key().to_string(), e)).collect())
    }

    pub fn get(&self, key: &str) -> Option<&Arc<LocalEngine>> {
        self.0.get(key)
    }

    pub fn is_empty(&self) -> bool {
        self.0.is_empty()
    }

    /// Stop every engine now, whoever else still holds it (a gateway on another thread).
    pub fn stop(&self) {
        for e in self.0.values() {
            e.stop();
        }
    }

    /// Restarts of all engines together.
    pub fn restarts(&self) -> u32 {
        self.0.values().map(|e| e.restarts()).sum()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_engines_identity_is_its_files_content_and_the_cache_model_changes_with_either() {
        let dir = tempfile::tempdir().unwrap();
        let (bin, model) = (dir.path().join("llama-server"), dir.path().join("m.gguf"));
        std::fs::write(&bin, b"binary v1").unwrap();
        std::fs::write(&model, vec![7u8; 3 << 20]).unwrap();
        let a = EngineIdentity::of_files("m", &bin, &model).unwrap();
        use sha2::{Digest, Sha256};
        assert_eq!(a.engine_sha256, hex::encode(Sha256::digest(b"binary v1")));
        assert_eq!(a.model_sha256, hex::encode(Sha256::digest(vec![7u8; 3 << 20])));
        // A moved copy is the same engine; a rebuilt binary or another model file is not.
        let moved = dir.path().join("elsewhere");
        std::fs::copy(&bin, &moved).unwrap();
        assert_eq!(EngineIdentity::of_files("m", &moved, &model).unwrap(), a);
        std::fs::write(&bin, b"binary v2").unwrap();
        let b = EngineIdentity::of_files("m", &bin, &model).unwrap();
        assert_ne!(b.cache_model("SmolLM2"), a.cache_model("SmolLM2"));
        std::fs::write(&model, vec![8u8; 3 << 20]).unwrap();
        let c = EngineIdentity::of_files("m", &bin, &model).unwrap();
        assert_ne!(c.cache_model("SmolLM2"), b.cache_model("SmolLM2"));
        assert!(a.cache_model("SmolLM2").starts_with("SmolLM2#"));
    }

    #[test]
    fn an_unreadable_model_file_is_an_error_naming_it() {
        let dir = tempfile::tempdir().unwrap();
        let bin = dir.path().join("llama-server");
        std::fs::write(&bin, b"x").unwrap();
        let missing = dir.path().join("absent.gguf");
        let e = EngineIdentity::of_files("smol", &bin, &missing).unwrap_err();
        let text = e.to_string();
        assert!(
            text.contains("model `smol`") && text.contains("the model file") && text.contains("absent.gguf"),
            "{text}"
        );
    }
}
