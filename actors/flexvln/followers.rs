//! The follower actors of Step 4, one per follower model (the design card's "each follower
//! model" actors), one kind per way a model runs. The room around them is
//! [`crate::agents::flexvln::followers`] (features, models, protocol, ensemble, arbiter).
//!
//! - [`FollowerActor`]: an in-process model that is cheap (the keyword heuristics), on the
//!   system arbiter.
//! - [`OnnxFollowerActor`]: a trained ONNX model on a `SyncArbiter` of `workers` threads, one
//!   ONNX Runtime session each, so inference never blocks the episodes' event loop. A
//!   SyncArbiter's queue is unbounded, so [`FollowerHandle`] puts a semaphore of `queue`
//!   permits in front of it. A SyncArbiter thread that panics is never replaced, so the
//!   worker never lets a panic out: it catches it, reloads its model from the factory (what a
//!   supervisor restart would do), counts the restart and answers `Crashed`; the caller
//!   retries.
//! - [`HttpFollowerActor`]: a model behind the protocol of [`crate::agents::flexvln::followers::http`],
//!   supervised like the other async actors.
//!
//! [`FollowerHandle`] hides the difference from the ensemble.

use actix::prelude::*;
use std::collections::HashMap;
use std::panic::AssertUnwindSafe;
use std::sync::atomic::{AtomicU32, Ordering};
use std::sync::Arc;
use std::time::Duration;

use crate::actors::supervision::{ask_actor, guarded_async, supervised_basics, InjectPanic, ModelError, Restarts};
use crate::agents::flexvln::followers::ensemble::{Follower, FollowerInput, Proposal};
use crate::agents::flexvln::followers::features::TextKind;
use crate::agents::flexvln::followers::http::{HttpFollowerClient, StepAt};
use crate::benchmark::objects::ObjectIndex;
use crate::env::{NavGraph, NodeIx};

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
    /// A dataset instruction (follower-only runs) or the planner's guidance.
    pub kind: TextKind,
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
            propose_step(model.as_mut(), &graphs, &m, &|g, n| {
                objects.visible_names(&m.scan, g.id(n))
            })
        })) {
            Ok(r) => r,
            Err(_) => {
                ctx.stop();
                Err(ModelError::Crashed("follower"))
            }
        }
    }
}

/// One step of `model` for `m`, on the graph of `m.scan` (an error if the run has none);
/// `objects_at` names the objects near a viewpoint of that graph.
fn propose_step(
    model: &mut dyn Follower,
    graphs: &HashMap<String, Arc<NavGraph>>,
    m: &Follow,
    objects_at: &dyn Fn(&NavGraph, NodeIx) -> Vec<String>,
) -> Result<Proposal, ModelError> {
    let g = graphs
        .get(&m.scan)
        .ok_or_else(|| ModelError::Failed(format!("no graph for scan {}", m.scan)))?;
    let objects_at = |n: NodeIx| objects_at(g, n);
    let input = FollowerInput {
        scan: &m.scan,
        graph: g,
        current: m.current,
        heading: m.heading,
        guidance: &m.guidance,
        guidance_start: m.guidance_start,
        kind: m.kind,
        moves: m.moves,
        visited: &m.visited,
        objects_at: &objects_at,
    };
    model.propose(&input).map_err(ModelError::Failed)
}

supervised_basics!(FollowerActor, "follower");

// ---------------------------------------------------------------------------------------

/// Builds a model for one worker; called at start and after every crash.
pub type OnnxFactory = Arc<dyn Fn() -> Result<Box<dyn Follower>, String> + Send + Sync>;

pub struct OnnxFollowerActor {
    factory: OnnxFactory,
    model: Result<Box<dyn Follower>, String>,
    graphs: Arc<HashMap<String, Arc<NavGraph>>>,
    /// Shared by the pool's workers.
    restarts: Arc<AtomicU32>,
}

impl Actor for OnnxFollowerActor {
    type Context = SyncContext<Self>;
}

impl OnnxFollowerActor {
    /// Start `workers` threads, each loading its own session.
    pub fn start_pool(
        workers: usize,
        factory: OnnxFactory,
        graphs: Arc<HashMap<String, Arc<NavGraph>>>,
    ) -> (Addr<OnnxFollowerActor>, Arc<AtomicU32>) {
        let restarts = Arc::new(AtomicU32::new(0));
        let r = restarts.clone();
        let addr = SyncArbiter::start(workers.max(1), move || OnnxFollowerActor {
            model: factory(),
            factory: factory.clone(),
            graphs: graphs.clone(),
            restarts: r.clone(),
        });
        (addr, restarts)
    }

    fn crashed(&mut self) -> ModelError {
        tracing::error!("ONNX follower worker panicked; reloading its model");
        self.restarts.fetch_add(1, Ordering::Relaxed);
        self.model = (self.factory)();
        ModelError::Crashed("follower")
    }
}

impl Handler<Follow> for OnnxFollowerActor {
    type Result = Result<Proposal, ModelError>;
    fn handle(&mut self, m: Follow, _: &mut Self::Context) -> Self::Result {
        let graphs = self.graphs.clone();
        let model = match &mut self.model {
            Ok(model) => model,
            Err(e) => return Err(ModelError::Failed(e.clone())),
        };
        let r = std::panic::catch_unwind(AssertUnwindSafe(|| {
            propose_step(model.as_mut(), &graphs, &m, &|_, _| Vec::new())
        }));
        r.unwrap_or_else(|_| Err(self.crashed()))
    }
}

impl Handler<InjectPanic> for OnnxFollowerActor {
    type Result = ();
    fn handle(&mut self, _: InjectPanic, _: &mut Self::Context) {
        let r = std::panic::catch_unwind(|| panic!("injected panic (crash test)"));
        if r.is_err() {
            let _ = self.crashed();
        }
    }
}

// ---------------------------------------------------------------------------------------

pub struct HttpFollowerActor {
    url: String,
    timeout: Duration,
    client: Option<Arc<HttpFollowerClient>>,
    graphs: Arc<HashMap<String, Arc<NavGraph>>>,
    restarts: u32,
}

impl HttpFollowerActor {
    pub fn start_supervised(
        url: String,
        timeout: Duration,
        graphs: Arc<HashMap<String, Arc<NavGraph>>>,
    ) -> Addr<HttpFollowerActor> {
        Supervisor::start(move |_| HttpFollowerActor {
            url,
            timeout,
            client: None,
            graphs,
            restarts: 0,
        })
    }
}

impl Actor for HttpFollowerActor {
    type Context = Context<Self>;
    fn started(&mut self, ctx: &mut Self::Context) {
        ctx.set_mailbox_capacity(4096);
        // The client belongs to this actor's arbiter (never shared across runtimes).
        self.client = HttpFollowerClient::new(&self.url, self.timeout).ok().map(Arc::new);
    }
}

impl Supervised for HttpFollowerActor {
    fn restarting(&mut self, _: &mut Self::Context) {
        self.restarts += 1;
        // Sessions of the old client are forgotten; episodes open new ones.
        self.client = None;
    }
}

impl Handler<Follow> for HttpFollowerActor {
    type Result = ResponseActFuture<Self, Result<Proposal, ModelError>>;
    fn handle(&mut self, m: Follow, _: &mut Self::Context) -> Self::Result {
        let client = self.client.clone();
        let graph = self.graphs.get(&m.scan).cloned();
        let url = self.url.clone();
        guarded_async("HTTP follower", async move {
            let client = client.ok_or_else(|| ModelError::Failed(format!("follower {url}: no HTTP client")))?;
            let g = graph.ok_or_else(|| ModelError::Failed(format!("no graph for scan {}", m.scan)))?;
            let start = m.visited.first().copied().unwrap_or(m.current);
            let at = StepAt {
                scan: &m.scan,
                graph: &g,
                start,
                current: m.current,
                heading: m.heading,
                instruction: &m.guidance,
                guidance_start: m.guidance_start,
                kind: m.kind,
                guidance_index: m.guidance_index,
                keep_map: m.keep_map,
                moves: m.moves,
            };
            client.step(&m.episode, &at).await.map_err(ModelError::Failed)
        })
    }
}

/// The episode is over: close its remote session.
#[derive(Message, Clone)]
#[rtype(result = "()")]
pub struct EndEpisode {
    pub episode: String,
}

impl Handler<EndEpisode> for HttpFollowerActor {
    type Result = ResponseActFuture<Self, ()>;
    fn handle(&mut self, m: EndEpisode, _: &mut Self::Context) -> Self::Result {
        let client = self.client.clone();
        let closed = guarded_async::<Self, ()>("HTTP follower", async move {
            if let Some(c) = client {
                if let Err(e) = c.end(&m.episode).await {
                    tracing::warn!("{e}");
                }
            }
            Ok(())
        });
        Box::pin(closed.map(|_, _, _| ()))
    }
}

impl Handler<InjectPanic> for HttpFollowerActor {
    type Result = ();
    fn handle(&mut self, _: InjectPanic, ctx: &mut Self::Context) {
        // As the other async actors: a panic in a handler becomes a stop and a restart.
        if std::panic::catch_unwind(|| panic!("injected panic (crash test)")).is_err() {
            ctx.stop();
        }
    }
}

impl Handler<Restarts> for HttpFollowerActor {
    type Result = u32;
    fn handle(&mut self, _: Restarts, _: &mut Self::Context) -> u32 {
        self.restarts
    }
}

// ---------------------------------------------------------------------------------------

/// One follower of the ensemble, however it runs.
#[derive(Clone)]
pub enum FollowerHandle {
    Local(Addr<FollowerActor>),
    Onnx {
        addr: Addr<OnnxFollowerActor>,
        queue: Arc<tokio::sync::Semaphore>,
        restarts: Arc<AtomicU32>,
    },
    Http(Addr<HttpFollowerActor>),
}

impl FollowerHandle {
    /// This step's proposal (retried while the actor restarts after a crash).
    pub async fn follow(&self, m: &Follow) -> Result<Proposal, ModelError> {
        match self {
            FollowerHandle::Local(a) => ask_actor(a, || m.clone()).await,
            FollowerHandle::Onnx { addr, queue, .. } => {
                let _permit = queue
                    .acquire()
                    .await
                    .map_err(|_| ModelError::Failed("follower queue closed".into()))?;
                ask_actor(addr, || m.clone()).await
            }
            FollowerHandle::Http(a) => ask_actor(a, || m.clone()).await,
        }
    }

    pub fn end_episode(&self, episode: &str) {
        if let FollowerHandle::Http(a) = self {
            a.do_send(EndEpisode {
                episode: episode.to_string(),
            });
        }
    }

    pub fn inject_panic(&self) {
        match self {
            FollowerHandle::Local(a) => a.do_send(InjectPanic),
            FollowerHandle::Onnx { addr, .. } => addr.do_send(InjectPanic),
            FollowerHandle::Http(a) => a.do_send(InjectPanic),
        }
    }

    pub async fn restarts(&self) -> u32 {
        match self {
            FollowerHandle::Local(a) => a.send(Restarts).await.unwrap_or(0),
            FollowerHandle::Onnx { restarts, .. } => restarts.load(Ordering::Relaxed),
            FollowerHandle::Http(a) => a.send(Restarts).await.unwrap_or(0),
        }
    }
}

/// Start the followers an experiment names, in order. Model files are loaded once here so
/// that a missing or mismatched model is an error before any episode runs. `world` is what
/// the trained models read; `config_dir` resolves relative `onnx:` paths.
pub fn start_followers(
    cfg: &crate::agents::flexvln::followers::FollowerConfig,
    config_dir: &std::path::Path,
    graphs: Arc<HashMap<String, Arc<NavGraph>>>,
    objects: Arc<ObjectIndex>,
    world: Option<Arc<crate::agents::flexvln::followers::world::FollowerWorld>>,
) -> Result<Vec<FollowerHandle>, String> {
    use crate::agents::flexvln::followers::ensemble::KeywordFollower;
    use crate::agents::flexvln::followers::model::{followers_root, FollowerModel, OnnxFollower};
    use crate::agents::flexvln::followers::spec::{FollowerSpec, KEYWORD};
    let mut out = Vec::new();
    for spec in &cfg.models {
        let dir = match spec {
            FollowerSpec::Builtin(name) if KEYWORD.contains(&name.as_str()) => {
                let preset = KeywordFollower::presets()
                    .into_iter()
                    .find(|p| &p.name == name)
                    .ok_or_else(|| format!("no keyword preset {name}"))?;
                let factory: FollowerFactory = Arc::new(move || Box::new(preset.clone()) as Box<dyn Follower>);
                out.push(FollowerHandle::Local(FollowerActor::start_supervised(
                    factory,
                    graphs.clone(),
                    objects.clone(),
                )));
                continue;
            }
            FollowerSpec::Http(url) => {
                out.push(FollowerHandle::Http(HttpFollowerActor::start_supervised(
                    url.clone(),
                    Duration::from_secs(cfg.http_timeout_s),
                    graphs.clone(),
                )));
                continue;
            }
            FollowerSpec::Builtin(name) => followers_root().join(name),
            FollowerSpec::Onnx(p) if p.is_relative() => config_dir.join(p),
            FollowerSpec::Onnx(p) => p.clone(),
        };
        let world = world
            .clone()
            .ok_or("trained followers need the follower world (objects and regions)")?;
        let first = FollowerModel::load(&dir).map_err(|e| format!("follower `{spec}`: {e}"))?;
        let label = spec.label();
        let slot = Arc::new(std::sync::Mutex::new(Some(first)));
        let factory: OnnxFactory = Arc::new(move || {
            // The first worker takes the model loaded above; the others (and restarts) load.
            let model = match slot.lock().unwrap_or_else(|p| p.into_inner()).take() {
                Some(m) => m,
                None => FollowerModel::load(&dir).map_err(|e| e.to_string())?,
            };
            Ok(Box::new(OnnxFollower::new(label.clone(), model, world.clone())) as Box<dyn Follower>)
        });
        let (addr, restarts) = OnnxFollowerActor::start_pool(cfg.workers, factory, graphs.clone());
        out.push(FollowerHandle::Onnx {
            addr,
            queue: Arc::new(tokio::sync::Semaphore::new(cfg.queue)),
            restarts,
        });
    }
    Ok(out)
}
