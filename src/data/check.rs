//! `data check`: verify a data root against the manifest.

use std::fmt;
use std::path::PathBuf;

use serde_json::{json, Value};

use super::fetch::{mismatch_reason, sum_matches};
use super::manifest::{EntryKind, Manifest};
use super::{soon, Group};
use crate::datadir::DataRoot;

/// State of one file.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum FileStatus {
    /// Present with the expected size and SHA-256 (or, for SOON, structurally valid).
    Ok,
    /// Not there.
    Missing,
    /// Present but the size or SHA-256 differs.
    Corrupt { reason: String },
    /// Present but does not parse / has the wrong structure (SOON) or cannot be read.
    Invalid { reason: String },
}

impl FileStatus {
    pub fn label(&self) -> &'static str {
        match self {
            FileStatus::Ok => "ok",
            FileStatus::Missing => "missing",
            FileStatus::Corrupt { .. } => "corrupt",
            FileStatus::Invalid { .. } => "invalid",
        }
    }

    pub fn reason(&self) -> Option<&str> {
        match self {
            FileStatus::Corrupt { reason } | FileStatus::Invalid { reason } => Some(reason),
            _ => None,
        }
    }
}

/// One checked file.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FileCheck {
    /// Path relative to the data root.
    pub path: String,
    pub status: FileStatus,
    /// Whether a missing / corrupt file makes the check fail (false for local-only
    /// files and SOON, which `data fetch` cannot provide).
    pub required: bool,
    /// Extra information ("local only", record counts, where to get SOON).
    pub note: Option<String>,
}

impl FileCheck {
    /// Does this file make the check fail? Missing or corrupt required files, and
    /// any file that is present but invalid.
    pub fn is_failure(&self) -> bool {
        match self.status {
            FileStatus::Ok => false,
            FileStatus::Missing | FileStatus::Corrupt { .. } => self.required,
            FileStatus::Invalid { .. } => true,
        }
    }
}

/// The files of one group.
#[derive(Debug, Clone)]
pub struct GroupCheck {
    pub group: Group,
    pub files: Vec<FileCheck>,
}

/// Outcome of [`check`].
#[derive(Debug, Clone)]
pub struct CheckReport {
    pub root: PathBuf,
    /// How the root was chosen (`--data-dir`, `FLEXVLN_DATA`, ...).
    pub root_source: String,
    pub groups: Vec<GroupCheck>,
    /// Problems not tied to one file (e.g. an unreadable manifest).
    pub errors: Vec<String>,
}

impl CheckReport {
    /// True when nothing required is missing or corrupt and nothing is invalid.
    pub fn is_ok(&self) -> bool {
        self.errors.is_empty() && self.failures().next().is_none()
    }

    /// The failing files.
    pub fn failures(&self) -> impl Iterator<Item = &FileCheck> {
        self.groups
            .iter()
            .flat_map(|g| g.files.iter())
            .filter(|f| f.is_failure())
    }

    /// Look up a file by its relative path.
    pub fn file(&self, path: &str) -> Option<&FileCheck> {
        self.groups.iter().flat_map(|g| g.files.iter()).find(|f| f.path == path)
    }

    /// The report as a JSON object (`flexvln data check --json`).
    pub fn to_json(&self) -> Value {
        let groups: Vec<Value> = self
            .groups
            .iter()
            .map(|g| {
                let ok = g.files.iter().filter(|f| f.status == FileStatus::Ok).count();
                json!({
                    "group": g.group.name(),
                    "ok": !g.files.iter().any(FileCheck::is_failure),
                    "files_ok": ok,
                    "files_total": g.files.len(),
                    "files": g.files.iter().map(|f| json!({
                        "path": f.path,
                        "status": f.status.label(),
                        "required": f.required,
                        "reason": f.status.reason(),
                        "note": f.note,
                    })).collect::<Vec<_>>(),
                })
            })
            .collect();
        json!({
            "root": self.root.display().to_string(),
            "root_source": self.root_source,
            "ok": self.is_ok(),
            "errors": self.errors,
            "groups": groups,
        })
    }
}

impl fmt::Display for CheckReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(f, "data root: {} (from {})", self.root.display(), self.root_source)?;
        for e in &self.errors {
            writeln!(f, "error: {e}")?;
        }
        let width = self
            .groups
            .iter()
            .flat_map(|g| g.files.iter())
            .map(|x| x.path.len())
            .max()
            .unwrap_or(4)
            .max(4);
        for g in &self.groups {
            let ok = g.files.iter().filter(|x| x.status == FileStatus::Ok).count();
            let verdict = if g.files.iter().any(FileCheck::is_failure) {
                "FAILED"
            } else {
                "ok"
            };
            writeln!(
                f,
                "\n{:<14} {ok}/{} files ok  [{verdict}]",
                g.group.name(),
                g.files.len()
            )?;
            // Long groups (connectivity) list only the files that are not ok.
            let terse = g.files.len() > 12;
            let mut hidden = 0;
            for x in &g.files {
                if terse && x.status == FileStatus::Ok && x.note.is_none() {
                    hidden += 1;
                    continue;
                }
                let label = match (&x.status, x.required) {
                    (FileStatus::Missing, false) => "absent",
                    (s, _) => s.label(),
                };
                let mut line = format!("  {:<width$}  {:<8}", x.path, label);
                if let Some(r) = x.status.reason() {
                    line.push_str(&format!("  {r}"));
                }
                if let Some(n) = &x.note {
                    line.push_str(&format!("  ({n})"));
                }
                writeln!(f, "{}", line.trim_end())?;
            }
            if hidden > 0 {
                writeln!(f, "  ... {hidden} more files ok")?;
            }
        }
        let failures = self.failures().count();
        if self.is_ok() {
            writeln!(f, "\nall required files present and verified")
        } else {
            writeln!(
                f,
                "\n{failures} file(s) missing, corrupt or invalid; `flexvln data fetch` downloads the missing ones"
            )
        }
    }
}

/// Check the selected groups (`None`: all) of a data root.
pub fn check(root: &DataRoot, only: Option<&[Group]>) -> CheckReport {
    let mut report = CheckReport {
        root: root.path().to_path_buf(),
        root_source: root.source().to_string(),
        groups: Vec::new(),
        errors: Vec::new(),
    };
    let manifest = match Manifest::builtin() {
        Ok(m) => Some(m),
        Err(e) => {
            report.errors.push(e.to_string());
            None
        }
    };
    for group in Group::ALL {
        if only.is_some_and(|o| !o.contains(&group)) {
            continue;
        }
        let files = if group == Group::Soon {
            check_soon(root)
        } else {
            manifest
                .map(|m| {
                    m.select(Some(std::slice::from_ref(&group)))
                        .map(|e| {
                            let required = e.kind != EntryKind::LocalOnly;
                            let note = (!required).then(|| "local only: derived, not fetchable".to_string());
                            let path = e.local_path(root.path());
                            let status = match crate::files::sha256_of(&path) {
                                Ok(got) if sum_matches(&got, e) => FileStatus::Ok,
                                Ok(got) => FileStatus::Corrupt {
                                    reason: mismatch_reason(&got, e),
                                },
                                Err(err) if err.kind() == std::io::ErrorKind::NotFound => FileStatus::Missing,
                                Err(err) => FileStatus::Invalid {
                                    reason: format!("{}: {err}", path.display()),
                                },
                            };
                            FileCheck {
                                path: e.path.clone(),
                                status,
                                required,
                                note,
                            }
                        })
                        .collect()
                })
                .unwrap_or_default()
        };
        report.groups.push(GroupCheck { group, files });
    }
    report
}

fn check_soon(root: &DataRoot) -> Vec<FileCheck> {
    let dir = root.soon_dir();
    let mut names: Vec<String> = match std::fs::read_dir(&dir) {
        Ok(rd) => rd
            .filter_map(|e| e.ok())
            .filter(|e| e.file_type().map(|t| t.is_file()).unwrap_or(false))
            .filter_map(|e| e.file_name().into_string().ok())
            .filter(|n| n.ends_with(".json") || n.ends_with(".jsonl"))
            .collect(),
        Err(_) => Vec::new(),
    };
    names.sort();
    if names.is_empty() {
        return vec![FileCheck {
            path: "soon/<split>.json[l]".into(),
            status: FileStatus::Missing,
            required: false,
            note: Some("not placed; `flexvln data fetch --only soon` says where to get it".into()),
        }];
    }
    names
        .into_iter()
        .map(|n| {
            let (status, note) = match soon::validate_soon_file(&dir.join(&n)) {
                Ok(k) => (FileStatus::Ok, Some(format!("{k} episodes"))),
                Err(e) => (FileStatus::Invalid { reason: e.to_string() }, None),
            };
            FileCheck {
                path: format!("soon/{n}"),
                status,
                required: false,
                note,
            }
        })
        .collect()
}
