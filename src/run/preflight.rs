//! Setup checks made before a run directory is claimed and before the first episode starts:
//! mistakes that would make every episode fail are errors now, naming the file and key,
//! instead of a run of failed episodes (or debris that blocks the same `--out`).
//!
//! - every prompt file the experiment's roles read is there;
//! - the `vlm` source's images root is a directory;
//! - the API key variable of every model a role calls is set;
//! - every endpoint a role calls accepts a TCP connection (models with `spawn = true` are
//!   started by the run itself and skipped), and so does every `http://` follower;
//! - every `onnx:` follower directory holds `model.onnx`, `vocab.txt` and `meta.json`.
//!
//! A dry run (`sweep --dry-run`) makes only the checks of files ([`Checks::Files`]): it is
//! meant to work on a machine without the keys or the network of the real run.

use std::collections::BTreeSet;
use std::net::ToSocketAddrs;
use std::path::{Path, PathBuf};
use std::time::Duration;

use super::config::ExperimentConfig;
use crate::agents::flexvln::followers::spec::FollowerSpec;
use crate::agents::flexvln::perception::PerceptionSource;
use crate::llm::config::ConfigError;
use crate::prompts::PromptSet;

/// How long a TCP connection to an endpoint may take before it counts as unreachable.
const CONNECT_TIMEOUT: Duration = Duration::from_secs(5);

fn field(path: &Path, field: impl Into<String>, expected: impl Into<String>) -> ConfigError {
    ConfigError::Field {
        path: path.to_path_buf(),
        field: field.into(),
        expected: expected.into(),
    }
}

/// Which checks to make.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Checks {
    /// Files only: prompts, the images root, `onnx:` followers (a dry run).
    Files,
    /// Files, API key variables and endpoints (before a run).
    Everything,
}

/// The checks of the module docs, for the experiment `config` read from `path`.
pub fn check(config: &ExperimentConfig, path: &Path, prompts: &PromptSet, checks: Checks) -> Result<(), ConfigError> {
    let reverie = config.run.dataset == super::config::DatasetName::Reverie;
    let settings = config.flexvln();
    let llm = &config.llm;
    let structured = |role: &str| {
        llm.model_for_role(role)
            .and_then(|k| llm.models.get(k))
            .is_some_and(|m| m.structured.is_on())
    };
    for name in settings.prompts_needed(reverie, structured) {
        if let Err(e) = prompts.get(&name) {
            return Err(field(
                path,
                "prompts",
                format!("the prompt file this experiment reads: {e}"),
            ));
        }
    }
    if config.perception.source == PerceptionSource::Vlm {
        if let Some(images) = &config.perception.images {
            if !images.is_dir() {
                return Err(field(
                    path,
                    "perception.images",
                    format!(
                        "the MP3D skybox root of the vlm source, a directory ({} is not one)",
                        images.display()
                    ),
                ));
            }
        }
    }
    // The models the roles call.
    let keys: BTreeSet<&str> = config
        .roles_needed()
        .into_iter()
        .filter_map(|r| llm.model_for_role(r))
        .collect();
    let mut probed = BTreeSet::new();
    let everything = checks == Checks::Everything;
    for key in keys.into_iter().filter(|_| everything) {
        let Some(m) = llm.models.get(key) else { continue };
        if let Some(var) = m.resolved_key_env() {
            if std::env::var(&var).map(|v| v.is_empty()).unwrap_or(true) {
                return Err(field(
                    path,
                    format!("llm.models.{key}.api_key_env"),
                    format!("the name of a set environment variable holding the key ({var} is not set)"),
                ));
            }
        }
        if m.spawn {
            continue;
        }
        let url = m.resolved_base_url();
        if probed.insert(url.clone()) {
            reachable(&url).map_err(|why| {
                field(
                    path,
                    format!("llm.models.{key}.base_url"),
                    format!("an endpoint that answers: {why} (is the server running?)"),
                )
            })?;
        }
    }
    {
        let dir = path
            .parent()
            .filter(|d| !d.as_os_str().is_empty())
            .unwrap_or(Path::new("."));
        for (i, f) in config.follower.models.iter().enumerate() {
            match f {
                FollowerSpec::Onnx(p) => {
                    let p: PathBuf = if p.is_relative() { dir.join(p) } else { p.clone() };
                    let model_dir = if p.extension().is_some_and(|e| e == "onnx") {
                        p.parent().map(Path::to_path_buf).unwrap_or_default()
                    } else {
                        p.clone()
                    };
                    let model = if p.extension().is_some_and(|e| e == "onnx") {
                        p.clone()
                    } else {
                        p.join("model.onnx")
                    };
                    for needed in [model, model_dir.join("vocab.txt"), model_dir.join("meta.json")] {
                        if !needed.is_file() {
                            return Err(field(
                                path,
                                format!("follower.models[{i}]"),
                                format!(
                                    "a follower model directory holding model.onnx, vocab.txt and meta.json ({} is missing)",
                                    needed.display()
                                ),
                            ));
                        }
                    }
                }
                FollowerSpec::Http(url) => {
                    if everything && probed.insert(url.clone()) {
                        reachable(url).map_err(|why| {
                            field(
                                path,
                                format!("follower.models[{i}]"),
                                format!("a follower server that answers: {why} (is it running?)"),
                            )
                        })?;
                    }
                }
                FollowerSpec::Builtin(_) => {}
            }
        }
    }
    Ok(())
}

/// Whether `url`'s host accepts a TCP connection (within [`CONNECT_TIMEOUT`]).
pub fn reachable(url: &str) -> Result<(), String> {
    // Only host and port are ever shown: a URL may carry a key (userinfo, query).
    let parsed = reqwest::Url::parse(url).map_err(|e| format!("not a URL ({e})"))?;
    let host = parsed.host_str().ok_or("the URL names no host")?;
    let port = parsed.port_or_known_default().ok_or("the URL names no port")?;
    let addrs: Vec<_> = (host, port)
        .to_socket_addrs()
        .map_err(|e| format!("cannot resolve {host}: {e}"))?
        .collect();
    let mut last = format!("{host}:{port} has no address");
    for a in addrs {
        match std::net::TcpStream::connect_timeout(&a, CONNECT_TIMEOUT) {
            Ok(_) => return Ok(()),
            Err(e) => last = format!("cannot connect to {host}:{port} ({e})"),
        }
    }
    Err(last)
}
