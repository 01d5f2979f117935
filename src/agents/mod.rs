//! Agents: what produces trajectories.
//!
//! - [`Agent`]: the interface the episode actor ([`crate::actors::episode::EpisodeActor`])
//!   drives: one episode in, one [`EpisodeRecord`] out. An agent owns its rooms and their
//!   model actors; the run layer ([`crate::run`]) starts it for a run and hands it episodes.
//! - [`flexvln`]: the FlexVLN agent (Steps 1–5, one room per paper component).
//! - [`navgpt`]: the NavGPT baseline (Zhou et al., 2023): one LLM reasons in a ReAct loop
//!   over the same perception and picks the next viewpoint itself, a second call summarises
//!   the history; the FlexVLN locator grounds REVERIE targets. The worked example of
//!   docs/agents.md.
//! - [`baseline`]: the sanity baselines of `flexvln baseline` (shortest-path oracle, seeded
//!   random walk), which write submissions directly and need no actors.
//! - [`record`]: the episode record every agent writes (`episodes.jsonl`).
//!
//! A further agent goes in its own folder beside `flexvln/` and `navgpt/`, implements
//! [`Agent`], gets a variant of [`AgentKind`] (the experiment's `agent` key) and a branch in
//! the run layer's `Gateways::agent`: docs/agents.md walks through it with NavGPT.

pub mod baseline;
pub mod flexvln;
pub mod navgpt;
pub mod record;

pub use baseline::{BaselineAgent, BaselineError};
pub use record::{EndReason, EpisodeRecord, MoveRecord, PlanRecord, StepRecord};

use futures::future::LocalBoxFuture;

use crate::benchmark::Episode;

/// An agent started for one run: its rooms, their model actors and whatever they share
/// across the run's episodes (memos). Runs inside the run's actix system.
pub trait Agent: Send + Sync {
    /// Walk one episode to its record. Never fails: an error ends the episode with a reason
    /// ([`EndReason::Error`], or [`EndReason::Fatal`] when the whole run must stop).
    fn episode(&self, episode: Episode) -> LocalBoxFuture<'static, EpisodeRecord>;
    /// Restarts of the agent's supervised model actors so far (the run summary counts them).
    fn restarts(&self) -> LocalBoxFuture<'static, u32>;
    /// Crash test: make each of the agent's model actors panic once.
    fn inject_panics(&self);
}

/// Which agent an experiment runs (`agent = "..."`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum AgentKind {
    /// FlexVLN (the default): planner, verifier, followers, locator.
    #[default]
    Flexvln,
    /// NavGPT: the LLM picks every viewpoint itself in a ReAct loop.
    Navgpt,
}

impl AgentKind {
    pub const ALL: [AgentKind; 2] = [AgentKind::Flexvln, AgentKind::Navgpt];

    /// Whether this is the default agent (FlexVLN).
    pub fn is_default(&self) -> bool {
        *self == AgentKind::default()
    }

    /// The name in experiment files, manifests and reports.
    pub fn name(self) -> &'static str {
        match self {
            AgentKind::Flexvln => "flexvln",
            AgentKind::Navgpt => "navgpt",
        }
    }

    /// Whether the agent reads prompt `name` (`planner/role`): a run's manifest records the
    /// hashes of those only. FlexVLN reads every folder but the other agents' own; NavGPT its
    /// own and the rooms it shares with FlexVLN (perception, locator).
    pub fn reads_prompt(self, name: &str) -> bool {
        let folder = name.split('/').next().unwrap_or("");
        match self {
            AgentKind::Flexvln => folder != "navgpt",
            AgentKind::Navgpt => matches!(folder, "navgpt" | "perception" | "locator"),
        }
    }
}

impl std::fmt::Display for AgentKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for AgentKind {
    type Err = String;
    fn from_str(s: &str) -> Result<AgentKind, String> {
        AgentKind::ALL.into_iter().find(|k| k.name() == s).ok_or_else(|| {
            let names: Vec<String> = AgentKind::ALL.iter().map(|k| format!("\"{k}\"")).collect();
            format!("one of {}, found \"{s}\"", names.join(", "))
        })
    }
}

/// The rule-based replies of every agent's prompts (the mock server's `--flexvln`): each
/// agent's `scripted` module recognises its own prompts by their system message.
pub fn scripted_reply(body: &serde_json::Value) -> String {
    navgpt::scripted::reply(body).unwrap_or_else(|| flexvln::scripted::reply(body))
}
