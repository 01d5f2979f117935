//! The NavGPT agent (Zhou, Hong and Wu, 2023, "NavGPT: Explicit Reasoning in
//! Vision-and-Language Navigation with Large Language Models"): a purely LLM-based agent,
//! the paper's LLM-planner-only baseline (Table I `*`, Table IV line i, Table XII). One LLM
//! picks every viewpoint itself; there is no verifier and no follower.
//!
//! # Layout
//!
//! - here: [`Settings`], [`Parts`] and [`NavGpt`], the [`Agent`] the episode actor drives.
//! - [`episode`]: the ReAct loop of one episode (perceive → Thought / Action → move →
//!   summarise the history → … until `stop` or the step limit → locate).
//! - [`observe`]: the observation NavGPT reads: the perception's four views with their
//!   scene, objects within 3 m and the navigable viewpoints in each (relative heading,
//!   distance).
//! - [`react`]: the ReAct role (`navgpt`): system principle, scratchpad, reply schema and
//!   the strict parser that refuses a viewpoint that is not navigable.
//! - [`summary`]: the history summariser role (`navgpt_summary`), or its template.
//! - [`scripted`]: rule-based replies to these prompts (the mock server's `--flexvln`).
//! - [`config`]: the experiment's `navgpt` table.
//! - prompts: `prompts/navgpt/` (hashed into the manifest and the cache key like every
//!   prompt).
//!
//! What it shares with FlexVLN, so that both agents see the same world and are graded the
//! same way: the perception room ([`crate::agents::flexvln::perception`]: the
//! `annotations`, `precomputed` and `vlm` sources, the current-position role and its
//! memos), the Object Locator ([`crate::agents::flexvln::locator`]) for REVERIE grounding,
//! and the one way of asking a role ([`crate::agents::flexvln::ask`]: model key, ledger
//! tag, structured mode, bounded re-asks). Its actors are those rooms' (perception,
//! locator) and the gateway's: its own roles hold nothing between calls, so they need none.

pub mod config;
pub mod episode;
pub mod observe;
pub mod react;
pub mod scripted;
pub mod summary;

pub use config::{HistoryMode, NavGptConfig};

use actix::Addr;
use futures::future::LocalBoxFuture;
use std::collections::HashMap;
use std::sync::Arc;

use crate::actors::flexvln::locator::EmbedderFactory;
use crate::actors::gateway::LlmGatewayActor;
use crate::actors::supervision::{InjectPanic, Restarts};
use crate::agents::flexvln::perception::precomputed::PrecomputedObservations;
use crate::agents::flexvln::perception::{self, PerceptionConfig, PerceptionSource, PositionMode};
use crate::agents::flexvln::{ask, locator};
use crate::agents::{Agent, EpisodeRecord};
use crate::benchmark::objects::ObjectIndex;
use crate::benchmark::Episode;
use crate::env::NavGraph;
use crate::llm::LlmConfig;
use crate::prompts::PromptSet;

/// The agent's part of an experiment (built by the run layer from the experiment file).
#[derive(Debug, Clone)]
pub struct Settings {
    pub llm: LlmConfig,
    pub perception: PerceptionConfig,
    pub locator: locator::LocatorConfig,
    pub navgpt: NavGptConfig,
    /// `run.max_steps`: an extra cap on moves per episode (none: only `navgpt.max_steps`).
    pub max_steps: Option<usize>,
}

impl Settings {
    /// The roles this agent calls an LLM for (`reverie`: the episodes have a target object).
    pub fn roles_needed(&self, reverie: bool) -> Vec<&'static str> {
        let mut r = vec![<react::Navigator as ask::Role>::NAME];
        if self.navgpt.history == HistoryMode::Llm {
            r.push(<summary::Summariser as ask::Role>::NAME);
        }
        let source = self.perception.source;
        if source == PerceptionSource::Vlm
            || (self.perception.position == PositionMode::Llm && source == PerceptionSource::Annotations)
        {
            r.push("perception");
        }
        if self.locator.ranker != locator::Ranker::None && reverie {
            r.push("locator");
        }
        r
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
    pub precomputed: Option<Arc<PrecomputedObservations>>,
    pub embedder: Option<EmbedderFactory>,
}

/// The NavGPT agent of one run.
pub struct NavGpt {
    shared: Arc<Shared>,
}

/// What the episodes of a run share: read-only but the perception memos.
pub(crate) struct Shared {
    pub settings: Settings,
    pub graphs: Arc<HashMap<String, Arc<NavGraph>>>,
    pub objects: Arc<ObjectIndex>,
    pub asker: ask::Asker,
    pub gateway: Addr<LlmGatewayActor>,
    pub perception: perception::Perception,
    pub locator: locator::Locator,
}

impl NavGpt {
    /// Start the agent's model actors (perception, locator) in the current actix system.
    pub fn start(parts: Parts) -> NavGpt {
        let Parts {
            settings,
            prompts,
            graphs,
            objects,
            gateway,
            precomputed,
            embedder,
        } = parts;
        let perception = perception::Perception::start(
            settings.perception.clone(),
            graphs.clone(),
            objects.clone(),
            precomputed,
            // NavGPT's observations keep their own form: no house-region scenes.
            None,
        );
        let locator = locator::Locator::start(settings.locator.clone(), embedder);
        let asker = ask::Asker::new(Arc::new(settings.llm.clone()), Arc::new(prompts), gateway.clone(), None);
        NavGpt {
            shared: Arc::new(Shared {
                settings,
                graphs,
                objects,
                asker,
                gateway,
                perception,
                locator,
            }),
        }
    }
}

impl Agent for NavGpt {
    fn episode(&self, episode: Episode) -> LocalBoxFuture<'static, EpisodeRecord> {
        Box::pin(episode::run(self.shared.clone(), episode))
    }

    fn restarts(&self) -> LocalBoxFuture<'static, u32> {
        let s = self.shared.clone();
        Box::pin(async move {
            let mut n = s.perception.actor().send(Restarts).await.unwrap_or(0);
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
        if let Some(l) = s.locator.actor() {
            l.do_send(InjectPanic);
        }
        s.gateway.do_send(crate::actors::gateway::InjectPanic);
    }
}
