//! How an experiment names a follower: `builtin:<name>`, `onnx:<path>` or `http:<url>`.

use serde::{Deserialize, Serialize};
use std::fmt;
use std::path::PathBuf;

/// Trained models shipped in `models/followers/`.
pub const TRAINED: [&str; 3] = ["xmodal", "history", "topo"];
/// The keyword heuristics (no model files; for tests and as a floor).
pub const KEYWORD: [&str; 3] = ["keyword-direction", "keyword-objects", "keyword-map"];

#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(try_from = "String", into = "String")]
pub enum FollowerSpec {
    /// A trained model of `models/followers/` or a keyword preset.
    Builtin(String),
    /// A model directory (or its `model.onnx`) in the same format as the built-in ones;
    /// relative paths are relative to the experiment file.
    Onnx(PathBuf),
    /// A server speaking the protocol of [`super::http`].
    Http(String),
}

impl FollowerSpec {
    /// The three trained models: the default ensemble.
    pub fn default_ensemble() -> Vec<FollowerSpec> {
        TRAINED.iter().map(|n| FollowerSpec::Builtin(n.to_string())).collect()
    }

    /// A short name for logs and records.
    pub fn label(&self) -> String {
        match self {
            FollowerSpec::Builtin(n) => n.clone(),
            FollowerSpec::Onnx(p) => p
                .file_stem()
                .map(|s| s.to_string_lossy().to_string())
                .unwrap_or_else(|| p.display().to_string()),
            FollowerSpec::Http(u) => u.clone(),
        }
    }
}

impl TryFrom<String> for FollowerSpec {
    type Error = String;
    fn try_from(s: String) -> Result<Self, String> {
        let expected = "expected `builtin:<name>` (xmodal, history, topo, keyword-direction, keyword-objects, keyword-map), `onnx:<model dir>` or `http://host:port`";
        if let Some(name) = s.strip_prefix("builtin:") {
            if TRAINED.contains(&name) || KEYWORD.contains(&name) {
                return Ok(FollowerSpec::Builtin(name.to_string()));
            }
            return Err(format!("follower `{s}`: unknown built-in model; {expected}"));
        }
        if let Some(p) = s.strip_prefix("onnx:") {
            if p.is_empty() {
                return Err(format!("follower `{s}`: empty path; {expected}"));
            }
            return Ok(FollowerSpec::Onnx(PathBuf::from(p)));
        }
        let url = s.strip_prefix("http:").map(|rest| {
            if rest.starts_with("//") {
                format!("http:{rest}")
            } else {
                rest.to_string()
            }
        });
        if let Some(u) = url {
            let ok =
                reqwest::Url::parse(&u).is_ok_and(|x| matches!(x.scheme(), "http" | "https") && x.host().is_some());
            if ok {
                return Ok(FollowerSpec::Http(u));
            }
            return Err(format!("follower `{s}`: not an http(s) URL; {expected}"));
        }
        Err(format!("follower `{s}`: {expected}"))
    }
}

impl From<FollowerSpec> for String {
    fn from(s: FollowerSpec) -> String {
        s.to_string()
    }
}

impl fmt::Display for FollowerSpec {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            FollowerSpec::Builtin(n) => write!(f, "builtin:{n}"),
            FollowerSpec::Onnx(p) => write!(f, "onnx:{}", p.display()),
            FollowerSpec::Http(u) => write!(f, "{u}"),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_every_form_and_names_what_is_wrong() {
        assert_eq!(
            FollowerSpec::try_from("builtin:topo".to_string()),
            Ok(FollowerSpec::Builtin("topo".into()))
        );
        assert_eq!(
            FollowerSpec::try_from("onnx:models/x".to_string()),
            Ok(FollowerSpec::Onnx("models/x".into()))
        );
        assert_eq!(
            FollowerSpec::try_from("http://127.0.0.1:9000/f".to_string()),
            Ok(FollowerSpec::Http("http://127.0.0.1:9000/f".into()))
        );
        assert_eq!(
            FollowerSpec::try_from("http:http://gpu:80".to_string()),
            Ok(FollowerSpec::Http("http://gpu:80".into()))
        );
        let e = FollowerSpec::try_from("builtin:bevbert".to_string()).unwrap_err();
        assert!(e.contains("builtin:bevbert") && e.contains("xmodal"), "{e}");
        assert!(FollowerSpec::try_from("gridmm".to_string()).is_err());
        assert!(FollowerSpec::try_from("http://".to_string()).is_err());
        // Round trip through the config form.
        for s in ["builtin:xmodal", "onnx:a/b", "http://h:1/"] {
            let spec = FollowerSpec::try_from(s.to_string()).unwrap();
            assert_eq!(FollowerSpec::try_from(String::from(spec.clone())), Ok(spec));
        }
    }
}
