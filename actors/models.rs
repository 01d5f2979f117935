//! The model actors of Steps 1, 4 and 5, each supervised:
//!
//! - [`PerceptionActor`]: (scan, viewpoint, heading) → the observation from the configured
//!   source (annotations or precomputed). The position inference, an LLM call, stays with
//!   the episode, which memoises it per viewpoint.
//! - [`FollowerActor`], one per follower model: a [`Proposal`] for the current step.
//! - [`EnsembleActor`]: asks every follower and returns their proposals; a follower that
//!   crashed is asked again once it has been restarted.
//! - [`LocatorActor`], on its own arbiter (ort inference blocks): ranks object names by
//!   embedding similarity.
//! - [`PlannerActor`] and [`VerifierActor`]: Steps 2 and 3, each with its strict parser and
//!   re-ask policy, reaching the model through the gateway actor.
//!
//! As with the gateway (see `actors/gateway.rs`): handlers run inside `catch_unwind`, a
//! panic becomes `ctx.stop()` and the supervisor restarts the actor, whose `restarting()`
//! rebuilds its model from the factory. The caller of a crashed request gets
//! [`ModelError::Crashed`] and retries.

use actix::prelude::*;
use std::collections::HashMap;
use std::panic::AssertUnwindSafe;
use std::sync::Arc;

use crate::agent::flexvln::follower::{Follower, FollowerInput, Proposal};
use crate::agent::flexvln::observation::{self, Observation};
use crate::agent::flexvln::precomputed::PrecomputedObservations;
use crate::benchmark::objects::ObjectIndex;
use crate::env::{NavGraph, NodeIx};
use crate::models::embedding::TextEmbedder;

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
fn guarded<A, T>(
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

macro_rules! supervised_basics {
    ($actor:ty, $name:literal) => {
        impl Handler<InjectPanic> for $actor {
            type Result = ();
            fn handle(&mut self, _: InjectPanic, ctx: &mut Self::Context) {
                let _ = guarded::<Self, ()>($name, ctx, || panic!("injected panic (crash test)"));
            }
        }
        impl Handler<Restarts> for $actor {
            type Result = u32;
            fn handle(&mut self, _: Restarts, _: &mut Self::Context) -> u32 {
                self.restarts
            }
        }
    };
}

// ---------------------------------------------------------------------------------------

pub struct PerceptionActor {
    graphs: Arc<HashMap<String, Arc<NavGraph>>>,
    objects: Arc<ObjectIndex>,
    precomputed: Option<Arc<PrecomputedObservations>>,
    restarts: u32,
}

impl PerceptionActor {
    pub fn start_supervised(
        graphs: Arc<HashMap<String, Arc<NavGraph>>>,
        objects: Arc<ObjectIndex>,
        precomputed: Option<Arc<PrecomputedObservations>>,
    ) -> Addr<PerceptionActor> {
        Supervisor::start(move |_| PerceptionActor {
            graphs,
            objects,
            precomputed,
            restarts: 0,
        })
    }
}

impl Actor for PerceptionActor {
    type Context = Context<Self>;
    fn started(&mut self, ctx: &mut Self::Context) {
        ctx.set_mailbox_capacity(4096);
    }
}

impl Supervised for PerceptionActor {
    fn restarting(&mut self, _: &mut Self::Context) {
        self.restarts += 1;
    }
}

/// Step 1 for one (scan, viewpoint, heading).
#[derive(Message)]
#[rtype(result = "Result<Observation, ModelError>")]
pub struct Perceive {
    pub scan: String,
    pub viewpoint: NodeIx,
    pub heading: f64,
}

impl Handler<Perceive> for PerceptionActor {
    type Result = Result<Observation, ModelError>;
    fn handle(&mut self, m: Perceive, ctx: &mut Self::Context) -> Self::Result {
        let (graphs, objects, pre) = (self.graphs.clone(), self.objects.clone(), self.precomputed.clone());
        guarded("perception", ctx, move || {
            let g = graphs
                .get(&m.scan)
                .ok_or_else(|| ModelError::Failed(format!("no graph for scan {}", m.scan)))?;
            match &pre {
                Some(p) => p.get(g, m.viewpoint, m.heading).map_err(ModelError::Failed),
                None => Ok(observation::from_annotations(
                    g,
                    m.viewpoint,
                    m.heading,
                    objects.objects_at(&m.scan, g.id(m.viewpoint)),
                    None,
                )),
            }
        })
    }
}

supervised_basics!(PerceptionActor, "perception");

// ---------------------------------------------------------------------------------------

/// Builds a follower model; called at start and after every restart.
pub type FollowerFactory = Arc<dyn Fn() -> Box<dyn Follower> + Send + Sync>;

pub struct FollowerActor {
    factory: FollowerFactory,
    model: Box<dyn Follower>,
    graphs: Arc<HashMap<String, Arc<NavGraph>>>,
    objects: Arc<ObjectIndex>,
    restarts: u32,
}

impl FollowerActor {
    pub fn start_supervised(
        factory: FollowerFactory,
        graphs: Arc<HashMap<String, Arc<NavGraph>>>,
        objects: Arc<ObjectIndex>,
    ) -> Addr<FollowerActor> {
        Supervisor::start(move |_| FollowerActor {
            model: factory(),
            factory,
            graphs,
            objects,
            restarts: 0,
        })
    }
}

impl Actor for FollowerActor {
    type Context = Context<Self>;
    fn started(&mut self, ctx: &mut Self::Context) {
        ctx.set_mailbox_capacity(4096);
    }
}

impl Supervised for FollowerActor {
    fn restarting(&mut self, _: &mut Self::Context) {
        self.restarts += 1;
        self.model = (self.factory)();
    }
}

/// Step 4, one follower, one step.
#[derive(Message, Clone)]
#[rtype(result = "Result<Proposal, ModelError>")]
pub struct Follow {
    /// The episode's id (remote followers keep one session per episode).
    pub episode: String,
    pub scan: String,
    pub current: NodeIx,
    pub heading: f64,
    /// The text the followers get: the guidance being executed, after the earlier ones when
    /// guidances are concatenated.
    pub guidance: String,
    /// Byte offset in `guidance` where the guidance being executed begins.
    pub guidance_start: usize,
    /// Which guidance of the episode this is (0, 1, ...): a remote follower is told about
    /// each new one.
    pub guidance_index: usize,
    /// `follower.keep_map`: when false, a remote follower forgets its map at each new
    /// guidance (in process, `visited` already starts again at the current viewpoint).
    pub keep_map: bool,
    /// Moves already made for this guidance.
    pub moves: usize,
    pub visited: Vec<NodeIx>,
}

impl Handler<Follow> for FollowerActor {
    type Result = Result<Proposal, ModelError>;
    fn handle(&mut self, m: Follow, ctx: &mut Self::Context) -> Self::Result {
        let (graphs, objects) = (self.graphs.clone(), self.objects.clone());
        let model = &mut self.model;
        match std::panic::catch_unwind(AssertUnwindSafe(|| {
            let g = graphs
                .get(&m.scan)
                .ok_or_else(|| ModelError::Failed(format!("no graph for scan {}", m.scan)))?;
            let objects_at = |n: NodeIx| objects.visible_names(&m.scan, g.id(n));
            let input = FollowerInput {
                scan: &m.scan,
                graph: g,
                current: m.current,
                heading: m.heading,
                guidance: &m.guidance,
                guidance_start: m.guidance_start,
                moves: m.moves,
                visited: &m.visited,
                objects_at: &objects_at,
            };
            model.propose(&input).map_err(ModelError::Failed)
        })) {
            Ok(r) => r,
            Err(_) => {
                ctx.stop();
                Err(ModelError::Crashed("follower"))
            }
        }
    }
}

supervised_basics!(FollowerActor, "follower");

// ---------------------------------------------------------------------------------------

pub struct EnsembleActor {
    followers: Vec<crate::actors::followers::FollowerHandle>,
    restarts: u32,
}

impl EnsembleActor {
    pub fn start_supervised(followers: Vec<crate::actors::followers::FollowerHandle>) -> Addr<EnsembleActor> {
        Supervisor::start(move |_| EnsembleActor { followers, restarts: 0 })
    }
}

impl Actor for EnsembleActor {
    type Context = Context<Self>;
    fn started(&mut self, ctx: &mut Self::Context) {
        ctx.set_mailbox_capacity(4096);
    }
}

impl Supervised for EnsembleActor {
    fn restarting(&mut self, _: &mut Self::Context) {
        self.restarts += 1;
    }
}

/// Step 4: every follower's proposal for this step, in follower order.
#[derive(Message)]
#[rtype(result = "Result<Vec<Proposal>, ModelError>")]
pub struct Propose(pub Follow);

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

impl Handler<Propose> for EnsembleActor {
    type Result = ResponseFuture<Result<Vec<Proposal>, ModelError>>;
    fn handle(&mut self, m: Propose, _: &mut Self::Context) -> Self::Result {
        let followers = self.followers.clone();
        Box::pin(async move {
            let asks = followers.iter().map(|f| f.follow(&m.0));
            futures::future::join_all(asks).await.into_iter().collect()
        })
    }
}

impl Handler<crate::actors::followers::EndEpisode> for EnsembleActor {
    type Result = ();
    fn handle(&mut self, m: crate::actors::followers::EndEpisode, _: &mut Self::Context) {
        for f in &self.followers {
            f.end_episode(&m.episode);
        }
    }
}

supervised_basics!(EnsembleActor, "ensemble");

// ---------------------------------------------------------------------------------------

/// Loads the embedding model; called at start and after every restart.
pub type EmbedderFactory = Arc<dyn Fn() -> Result<Arc<TextEmbedder>, String> + Send + Sync>;

pub struct LocatorActor {
    factory: EmbedderFactory,
    embedder: Result<Arc<TextEmbedder>, String>,
    restarts: u32,
}

impl LocatorActor {
    /// Start on its own arbiter: inference blocks that thread, not the episodes'.
    pub fn start_supervised(factory: EmbedderFactory) -> Addr<LocatorActor> {
        let arbiter = Arbiter::new();
        Supervisor::start_in_arbiter(&arbiter.handle(), move |_| LocatorActor {
            embedder: factory(),
            factory,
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
        guarded("locator", ctx, move || {
            let names: Vec<&str> = m.candidates.iter().map(String::as_str).collect();
            crate::models::embedding::rank(&emb, &m.target, &names).map_err(|e| ModelError::Failed(e.to_string()))
        })
    }
}

supervised_basics!(LocatorActor, "locator");

// ---------------------------------------------------------------------------------------

/// The LLM planner (Step 2) and the MLLM verifier (Step 3): each owns its parser and re-ask
/// policy, and reaches its model through the gateway actor.
pub struct PlannerActor {
    gateway: Addr<crate::actors::gateway::LlmGatewayActor>,
    restarts: u32,
}

pub struct VerifierActor {
    gateway: Addr<crate::actors::gateway::LlmGatewayActor>,
    restarts: u32,
}

impl PlannerActor {
    pub fn start_supervised(gateway: Addr<crate::actors::gateway::LlmGatewayActor>) -> Addr<PlannerActor> {
        Supervisor::start(move |_| PlannerActor { gateway, restarts: 0 })
    }
}

impl VerifierActor {
    pub fn start_supervised(gateway: Addr<crate::actors::gateway::LlmGatewayActor>) -> Addr<VerifierActor> {
        Supervisor::start(move |_| VerifierActor { gateway, restarts: 0 })
    }
}

macro_rules! llm_actor {
    ($actor:ty, $name:literal) => {
        impl Actor for $actor {
            type Context = Context<Self>;
            fn started(&mut self, ctx: &mut Self::Context) {
                ctx.set_mailbox_capacity(4096);
            }
        }
        impl Supervised for $actor {
            fn restarting(&mut self, _: &mut Self::Context) {
                self.restarts += 1;
            }
        }
        supervised_basics!($actor, $name);
    };
}

llm_actor!(PlannerActor, "planner");
llm_actor!(VerifierActor, "verifier");

/// Step 2: ask the planner (`request` is the rendered conversation).
#[derive(Message)]
#[rtype(result = "Result<crate::agent::flexvln::planner::PlannerOutput, ModelError>")]
pub struct Plan {
    pub request: crate::llm::ChatRequest,
    /// False for the "w/o action space" ablation.
    pub check_actions: bool,
    pub max_reasks: u32,
}

/// Step 3: ask the verifier.
#[derive(Message)]
#[rtype(result = "Result<crate::agent::flexvln::verifier::Verdict, ModelError>")]
pub struct Verify {
    pub request: crate::llm::ChatRequest,
    pub max_reasks: u32,
}

async fn ask_llm<T>(
    gateway: Addr<crate::actors::gateway::LlmGatewayActor>,
    request: crate::llm::ChatRequest,
    max_reasks: u32,
    parse: impl Fn(&str) -> Result<T, String>,
) -> Result<Result<T, crate::llm::reask::AskError>, ModelError> {
    let send = move |q| {
        let gw = gateway.clone();
        async move { crate::pipeline::episode::chat(&gw, q).await }
    };
    Ok(crate::llm::reask::ask_parsed(send, request, max_reasks, parse)
        .await
        .map(|(v, _)| v))
}

/// The planner's and verifier's replies keep their `AskError` (fatal errors must stop the
/// run), so these handlers answer with it inside `Failed` only for non-LLM failures.
impl Handler<Plan> for PlannerActor {
    type Result = ResponseFuture<Result<crate::agent::flexvln::planner::PlannerOutput, ModelError>>;
    fn handle(&mut self, m: Plan, _: &mut Self::Context) -> Self::Result {
        let gw = self.gateway.clone();
        Box::pin(async move {
            let check = m.check_actions;
            match ask_llm(gw, m.request, m.max_reasks, |s| {
                crate::agent::flexvln::planner::parse(s, check).map_err(|e| e.to_string())
            })
            .await?
            {
                Ok(v) => Ok(v),
                Err(e) => Err(ModelError::Llm(e)),
            }
        })
    }
}

impl Handler<Verify> for VerifierActor {
    type Result = ResponseFuture<Result<crate::agent::flexvln::verifier::Verdict, ModelError>>;
    fn handle(&mut self, m: Verify, _: &mut Self::Context) -> Self::Result {
        let gw = self.gateway.clone();
        Box::pin(async move {
            match ask_llm(gw, m.request, m.max_reasks, |s| {
                crate::agent::flexvln::verifier::parse(s).map_err(|e| e.to_string())
            })
            .await?
            {
                Ok(v) => Ok(v),
                Err(e) => Err(ModelError::Llm(e)),
            }
        })
    }
}
