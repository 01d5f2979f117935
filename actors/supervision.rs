//! What every supervised model actor shares: its error type, the panic guard, the crash-test
//! hooks and [`ask_actor`], the one way callers reach a model actor.
//!
//! actix 0.13's `Supervisor` restarts an actor only after it *stops itself*, never after a
//! panic, and it reuses the actor value. So every handler runs inside `catch_unwind`
//! ([`guarded`]); a panic becomes `ctx.stop()` and the supervisor restarts the actor, whose
//! `restarting()` rebuilds its model from its factory. The caller of a crashed request gets
//! [`ModelError::Crashed`] and [`ask_actor`] asks again once the actor is back.

use actix::prelude::*;
use std::panic::AssertUnwindSafe;

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ModelError {
    #[error("the {0} actor crashed on this request and is being restarted; retry")]
    Crashed(&'static str),
    #[error("{0}")]
    Failed(String),
    /// An LLM step's own failure (unparseable after re-asks, or a gateway error).
    #[error(transparent)]
    Llm(crate::llm::reask::AskError),
}

/// Run `f`; on a panic, stop the actor (the supervisor restarts it) and report a crash.
pub fn guarded<A, T>(
    what: &'static str,
    ctx: &mut Context<A>,
    f: impl FnOnce() -> Result<T, ModelError>,
) -> Result<T, ModelError>
where
    A: Actor<Context = Context<A>>,
{
    match std::panic::catch_unwind(AssertUnwindSafe(f)) {
        Ok(r) => r,
        Err(_) => {
            tracing::error!("{what} actor panicked; restarting it");
            ctx.stop();
            Err(ModelError::Crashed(what))
        }
    }
}

/// Crash-test hook: makes an actor's handler panic, as a bug would.
#[doc(hidden)]
#[derive(Message, Clone, Copy)]
#[rtype(result = "()")]
pub struct InjectPanic;

/// How many times an actor has been restarted.
#[derive(Message)]
#[rtype(result = "u32")]
pub struct Restarts;

/// The crash-test hook and the restart count of a `Context` actor with a `restarts` field.
macro_rules! supervised_basics {
    ($actor:ty, $name:literal) => {
        impl Handler<$crate::actors::supervision::InjectPanic> for $actor {
            type Result = ();
            fn handle(&mut self, _: $crate::actors::supervision::InjectPanic, ctx: &mut Self::Context) {
                let _ = $crate::actors::supervision::guarded::<Self, ()>($name, ctx, || {
                    panic!("injected panic (crash test)")
                });
            }
        }
        impl Handler<$crate::actors::supervision::Restarts> for $actor {
            type Result = u32;
            fn handle(&mut self, _: $crate::actors::supervision::Restarts, _: &mut Self::Context) -> u32 {
                self.restarts
            }
        }
    };
}
pub(crate) use supervised_basics;

/// Send to a supervised model actor, again (a few times) while it restarts after a crash.
/// Failures that are the request's own (`Failed`, `Llm`) are returned at once.
pub async fn ask_actor<A, M, T>(addr: &Addr<A>, make: impl Fn() -> M) -> Result<T, ModelError>
where
    A: Actor + Handler<M>,
    A::Context: actix::dev::ToEnvelope<A, M>,
    M: Message<Result = Result<T, ModelError>> + Send + 'static,
    T: Send + 'static,
{
    let mut last = ModelError::Crashed("model");
    for attempt in 0..5u64 {
        match addr.send(make()).await {
            Ok(Ok(v)) => return Ok(v),
            Ok(Err(e @ (ModelError::Failed(_) | ModelError::Llm(_)))) => return Err(e),
            Ok(Err(e)) => last = e,
            Err(_) => {}
        }
        tokio::time::sleep(std::time::Duration::from_millis(25 * (attempt + 1))).await;
    }
    Err(last)
}
