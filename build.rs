//! Fixes the git revision at build time (`FLEXVLN_GIT_REVISION`, read as
//! `flexvln::GIT_REVISION`): the commit `HEAD` names, with `-dirty` when a tracked file the
//! build reads (`build.rs`, `Cargo.toml`, `Cargo.lock`, `src/`, `actors/`) differs from it, or
//! `unknown` outside a git checkout (a crates.io build) or without git.
//!
//! Cargo reruns this script when `HEAD` moves (a commit, a checkout: `.git/HEAD` and the
//! branch's ref, loose or packed) and when one of those files changes (which may make the
//! tree dirty or clean). Not when the index changes: `git status` and `git add` touch it,
//! and each rerun recompiles the whole crate (20 minutes on a loaded 2-core machine) for a
//! revision that cannot have changed. Docs, configs and prompts do not make a build dirty:
//! the manifest hashes the configs and prompts a run reads.

use std::path::{Path, PathBuf};
use std::process::Command;

/// The tracked files the build reads, watched and checked for changes.
const INPUTS: [&str; 5] = ["build.rs", "Cargo.toml", "Cargo.lock", "src", "actors"];

fn git(dir: &Path, args: &[&str]) -> Option<String> {
    let out = Command::new("git").args(args).current_dir(dir).output().ok()?;
    out.status
        .success()
        .then(|| String::from_utf8_lossy(&out.stdout).trim().to_string())
}

fn main() {
    let root = PathBuf::from(std::env::var_os("CARGO_MANIFEST_DIR").expect("cargo sets CARGO_MANIFEST_DIR"));
    for p in INPUTS {
        println!("cargo:rerun-if-changed={}", root.join(p).display());
    }
    println!("cargo:rerun-if-env-changed=FLEXVLN_GIT_REVISION_OVERRIDE");
    if let Some(v) = std::env::var("FLEXVLN_GIT_REVISION_OVERRIDE")
        .ok()
        .filter(|v| !v.is_empty())
    {
        // Packagers who build from a tarball can say which commit it is.
        println!("cargo:rustc-env=FLEXVLN_GIT_REVISION={v}");
        return;
    }
    // Only a checkout that tracks this crate counts: a crates.io build unpacked under some
    // other repository must not pick up that repository's revision.
    let ours = git(&root, &["ls-files", "--error-unmatch", "Cargo.toml"]).is_some();
    let revision = match git(&root, &["rev-parse", "HEAD"]).filter(|_| ours) {
        None => "unknown".to_string(),
        Some(rev) => {
            // Watch what moves HEAD: the HEAD file of this worktree, its reflog, the ref it
            // names and the packed refs.
            let abs = |p: String| {
                let p = PathBuf::from(p);
                if p.is_absolute() {
                    p
                } else {
                    root.join(p)
                }
            };
            // Only paths that exist: Cargo reruns a script every time for a missing one.
            let watch = |p: PathBuf| {
                if p.exists() {
                    println!("cargo:rerun-if-changed={}", p.display());
                }
            };
            if let Some(git_dir) = git(&root, &["rev-parse", "--git-dir"]).map(abs) {
                watch(git_dir.join("HEAD"));
                // The reflog moves with every commit, checkout and reset, packed refs or not.
                watch(git_dir.join("logs").join("HEAD"));
            }
            if let Some(common) = git(&root, &["rev-parse", "--git-common-dir"]).map(abs) {
                watch(common.join("packed-refs"));
                if let Some(r) = git(&root, &["symbolic-ref", "-q", "HEAD"]) {
                    watch(common.join(r));
                }
            }
            // `--no-optional-locks`: status must not rewrite the index of a checkout that
            // someone is working in.
            let mut args = vec![
                "--no-optional-locks",
                "status",
                "--porcelain",
                "--untracked-files=no",
                "--",
            ];
            args.extend(INPUTS);
            let dirty = git(&root, &args).is_some_and(|s| !s.is_empty());
            if dirty {
                format!("{rev}-dirty")
            } else {
                rev
            }
        }
    };
    println!("cargo:rustc-env=FLEXVLN_GIT_REVISION={revision}");
}
