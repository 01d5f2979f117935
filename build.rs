//! Fixes the git revision at build time (`FLEXVLN_GIT_REVISION`, read as
//! `flexvln::GIT_REVISION`): the commit `HEAD` names, with `-dirty` when tracked files differ
//! from it, or `unknown` outside a git checkout (a crates.io build) or without git.
//!
//! Cargo reruns this script when `HEAD` moves (a commit, a checkout: `.git/HEAD` and the
//! branch's ref, loose or packed), when the index changes, and when a source file changes
//! (which may make the tree dirty or clean).

use std::path::{Path, PathBuf};
use std::process::Command;

fn git(dir: &Path, args: &[&str]) -> Option<String> {
    let out = Command::new("git").args(args).current_dir(dir).output().ok()?;
    out.status
        .success()
        .then(|| String::from_utf8_lossy(&out.stdout).trim().to_string())
}

fn main() {
    let root = PathBuf::from(std::env::var_os("CARGO_MANIFEST_DIR").expect("cargo sets CARGO_MANIFEST_DIR"));
    for p in ["build.rs", "Cargo.toml", "Cargo.lock", "src", "actors"] {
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
            // Watch what moves HEAD: the HEAD file of this worktree, the ref it names, the
            // packed refs, and the index (staging and commits change it).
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
                watch(git_dir.join("index"));
            }
            if let Some(common) = git(&root, &["rev-parse", "--git-common-dir"]).map(abs) {
                watch(common.join("packed-refs"));
                if let Some(r) = git(&root, &["symbolic-ref", "-q", "HEAD"]) {
                    watch(common.join(r));
                }
            }
            // `--no-optional-locks`: status must not refresh the index it watches, or every
            // build would trigger the next.
            let dirty = git(
                &root,
                &["--no-optional-locks", "status", "--porcelain", "--untracked-files=no"],
            )
            .is_some_and(|s| !s.is_empty());
            if dirty {
                format!("{rev}-dirty")
            } else {
                rev
            }
        }
    };
    println!("cargo:rustc-env=FLEXVLN_GIT_REVISION={revision}");
}
