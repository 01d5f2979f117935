//! [`Runtime`]: the one way a command starts and stops what its runs need. `eval`, `sweep`,
//! `perceive` and `llm bench` all go through it.
//!
//! 1. [`Runtime::start`] starts the local engines of the `spawn = true` models (outside any
//!    actix system: they are processes with their own supervisor thread).
//! 2. [`Runtime::block_on`] runs the command's work in a fresh actix system, with a
//!    [`Gateways`] handle: the gateway arbiter, where the one [`Gateway`] is built by the
//!    first front that starts, so its HTTP client and limiters stay on one runtime.
//!    [`Gateways::front`] starts a supervised [`LlmGatewayActor`] (a run's front counts into
//!    the run's ledger; a crashed front restarts with a new handle of the *same* gateway, so
//!    the limiters keep what they counted); [`Gateways::agent`] starts a run's agent with its
//!    model actors around its front. The arbiter stops when the work returns.
//! 3. [`Runtime::stop`] stops the engines and says how many crashes of theirs were recovered.

use actix::{Addr, Arbiter, ArbiterHandle};
use std::future::Future;
use std::path::PathBuf;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, OnceLock};

use super::prepare::PreparedRun;
use super::EvalError;
use crate::actors::gateway::{GatewayFactory, LlmGatewayActor, Status};
use crate::agents::flexvln::{FlexVln, Parts};
use crate::agents::navgpt::NavGpt;
use crate::agents::{Agent, AgentKind};
use crate::llm::cache::ResponseCache;
use crate::llm::config::ConfigError;
use crate::llm::engine::{EngineError, Engines};
use crate::llm::{Gateway, GatewayOptions, Ledger, LlmConfig, LlmError};
use crate::prompts::PromptSet;

/// What the runtime serves.
pub struct RuntimePlan {
    /// The gateway's models (for a session: the union of its runs'), retries and cache.
    pub llm: LlmConfig,
    pub cache: Arc<ResponseCache>,
    /// The ledger everything is counted into (`max_usd` is checked against it).
    pub spend: Arc<Ledger>,
    pub max_usd: Option<f64>,
    /// This process is one of N shards: local rate limits are divided by N.
    pub limit_share: Option<u32>,
    /// Where spawned engines write their logs.
    pub log_dir: PathBuf,
}

pub struct Runtime {
    plan: RuntimePlan,
    engines: Engines,
    in_flight: Arc<AtomicUsize>,
}

impl Runtime {
    /// Start the local engines the plan's models spawn.
    pub fn start(plan: RuntimePlan) -> Result<Runtime, EngineError> {
        let engines = Engines::start(&plan.llm, &plan.log_dir)?;
        Ok(Runtime {
            plan,
            engines,
            in_flight: Arc::new(AtomicUsize::new(0)),
        })
    }

    /// Run `work` in a fresh actix system (blocks until it returns).
    pub fn block_on<F, Fut, T>(&self, work: F) -> T
    where
        F: FnOnce(Gateways) -> Fut,
        Fut: Future<Output = T>,
    {
        let opts = GatewayOptions {
            max_usd: self.plan.max_usd,
            in_flight: Some(self.in_flight.clone()),
            limit_share: self.plan.limit_share,
            engines: self.engines.clone(),
        };
        let (llm, cache, spend) = (self.plan.llm.clone(), self.plan.cache.clone(), self.plan.spend.clone());
        let in_flight = self.in_flight.clone();
        actix::System::new().block_on(async move {
            let arbiter = Arbiter::new();
            // Built once, on the gateway arbiter, by the first front that starts.
            let core: Arc<OnceLock<Result<Gateway, LlmError>>> = Arc::new(OnceLock::new());
            let c = core.clone();
            let build: GatewayFactory = Arc::new(move || {
                c.get_or_init(|| Gateway::build(&llm, cache.clone(), spend.clone(), &opts))
                    .clone()
            });
            let gateways = Gateways {
                arbiter: arbiter.handle(),
                core,
                build,
                in_flight,
            };
            let out = work(gateways).await;
            arbiter.stop();
            out
        })
    }

    /// Stop the engines; returns how many of their crashes were recovered.
    pub fn stop(self) -> u32 {
        let n = self.engines.restarts();
        self.engines.stop();
        n
    }
}

/// The gateway arbiter of a running [`Runtime`].
#[derive(Clone)]
pub struct Gateways {
    arbiter: ArbiterHandle,
    core: Arc<OnceLock<Result<Gateway, LlmError>>>,
    build: GatewayFactory,
    in_flight: Arc<AtomicUsize>,
}

impl Gateways {
    /// Calls in flight at the provider now.
    pub fn in_flight(&self) -> usize {
        self.in_flight.load(Ordering::Relaxed)
    }

    /// A supervised front of the gateway: a run's (counting into `ledger`, stopped by
    /// `max_usd`), or, with `None`, the gateway itself. The gateway is built when the first
    /// front starts: a configuration error is returned here.
    pub async fn front(&self, run: Option<(Arc<Ledger>, Option<f64>)>) -> Result<Addr<LlmGatewayActor>, LlmError> {
        let factory: GatewayFactory = match run {
            Some((ledger, max_usd)) => {
                let build = self.build.clone();
                Arc::new(move || build().map(|g| g.for_run(ledger.clone(), max_usd)))
            }
            None => self.build.clone(),
        };
        let front = LlmGatewayActor::start_supervised_in(&self.arbiter, factory);
        let _ = front.send(Status).await;
        match self.core.get() {
            Some(Err(e)) => Err(e.clone()),
            _ => Ok(front),
        }
    }

    /// Start `run`'s agent (the experiment's `agent`): its gateway front and its model
    /// actors (in the current actix system). A follower that cannot be loaded is an error
    /// naming `follower.models`.
    pub async fn agent(
        &self,
        run: &PreparedRun,
        prompts: &PromptSet,
    ) -> Result<(Arc<dyn Agent>, Addr<LlmGatewayActor>), EvalError> {
        let front = self.front(Some((run.ledger.clone(), run.max_usd))).await?;
        let config_dir = run
            .config_path
            .parent()
            .unwrap_or(std::path::Path::new("."))
            .to_path_buf();
        let graphs = Arc::new(run.scoring.graphs.clone());
        let agent: Arc<dyn Agent> = match run.config.agent() {
            AgentKind::Flexvln => Arc::new(
                FlexVln::start(Parts {
                    settings: run.config.flexvln(),
                    prompts: prompts.clone(),
                    graphs,
                    objects: run.objects.clone(),
                    gateway: front.clone(),
                    precomputed: run.precomputed.clone(),
                    embedder: run.embedder.clone(),
                    follower_world: run.follower_world.clone(),
                    scenes: run.scenes.clone(),
                    config_dir,
                })
                .map_err(|e| {
                    EvalError::Config(ConfigError::Field {
                        path: run.config_path.clone(),
                        field: "follower.models".into(),
                        expected: e,
                    })
                })?,
            ),
            AgentKind::Navgpt => Arc::new(NavGpt::start(crate::agents::navgpt::Parts {
                settings: run.config.navgpt(),
                prompts: prompts.clone(),
                graphs,
                objects: run.objects.clone(),
                gateway: front.clone(),
                precomputed: run.precomputed.clone(),
                embedder: run.embedder.clone(),
            })),
        };
        Ok((agent, front))
    }
}
