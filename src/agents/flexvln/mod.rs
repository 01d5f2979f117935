//! The FlexVLN agent, one room per paper component. A newcomer who wants to change a
//! component opens its folder and its prompt files (`prompts/<role>/`):
//!
//! - [`perception`] (Step 1): the observation of a viewpoint from the annotations, a
//!   precomputed file or a live MLLM over skybox views, and the current position. Actor:
//!   `actors/flexvln/perception.rs`.
//! - [`planner`] (Step 2): the six-part principle, the navigation history, the reply
//!   schema and the strict parser of Thought / Direction / Guidance or `Finished!`. No actor
//!   of its own: it holds nothing, so it asks the gateway actor directly.
//! - [`verifier`] (Step 3): the feasibility question (with the view's image when there is
//!   one), its schema and parser. Actor: `actors/flexvln/verifier.rs` (the MLLM).
//! - [`followers`] (Step 4): the trained models (features, ONNX, the HTTP protocol), the
//!   ensemble and the arbiter's multiple choice. Actors: `actors/flexvln/followers.rs`.
//! - [`locator`] (Step 5): the target phrase and the similarity ranking. Actor:
//!   `actors/flexvln/locator.rs`.
//!
//! Every LLM role is asked through one call, [`ask::Asker::ask`]. [`describe`] writes moves
//! as text (the planner's history and the arbiter's options); [`episode`] is the state
//! machine that reads like the paper's Steps 1–5; [`scripted`] answers every prompt with
//! rule-based replies (the mock server's `--flexvln`).

pub mod ask;
pub mod describe;
pub mod episode;
pub mod followers;
pub mod locator;
pub mod perception;
pub mod planner;
pub mod scripted;
pub mod verifier;

use actix::Addr;
use futures::future::LocalBoxFuture;
use std::collections::HashMap;
use std::path::PathBuf;
use std::sync::Arc;

use crate::actors::flexvln::locator::EmbedderFactory;
use crate::actors::flexvln::verifier::VerifierActor;
use crate::actors::gateway::LlmGatewayActor;
use crate::actors::supervision::{InjectPanic, Restarts};
use crate::agents::{Agent, EpisodeRecord};
use crate::benchmark::objects::ObjectIndex;
use crate::benchmark::Episode;
use crate::env::NavGraph;
use crate::llm::LlmConfig;
use crate::prompts::PromptSet;

use followers::{EnsembleMode, FollowerConfig};
use locator::{LocatorConfig, Ranker};
use perception::{PerceptionConfig, PerceptionSource, PositionMode};
use planner::PlannerConfig;
use verifier::VerifierConfig;

/// The moves a follower-only run (`run.mode = "follower"`) may make when `run.max_steps` is
/// unset: the cap every follower row was measured with.
pub const FOLLOWER_MAX_STEPS: usize = 30;

/// The agent's part of an experiment (built by the run layer from the experiment file).
#[derive(Debug, Clone)]
pub struct Settings {
    pub llm: LlmConfig,
    pub perception: PerceptionConfig,
    pub planner: PlannerConfig,
    pub verifier: VerifierConfig,
    pub follower: FollowerConfig,
    pub locator: LocatorConfig,
    /// `run.max_steps`: an extra cap on moves per episode (none: only the budgets).
    pub max_steps: Option<usize>,
    /// `run.seed`: seeds each episode's draws (the objects named in move descriptions).
    pub seed: u64,
    /// `run.mode = "follower"`: the followers alone on the instruction, no LLM.
    pub followers_only: bool,
}

impl Settings {
    /// The roles this agent calls an LLM for (`grounded`: the episodes end with the Object
    /// Locator: REVERIE, SOON).
    pub fn roles_needed(&self, grounded: bool) -> Vec<&'static str> {
        if self.followers_only {
            return Vec::new();
        }
        if self.planner.source == planner::PlannerSource::Oracle {
            // No planner, verifier, perception or target-phrase LLM: only an LLM arbiter
            // when the ensemble asks one.
            return match self.follower.ensemble {
                EnsembleMode::Arbiter => vec!["arbiter"],
                EnsembleMode::Summed => Vec::new(),
            };
        }
        let mut r = vec!["planner"];
        if self.verifier.enabled {
            r.push("verifier");
        }
        if self.follower.ensemble == EnsembleMode::Arbiter {
            r.push("arbiter");
        }
        let source = self.perception.source;
        if source == PerceptionSource::Vlm
            || (self.perception.position == PositionMode::Llm && source == PerceptionSource::Annotations)
        {
            r.push("perception");
        }
        if self.locator.ranker != Ranker::None && grounded {
            r.push("locator");
        }
        r
    }

    /// The prompt files (names under `prompts/`, without `.txt`) the roles of
    /// [`Settings::roles_needed`] read; `structured(role)`: the role's model answers in
    /// JSON-schema mode (then its `_json` variants are read). Checked before a run starts.
    pub fn prompts_needed(&self, reverie: bool, structured: impl Fn(&str) -> bool) -> Vec<String> {
        let mut out = Vec::new();
        for role in self.roles_needed(reverie) {
            let json = structured(role);
            let v = |n: &str| ask::variant(json, n);
            match role {
                "planner" => {
                    for n in planner::PRINCIPLE {
                        out.push(if n == "planner/output_requirements" {
                            v(n)
                        } else {
                            n.to_string()
                        });
                    }
                    out.push("planner/user".into());
                }
                "perception" if self.perception.source == PerceptionSource::Vlm => {
                    out.extend(perception::vlm::PROMPTS.iter().map(|n| n.to_string()));
                }
                "perception" => {
                    out.push(v("perception/position_system"));
                    out.push("perception/position_user".into());
                }
                other => {
                    out.push(v(&format!("{other}/system")));
                    out.push(format!("{other}/user"));
                }
            }
        }
        out
    }
}

impl Settings {
    /// Whether the locator ranks against the whole instruction (no LLM extracts the target):
    /// the followers alone, and the oracle planner (whose runs call no LLM but an arbiter).
    pub fn locator_without_llm(&self) -> bool {
        self.followers_only || self.planner.source == planner::PlannerSource::Oracle
    }
}

/// What the agent is started with for one run.
pub struct Parts {
    pub settings: Settings,
    pub prompts: PromptSet,
    pub graphs: Arc<HashMap<String, Arc<NavGraph>>>,
    pub objects: Arc<ObjectIndex>,
    /// The run's gateway (its supervised front, counting into the run's ledger).
    pub gateway: Addr<LlmGatewayActor>,
    pub precomputed: Option<Arc<perception::precomputed::PrecomputedObservations>>,
    pub embedder: Option<EmbedderFactory>,
    /// What the trained followers read (objects by heading, house regions), when any runs.
    pub follower_world: Option<Arc<followers::world::FollowerWorld>>,
    /// The house regions' scenes, with `perception.scenes = "regions"`.
    pub scenes: Option<Arc<perception::Scenes>>,
    /// Relative `onnx:` follower paths start here (the experiment file's directory).
    pub config_dir: PathBuf,
}

/// The FlexVLN agent of one run: its rooms, their actors, and what episodes share.
pub struct FlexVln {
    shared: Arc<Shared>,
}

/// Everything the episodes of a run share: read-only but the perception memos.
pub(crate) struct Shared {
    pub settings: Settings,
    pub graphs: Arc<HashMap<String, Arc<NavGraph>>>,
    pub objects: Arc<ObjectIndex>,
    pub asker: ask::Asker,
    pub gateway: Addr<LlmGatewayActor>,
    pub perception: perception::Perception,
    pub verifier: Addr<VerifierActor>,
    pub followers: followers::Ensemble,
    pub locator: locator::Locator,
}

impl FlexVln {
    /// Start the agent's model actors (in the current actix system). A follower model that
    /// cannot be loaded is an error before any episode runs.
    pub fn start(parts: Parts) -> Result<FlexVln, String> {
        let Parts {
            settings,
            prompts,
            graphs,
            objects,
            gateway,
            precomputed,
            embedder,
            follower_world,
            scenes,
            config_dir,
        } = parts;
        let followers = followers::Ensemble::start(
            &settings.follower,
            &config_dir,
            graphs.clone(),
            objects.clone(),
            follower_world,
        )?;
        let perception = perception::Perception::start(
            settings.perception.clone(),
            graphs.clone(),
            objects.clone(),
            precomputed,
            scenes,
        );
        let verifier = VerifierActor::start_supervised(gateway.clone());
        let locator = locator::Locator::start(settings.locator.clone(), embedder);
        let asker = ask::Asker::new(
            Arc::new(settings.llm.clone()),
            Arc::new(prompts),
            gateway.clone(),
            Some(verifier.clone()),
        );
        Ok(FlexVln {
            shared: Arc::new(Shared {
                settings,
                graphs,
                objects,
                asker,
                gateway,
                perception,
                verifier,
                followers,
                locator,
            }),
        })
    }
}

impl Agent for FlexVln {
    fn episode(&self, episode: Episode) -> LocalBoxFuture<'static, EpisodeRecord> {
        Box::pin(episode::run(self.shared.clone(), episode))
    }

    fn restarts(&self) -> LocalBoxFuture<'static, u32> {
        let s = self.shared.clone();
        Box::pin(async move {
            let mut n = s.perception.actor().send(Restarts).await.unwrap_or(0)
                + s.verifier.send(Restarts).await.unwrap_or(0)
                + s.followers.restarts().await;
            if let Some(l) = s.locator.actor() {
                n += l.send(Restarts).await.unwrap_or(0);
            }
            n + s
                .gateway
                .send(crate::actors::gateway::Status)
                .await
                .map(|st| st.restarts)
                .unwrap_or(0)
        })
    }

    fn inject_panics(&self) {
        let s = &self.shared;
        s.perception.actor().do_send(InjectPanic);
        s.followers.inject_panics();
        s.verifier.do_send(InjectPanic);
        if let Some(l) = s.locator.actor() {
            l.do_send(InjectPanic);
        }
        s.gateway.do_send(crate::actors::gateway::InjectPanic);
    }
}
