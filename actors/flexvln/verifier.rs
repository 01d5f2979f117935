//! [`VerifierActor`]: the MLLM verifier of Step 3, supervised (the design card's "MLLM
//! verifier" actor). It answers [`AskModel`]: the conversation the verifier room
//! ([`crate::agents::flexvln::verifier`]) assembled, with its strict parser and re-ask
//! bound, sent to the multimodal model through the gateway actor. The room reaches it
//! through the agent's one "ask a role" call ([`crate::agents::flexvln::ask`]), like every
//! other role.

use actix::prelude::*;
use std::sync::Arc;

use crate::actors::gateway::{chat, LlmGatewayActor};
use crate::actors::supervision::{supervised_basics, ModelError};
use crate::llm::reask::ask_parsed;
use crate::llm::ChatRequest;

/// A strict reply parser (an `Err` is re-asked).
pub type Parser<T> = Arc<dyn Fn(&str) -> Result<T, String> + Send + Sync>;

/// Ask the model `request`, parse with `parse`, re-ask at most `max_reasks` times.
pub struct AskModel<T> {
    pub request: ChatRequest,
    pub max_reasks: u32,
    pub parse: Parser<T>,
}

impl<T> Clone for AskModel<T> {
    fn clone(&self) -> Self {
        AskModel {
            request: self.request.clone(),
            max_reasks: self.max_reasks,
            parse: self.parse.clone(),
        }
    }
}

impl<T: Send + 'static> Message for AskModel<T> {
    type Result = Result<T, ModelError>;
}

pub struct VerifierActor {
    gateway: Addr<LlmGatewayActor>,
    restarts: u32,
}

impl VerifierActor {
    pub fn start_supervised(gateway: Addr<LlmGatewayActor>) -> Addr<VerifierActor> {
        Supervisor::start(move |_| VerifierActor { gateway, restarts: 0 })
    }
}

impl Actor for VerifierActor {
    type Context = Context<Self>;
    fn started(&mut self, ctx: &mut Self::Context) {
        ctx.set_mailbox_capacity(4096);
    }
}

impl Supervised for VerifierActor {
    fn restarting(&mut self, _: &mut Self::Context) {
        self.restarts += 1;
    }
}

/// The reply keeps its `AskError` (a fatal gateway error must stop the run).
impl<T: Send + 'static> Handler<AskModel<T>> for VerifierActor {
    type Result = ResponseFuture<Result<T, ModelError>>;
    fn handle(&mut self, m: AskModel<T>, _: &mut Self::Context) -> Self::Result {
        let gw = self.gateway.clone();
        Box::pin(async move {
            let send = move |q| {
                let gw = gw.clone();
                async move { chat(&gw, q).await }
            };
            let parse = m.parse;
            ask_parsed(send, m.request, m.max_reasks, |s| parse(s))
                .await
                .map(|(v, _)| v)
                .map_err(ModelError::Llm)
        })
    }
}

supervised_basics!(VerifierActor, "verifier");
