//! The content-addressed response cache.
//!
//! Key = SHA-256 of the canonical request: schema version, provider model name (for a spawned
//! engine also its binary's and model file's SHA-256, see [`super::engine::EngineIdentity`]), messages
//! (images by content hash), temperature, max_tokens, response_format, the reply schema when
//! there is one, the prompt-template hash, and the sample index when temperature > 0. Entries live at
//! `<dir>/<key[0..2]>/<key>.json`. Only successful replies are stored; API keys and headers
//! never are. A write goes to a unique temporary file in the same directory and is linked
//! into place ([`crate::files::write_new`]), so a crash leaves no torn entry and an entry,
//! once stored, is never replaced (a damaged one aside).
//!
//! **The first stored reply wins.** Processes that share the directory (shards, the parts of
//! a run split while it goes, a sweep's runs) can ask the same request at the same time, and
//! a provider or a batched local engine can answer it differently in each. The writer that
//! finds the key already stored gets that entry back from [`ResponseCache::put`] and the
//! gateway returns *it*, not its own reply: every process uses one reply per request, so a
//! run replays from the cache exactly as it ran. (When "the last rename wins" was the rule,
//! an episode of one shard could have used a reply the cache no longer held, and its replay
//! sent other requests from there on.)
//!
//! In read-write mode, [`ResponseCache::lookup`] also makes identical calls that are in
//! flight at the same time (two runs of a sweep asking the same question) cost one: the
//! first miss *claims* the key, later lookups of it wait until the claim ends and then read
//! the entry it stored (or, if that call failed, one of them claims the key in turn).

use dashmap::mapref::entry::Entry;
use dashmap::DashMap;
use serde::{Deserialize, Serialize};
use serde_json::{json, Value};
use sha2::{Digest, Sha256};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use tokio::sync::Notify;

use super::config::CacheMode;
use super::request::{ChatRequest, Usage};

/// Bump when the key's canonical form or the entry format changes.
pub const SCHEMA_VERSION: u32 = 1;

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct CacheEntry {
    pub key: String,
    pub model: String,
    pub content: String,
    pub usage: Usage,
}

#[derive(Debug)]
pub struct ResponseCache {
    mode: CacheMode,
    dir: PathBuf,
    /// Keys claimed by a call in flight, with what their waiters wait on.
    claims: Claims,
}

/// A guard of this map is never held across an `.await`: each access is one statement or
/// one block without awaits.
type Claims = Arc<DashMap<String, Arc<Notify>>>;

/// What [`ResponseCache::lookup`] found.
#[derive(Debug)]
pub enum Lookup {
    Hit(CacheEntry),
    /// Not stored: make the call, [`ResponseCache::put`] its reply, then drop the claim.
    Miss(Claim),
}

/// The right to make the call for a key; identical lookups wait until it is dropped.
#[derive(Debug)]
pub struct Claim {
    held: Option<(String, Claims)>,
}

impl Drop for Claim {
    fn drop(&mut self) {
        if let Some((key, claims)) = self.held.take() {
            if let Some((_, n)) = claims.remove(&key) {
                n.notify_waiters();
            }
        }
    }
}

/// The canonical request that the key hashes (also useful for debugging a miss).
pub fn canonical(req: &ChatRequest, provider_model: &str, temperature: f64, max_tokens: u32) -> Value {
    let mut v = json!({
        "v": SCHEMA_VERSION,
        "model": provider_model,
        "messages": req.messages.iter().map(|m| m.to_canonical()).collect::<Vec<_>>(),
        "temperature": temperature,
        "max_tokens": max_tokens,
        "response_format": req.response_format,
        "prompt_hash": req.prompt_hash,
    });
    if temperature > 0.0 {
        v["sample"] = req.sample_index.into();
    }
    // Only when present, so that the keys of requests without a schema are unchanged.
    if let Some(s) = &req.schema {
        v["schema"] = json!({"name": s.name, "schema": s.schema});
    }
    v
}

pub fn key_of(canonical: &Value) -> String {
    hex::encode(Sha256::digest(canonical.to_string().as_bytes()))
}

impl ResponseCache {
    pub fn new(mode: CacheMode, dir: impl Into<PathBuf>) -> ResponseCache {
        ResponseCache {
            mode,
            dir: dir.into(),
            claims: Arc::default(),
        }
    }

    /// A stored reply, or the claim to make the call. In read-write mode a key claimed by a
    /// call in flight is waited for (then read); other modes never wait.
    pub async fn lookup(&self, key: &str) -> Lookup {
        loop {
            if let Some(hit) = self.get(key) {
                return Lookup::Hit(hit);
            }
            if self.mode != CacheMode::ReadWrite {
                return Lookup::Miss(Claim { held: None });
            }
            // The entry's guard ends with this block, before any await.
            let notify = match self.claims.entry(key.to_string()) {
                Entry::Occupied(n) => n.get().clone(),
                Entry::Vacant(slot) => {
                    // Stored between the read above and taking the entry?
                    if let Some(hit) = self.get(key) {
                        return Lookup::Hit(hit);
                    }
                    slot.insert(Arc::new(Notify::new()));
                    return Lookup::Miss(Claim {
                        held: Some((key.to_string(), self.claims.clone())),
                    });
                }
            };
            // Register before checking again, so a release in between is not missed.
            let released = notify.notified();
            tokio::pin!(released);
            released.as_mut().enable();
            if !self.claims.get(key).is_some_and(|n| Arc::ptr_eq(&n, &notify)) {
                continue;
            }
            released.await;
        }
    }

    pub fn mode(&self) -> CacheMode {
        self.mode
    }

    pub fn dir(&self) -> &Path {
        &self.dir
    }

    fn path(&self, key: &str) -> PathBuf {
        self.dir.join(&key[..2]).join(format!("{key}.json"))
    }

    /// A stored reply, if reading is enabled and the entry exists and parses. A damaged
    /// entry is treated as a miss (and overwritten by the next successful call).
    pub fn get(&self, key: &str) -> Option<CacheEntry> {
        if self.mode == CacheMode::Off {
            return None;
        }
        let bytes = std::fs::read(self.path(key)).ok()?;
        match serde_json::from_slice::<CacheEntry>(&bytes) {
            Ok(e) if e.key == key => Some(e),
            _ => {
                tracing::warn!(key, "ignoring a damaged cache entry");
                None
            }
        }
    }

    /// Store a successful reply (read-write mode only), unless the key is stored already:
    /// then the stored entry is what the cache holds, and the caller is to use it (see the
    /// module docs). A damaged stored entry is replaced.
    pub fn put(&self, entry: &CacheEntry) -> std::io::Result<Stored> {
        if self.mode != CacheMode::ReadWrite {
            return Ok(Stored::Ours);
        }
        let path = self.path(&entry.key);
        std::fs::create_dir_all(path.parent().unwrap_or(&self.dir))?;
        let bytes = serde_json::to_vec(entry)?;
        match crate::files::write_new(&path, &bytes) {
            Ok(()) => Ok(Stored::Ours),
            Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => match self.get(&entry.key) {
                Some(first) if first.content == entry.content => Ok(Stored::Ours),
                Some(first) => Ok(Stored::Theirs(first)),
                None => {
                    crate::files::write_atomic(&path, &bytes)?;
                    Ok(Stored::Ours)
                }
            },
            Err(e) => Err(e),
        }
    }
}

/// What [`ResponseCache::put`] left stored for a key.
#[derive(Debug, Clone, PartialEq)]
pub enum Stored {
    /// The caller's reply (or, outside read-write mode, nothing: the caller's reply stands).
    Ours,
    /// Another writer stored the key first with another reply; use this one.
    Theirs(CacheEntry),
}
