//! [`EpisodeActor`]: one per episode. It drives an [`Agent`] through the episode (the
//! agent's state machine runs as a future in the actor's context), hands the record to
//! whoever started it, and stops. An agent never fails on model or data errors (they end
//! the episode with a reason); a panic would be a bug, and is caught and turned into an
//! `error` record, so no episode is ever lost.

use actix::prelude::*;
use futures::FutureExt;
use std::panic::AssertUnwindSafe;
use std::sync::Arc;
use tokio::sync::oneshot;

use crate::agents::{Agent, EndReason, EpisodeRecord};
use crate::benchmark::Episode;

pub struct EpisodeActor {
    agent: Arc<dyn Agent>,
    episode: Option<Episode>,
    done: Option<oneshot::Sender<EpisodeRecord>>,
}

impl EpisodeActor {
    /// Start the episode on the current arbiter; the record arrives on the returned channel.
    pub fn run(agent: Arc<dyn Agent>, episode: Episode) -> oneshot::Receiver<EpisodeRecord> {
        let (tx, rx) = oneshot::channel();
        EpisodeActor {
            agent,
            episode: Some(episode),
            done: Some(tx),
        }
        .start();
        rx
    }
}

impl Actor for EpisodeActor {
    type Context = Context<Self>;

    fn started(&mut self, ctx: &mut Self::Context) {
        let Some(ep) = self.episode.take() else {
            return ctx.stop();
        };
        let mut fallback = EpisodeRecord::new(&ep);
        fallback.end_reason = EndReason::Error;
        fallback.error = Some("the episode's state machine panicked (a bug); recorded as an error".into());
        let fut = AssertUnwindSafe(self.agent.episode(ep)).catch_unwind();
        ctx.spawn(fut.into_actor(self).map(move |result, act, ctx| {
            let record = result.unwrap_or(fallback);
            if let Some(tx) = act.done.take() {
                let _ = tx.send(record);
            }
            ctx.stop();
        }));
    }
}
