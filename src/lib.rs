//! flexvln: run and evaluate the FlexVLN agent for Vision-and-Language Navigation.
//!
//! # Layout
//!
//! Layers, lowest first; each uses only the ones above it in this list.
//!
//! - [`datadir`], [`data`]: where the annotation data lives; `flexvln data fetch|check`.
//! - [`env`](mod@env): the *environment*: a scan's navigation graph ([`env::NavGraph`]),
//!   shortest paths, Matterport3D-simulator geometry and the paper's action phrases.
//! - [`benchmark`]: the *benchmark*: datasets as one [`benchmark::Episode`] type, the
//!   official metrics per episode and their aggregation, submission files and scoring.
//! - [`prompts`]: prompt files (`prompts/<role>/`), loaded, hashed and filled in.
//! - [`redact`]: text made safe to store and show (keys masked, control characters escaped);
//!   used by every layer that stores or prints untrusted text.
//! - [`llm`]: the LLM gateway only (client, rate limits, retries, cache, cost ledger, local
//!   engine, loopback mock). It knows nothing of episodes beyond an opaque tag per call.
//! - [`models`]: local models run with ort (the Object Locator's text embeddings).
//! - [`actors`] (the top-level `actors/` folder): every supervised actix actor: the gateway,
//!   one per episode, and the agents' model actors; `docs/architecture.md` draws the tree.
//! - [`agents`]: what walks an episode, behind the [`agents::Agent`] interface the episode
//!   actor drives. [`agents::flexvln`] is the FlexVLN agent, one room per paper component
//!   (`perception/`, `planner/`, `verifier/`, `followers/`, `locator/`: each with its prompt
//!   assembly, reply schema, parser and config section, and naming its actor), all asked
//!   through one call ([`agents::flexvln::ask`]); its `episode.rs` reads like Steps 1–5.
//!   [`agents::baseline`] holds the sanity baselines.
//! - [`run`]: the run layer: the experiment file (`extends` and the effective config),
//!   the run directory, the [`run::runtime::Runtime`] that starts and stops engines, gateway
//!   and agents, sessions, `eval`, `sweep`, `merge`, `perceive`.
//! - [`report`]: `flexvln report`: an HTML page and Markdown of run directories.
//!
//! The binary (`src/main.rs` and `src/cli/`, not part of this library) holds all the clap
//! code. Environment, agent and benchmark are kept apart as in habitat-lab: an agent never
//! reads the ground truth except through the oracle baseline, and metrics never run an agent.

pub mod agents;
pub mod benchmark;
pub mod data;
pub mod datadir;
pub mod env;
pub mod llm;
pub mod models;
pub mod prompts;
pub mod redact;
pub mod report;
pub mod run;

#[path = "../actors/mod.rs"]
pub mod actors;

/// The git revision this binary was built from (`build.rs`: `git rev-parse HEAD`, with
/// `-dirty` when tracked files differed from it), or `unknown` when it was built outside a
/// git checkout (a crates.io package). Run manifests record it: it says what code ran, not
/// what the working tree holds when the run starts.
pub const GIT_REVISION: &str = env!("FLEXVLN_GIT_REVISION");
