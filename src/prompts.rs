//! Prompt files: loaded from `prompts/` at run time, hashed, and filled in.
//!
//! A [`PromptSet`] holds every `*.txt` under the prompt directory by its relative name
//! without extension (`planner/role`). Each file's SHA-256 goes into the run manifest and the
//! response-cache key, so editing a prompt can never silently reuse old replies.
//! [`PromptSet::render`] fills `{name}` placeholders and fails on a placeholder it has no
//! value for, or a value no placeholder uses.

use sha2::{Digest, Sha256};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum PromptError {
    #[error("{path}: cannot read prompts: {message}")]
    Io { path: PathBuf, message: String },
    #[error("prompt `{name}` is missing (expected {path})")]
    Missing { name: String, path: PathBuf },
    #[error("prompt `{name}`: placeholder `{{{placeholder}}}` has no value (values given: {given})")]
    Unfilled {
        name: String,
        placeholder: String,
        given: String,
    },
    #[error("prompt `{name}`: value `{value}` is not used by any placeholder")]
    Unused { name: String, value: String },
}

/// One prompt file.
#[derive(Debug, Clone, PartialEq)]
pub struct Prompt {
    pub text: String,
    pub sha256: String,
}

#[derive(Debug, Clone, PartialEq)]
pub struct PromptSet {
    dir: PathBuf,
    prompts: BTreeMap<String, Prompt>,
}

impl PromptSet {
    /// Load every `*.txt` below `dir`.
    pub fn load(dir: &Path) -> Result<PromptSet, PromptError> {
        let mut prompts = BTreeMap::new();
        load_dir(dir, dir, &mut prompts)?;
        Ok(PromptSet {
            dir: dir.to_path_buf(),
            prompts,
        })
    }

    /// The prompt directory of this checkout (`$FLEXVLN_PROMPTS`, else `./prompts`, else the
    /// crate's own).
    pub fn default_dir() -> PathBuf {
        if let Some(p) = std::env::var_os("FLEXVLN_PROMPTS") {
            return PathBuf::from(p);
        }
        let local = PathBuf::from("prompts");
        if local.is_dir() {
            return local;
        }
        Path::new(env!("CARGO_MANIFEST_DIR")).join("prompts")
    }

    pub fn get(&self, name: &str) -> Result<&Prompt, PromptError> {
        self.prompts.get(name).ok_or_else(|| PromptError::Missing {
            name: name.to_string(),
            path: self.dir.join(format!("{name}.txt")),
        })
    }

    /// `name → sha256` of every prompt (for the manifest).
    pub fn hashes(&self) -> BTreeMap<String, String> {
        self.prompts
            .iter()
            .map(|(k, p)| (k.clone(), p.sha256.clone()))
            .collect()
    }

    /// `name → sha256` of the prompts `keep` selects (a run's manifest holds those its agent
    /// reads, so adding another agent's prompts changes no run's manifest).
    pub fn hashes_where(&self, keep: impl Fn(&str) -> bool) -> BTreeMap<String, String> {
        self.prompts
            .iter()
            .filter(|(k, _)| keep(k))
            .map(|(k, p)| (k.clone(), p.sha256.clone()))
            .collect()
    }

    /// One hash over the given prompts (their names and contents), for cache keys.
    pub fn hash_of(&self, names: &[&str]) -> Result<String, PromptError> {
        let mut h = Sha256::new();
        for n in names {
            let p = self.get(n)?;
            h.update(n.as_bytes());
            h.update([0]);
            h.update(p.sha256.as_bytes());
        }
        Ok(hex::encode(h.finalize()))
    }

    /// Several prompts joined by blank lines (the planner's six-part system principle).
    pub fn join(&self, names: &[&str]) -> Result<String, PromptError> {
        let parts: Result<Vec<&str>, _> = names.iter().map(|n| self.get(n).map(|p| p.text.trim_end())).collect();
        Ok(parts?.join("\n\n"))
    }

    /// Fill the `{placeholder}`s of prompt `name` with `values`.
    pub fn render(&self, name: &str, values: &[(&str, &str)]) -> Result<String, PromptError> {
        render(name, &self.get(name)?.text, values)
    }
}

/// Fill `{placeholder}`s in `text`; `{{` and `}}` are literal braces.
pub fn render(name: &str, text: &str, values: &[(&str, &str)]) -> Result<String, PromptError> {
    let mut out = String::with_capacity(text.len() + 256);
    let mut used = vec![false; values.len()];
    let mut rest = text;
    while let Some(i) = rest.find(['{', '}']) {
        out.push_str(&rest[..i]);
        let c = rest.as_bytes()[i];
        let after = &rest[i + 1..];
        if after.as_bytes().first() == Some(&c) {
            out.push(c as char);
            rest = &after[1..];
            continue;
        }
        if c == b'}' {
            out.push('}');
            rest = after;
            continue;
        }
        let Some(end) = after.find('}') else {
            out.push('{');
            rest = after;
            continue;
        };
        let key = &after[..end];
        if key.is_empty() || !key.chars().all(|ch| ch.is_ascii_alphanumeric() || ch == '_') {
            out.push('{');
            rest = after;
            continue;
        }
        match values.iter().position(|(k, _)| *k == key) {
            Some(j) => {
                used[j] = true;
                out.push_str(values[j].1);
            }
            None => {
                return Err(PromptError::Unfilled {
                    name: name.to_string(),
                    placeholder: key.to_string(),
                    given: values.iter().map(|(k, _)| *k).collect::<Vec<_>>().join(", "),
                })
            }
        }
        rest = &after[end + 1..];
    }
    out.push_str(rest);
    if let Some(j) = used.iter().position(|u| !u) {
        return Err(PromptError::Unused {
            name: name.to_string(),
            value: values[j].0.to_string(),
        });
    }
    Ok(out)
}

fn load_dir(root: &Path, dir: &Path, out: &mut BTreeMap<String, Prompt>) -> Result<(), PromptError> {
    let io = |p: &Path, e: std::io::Error| PromptError::Io {
        path: p.to_path_buf(),
        message: e.to_string(),
    };
    let mut entries: Vec<_> = std::fs::read_dir(dir)
        .map_err(|e| io(dir, e))?
        .collect::<Result<_, _>>()
        .map_err(|e| io(dir, e))?;
    entries.sort_by_key(|e| e.path());
    for e in entries {
        let p = e.path();
        if p.is_dir() {
            load_dir(root, &p, out)?;
        } else if p.extension().is_some_and(|x| x == "txt") {
            let text = std::fs::read_to_string(&p).map_err(|e| io(&p, e))?;
            let rel = p.strip_prefix(root).unwrap_or(&p).with_extension("");
            let name = rel.to_string_lossy().replace('\\', "/");
            let sha256 = hex::encode(Sha256::digest(text.as_bytes()));
            out.insert(name, Prompt { text, sha256 });
        }
    }
    Ok(())
}
