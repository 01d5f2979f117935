//! [`LocatorActor`]: the Object Locator's similarity model (Step 5), supervised, on its own
//! arbiter because ort inference blocks its thread (the episodes' event loop must not wait
//! on it). The room around it is [`crate::agents::flexvln::locator`], which asks the LLM
//! for the target phrase and picks the object.

use actix::prelude::*;
use std::sync::Arc;

use crate::actors::supervision::{guarded, supervised_basics, ModelError};
use crate::models::embedding::{EmbeddingCache, TextEmbedder};

/// Texts whose embeddings the locator keeps: a split's object names and target phrases
/// (REVERIE val_unseen: a few thousand), at 1.5 KiB each.
const CACHE_TEXTS: usize = 100_000;

/// Loads the embedding model; called at start and after every restart.
pub type EmbedderFactory = Arc<dyn Fn() -> Result<Arc<TextEmbedder>, String> + Send + Sync>;

pub struct LocatorActor {
    factory: EmbedderFactory,
    embedder: Result<Arc<TextEmbedder>, String>,
    /// Object names repeat across episodes: each is embedded once per run (alone, so the
    /// cached vector is the one any episode would have got).
    cache: EmbeddingCache,
    restarts: u32,
}

impl LocatorActor {
    /// Start on its own arbiter: inference blocks that thread, not the episodes'.
    pub fn start_supervised(factory: EmbedderFactory) -> Addr<LocatorActor> {
        let arbiter = Arbiter::new();
        Supervisor::start_in_arbiter(&arbiter.handle(), move |_| LocatorActor {
            embedder: factory(),
            factory,
            cache: EmbeddingCache::new(CACHE_TEXTS),
            restarts: 0,
        })
    }
}

impl Actor for LocatorActor {
    type Context = Context<Self>;
    fn started(&mut self, ctx: &mut Self::Context) {
        ctx.set_mailbox_capacity(4096);
    }
}

impl Supervised for LocatorActor {
    fn restarting(&mut self, _: &mut Self::Context) {
        self.restarts += 1;
        self.embedder = (self.factory)();
        self.cache = EmbeddingCache::new(CACHE_TEXTS);
    }
}

/// Step 5: rank `candidates` by similarity to `target`, best first.
#[derive(Message)]
#[rtype(result = "Result<Vec<(usize, f32)>, ModelError>")]
pub struct Rank {
    pub target: String,
    pub candidates: Vec<String>,
}

impl Handler<Rank> for LocatorActor {
    type Result = Result<Vec<(usize, f32)>, ModelError>;
    fn handle(&mut self, m: Rank, ctx: &mut Self::Context) -> Self::Result {
        let emb = self.embedder.clone().map_err(ModelError::Failed)?;
        let cache = &mut self.cache;
        guarded("locator", ctx, move || {
            let names: Vec<&str> = m.candidates.iter().map(String::as_str).collect();
            crate::models::embedding::rank_cached(&emb, cache, &m.target, &names)
                .map_err(|e| ModelError::Failed(e.to_string()))
        })
    }
}

supervised_basics!(LocatorActor, "locator");
