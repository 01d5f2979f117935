//! [`LlmGatewayActor`]: the [`Gateway`] under actix supervision, on its own arbiter.
//!
//! actix 0.13's `Supervisor` restarts an actor only when it *stops itself*, never after a
//! panic, and it reuses the actor value. So every handler runs inside `catch_unwind`; a
//! panic becomes `ctx.stop()`, and `restarting()` throws the old gateway away and builds a
//! new one from the factory (fresh HTTP client, limiters and queues; the same cache and
//! ledger, which live outside the actor so totals and budgets survive a restart). A caller
//! whose call was running when the actor crashed gets [`LlmError::Unavailable`] and retries;
//! messages still in the mailbox are served by the restarted actor. Nobody hangs.

use actix::prelude::*;
use futures::FutureExt;
use std::collections::BTreeMap;
use std::panic::AssertUnwindSafe;
use std::sync::Arc;

use crate::llm::concurrency::InFlightReport;
use crate::llm::{ChatReply, ChatRequest, Gateway, LlmError};

/// Builds a gateway; called on the gateway's arbiter at start and after every restart.
pub type GatewayFactory = Arc<dyn Fn() -> Result<Gateway, LlmError> + Send + Sync>;

/// Mailbox capacity: `send()` waits (back-pressure) beyond this many queued calls.
pub const MAILBOX: usize = 8192;

pub struct LlmGatewayActor {
    factory: GatewayFactory,
    gateway: Result<Gateway, LlmError>,
    restarts: u32,
}

impl LlmGatewayActor {
    /// Start the actor, supervised, on a new arbiter (its own thread and runtime).
    pub fn start_supervised(factory: GatewayFactory) -> Addr<LlmGatewayActor> {
        Self::start_supervised_in(&Arbiter::new().handle(), factory)
    }

    /// Start the actor, supervised, on `arbiter`. The runs of a sweep each get one of these
    /// on the session's gateway arbiter, all wrapping handles of one [`Gateway`]
    /// ([`Gateway::for_run`]): the HTTP client and the limiters stay on the runtime they were
    /// made on.
    pub fn start_supervised_in(arbiter: &ArbiterHandle, factory: GatewayFactory) -> Addr<LlmGatewayActor> {
        Supervisor::start_in_arbiter(arbiter, move |_| LlmGatewayActor {
            factory,
            gateway: Err(LlmError::Unavailable),
            restarts: 0,
        })
    }

    fn build(&mut self) {
        self.gateway = match std::panic::catch_unwind(AssertUnwindSafe(|| (self.factory)())) {
            Ok(r) => r,
            Err(_) => Err(LlmError::Config("the gateway factory panicked".into())),
        };
        if let Err(e) = &self.gateway {
            tracing::error!("cannot build the LLM gateway: {e}");
        }
    }
}

impl Actor for LlmGatewayActor {
    type Context = Context<Self>;

    fn started(&mut self, ctx: &mut Self::Context) {
        ctx.set_mailbox_capacity(MAILBOX);
        self.build();
    }
}

impl Supervised for LlmGatewayActor {
    fn restarting(&mut self, _ctx: &mut Self::Context) {
        self.restarts += 1;
        tracing::warn!(restarts = self.restarts, "LLM gateway actor restarting");
        // Drop the old gateway (closing its limiters) before `started` builds a new one.
        self.gateway = Err(LlmError::Unavailable);
    }
}

/// Make one LLM call.
#[derive(Message)]
#[rtype(result = "Result<ChatReply, LlmError>")]
pub struct Chat(pub ChatRequest);

/// A call through the actor; a restarting gateway is retried a few times.
pub async fn chat(gateway: &Addr<LlmGatewayActor>, req: ChatRequest) -> Result<ChatReply, LlmError> {
    let mut last = LlmError::Unavailable;
    for attempt in 0..4u64 {
        match gateway.send(Chat(req.clone())).await {
            Ok(Err(LlmError::Unavailable)) | Err(_) => {
                last = LlmError::Unavailable;
                tokio::time::sleep(std::time::Duration::from_millis(50 * (attempt + 1))).await;
            }
            Ok(r) => return r,
        }
    }
    Err(last)
}

impl Handler<Chat> for LlmGatewayActor {
    type Result = ResponseFuture<Result<ChatReply, LlmError>>;

    fn handle(&mut self, msg: Chat, ctx: &mut Self::Context) -> Self::Result {
        let gateway = match &self.gateway {
            Ok(g) => g.clone(),
            Err(e) => {
                let e = e.clone();
                return Box::pin(async move { Err(e) });
            }
        };
        let me = ctx.address();
        Box::pin(async move {
            match AssertUnwindSafe(gateway.chat(msg.0)).catch_unwind().await {
                Ok(r) => r,
                Err(_) => {
                    tracing::error!("LLM gateway call panicked; restarting the gateway");
                    me.do_send(Restart);
                    Err(LlmError::Unavailable)
                }
            }
        })
    }
}

/// Stop and let the supervisor restart the actor (also what a panic turns into).
#[derive(Message)]
#[rtype(result = "()")]
pub struct Restart;

impl Handler<Restart> for LlmGatewayActor {
    type Result = ();
    fn handle(&mut self, _: Restart, ctx: &mut Self::Context) {
        ctx.stop();
    }
}

/// How many times the actor has been restarted, and whether it holds a working gateway.
#[derive(Message)]
#[rtype(result = "GatewayStatus")]
pub struct Status;

#[derive(Debug, Clone, MessageResponse)]
pub struct GatewayStatus {
    pub restarts: u32,
    pub ready: bool,
    pub halted: Option<LlmError>,
    /// Each model key's in-flight limit (where an adaptive one settled).
    pub in_flight: BTreeMap<String, InFlightReport>,
}

impl Handler<Status> for LlmGatewayActor {
    type Result = GatewayStatus;
    fn handle(&mut self, _: Status, _: &mut Self::Context) -> GatewayStatus {
        GatewayStatus {
            restarts: self.restarts,
            ready: self.gateway.is_ok(),
            halted: self.gateway.as_ref().ok().and_then(Gateway::halted),
            in_flight: self.gateway.as_ref().map(Gateway::in_flight).unwrap_or_default(),
        }
    }
}

/// Log, once at the end of a run, where each adaptive in-flight limit settled (models with
/// `rpm`/`tpm` have fixed limits and are not logged).
pub async fn log_in_flight_limits(gateway: &Addr<LlmGatewayActor>) {
    let Ok(status) = gateway.send(Status).await else { return };
    for (model, r) in status.in_flight.iter().filter(|(_, r)| r.adaptive) {
        tracing::info!(
            model = %model,
            limit = r.limit,
            ceiling = r.ceiling,
            lowest = r.min,
            cuts = r.cuts,
            "LLM in-flight limit settled at {} (no rpm/tpm configured: adapted to 429s)",
            r.limit
        );
    }
}

/// Crash test hook: makes the handler panic, as a bug would. The panic is caught and turned
/// into a supervised restart.
#[doc(hidden)]
#[derive(Message)]
#[rtype(result = "()")]
pub struct InjectPanic;

impl Handler<InjectPanic> for LlmGatewayActor {
    type Result = ();
    fn handle(&mut self, _: InjectPanic, ctx: &mut Self::Context) {
        let r = std::panic::catch_unwind(|| panic!("injected panic (crash test)"));
        if r.is_err() {
            ctx.stop();
        }
    }
}
