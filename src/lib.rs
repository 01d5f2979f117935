//! flexvln: run and evaluate the FlexVLN agent for Vision-and-Language Navigation.
//!
//! # Layout
//!
//! - [`datadir`]: where the annotation data lives (`--data-dir`, `FLEXVLN_DATA`, ...).
//! - [`data`]: `flexvln data fetch|check`: download the public annotations from upstream,
//!   verify them against the SHA-256 sums kept in the repo, report what is missing.
//! - [`env`](mod@env): the *environment*: a scan's navigation graph ([`env::NavGraph`]), all-pairs
//!   shortest paths, Matterport3D-simulator geometry and the paper's action phrases.
//! - [`benchmark`]: the *benchmark*: datasets loaded into one [`benchmark::Episode`] type,
//!   the official metrics per episode and their aggregation, submission files and scoring.
//! - [`agent`]: agents that produce trajectories: the sanity baselines (shortest-path
//!   oracle, seeded random walk) and the FlexVLN agent's text layer (observations, move
//!   descriptions, strict parsers of the models' answers).
//! - [`llm`]: the LLM gateway every model call goes through (rate limits, retries, cache,
//!   cost ledger) and a loopback OpenAI-compatible mock server.
//! - [`follower`]: the trained instruction followers (features shared by training and
//!   inference, ONNX models, training roll-outs, the HTTP protocol for external models).
//! - [`models`]: local models run with ort (the Object Locator's text embeddings).
//! - [`perception`]: turning MP3D skybox images into the agent's four views.
//! - [`prompts`]: prompt files, loaded, hashed and filled in.
//! - [`redact`]: text made safe to store and show (keys masked, control characters escaped).
//! - [`report`]: `flexvln report`: an HTML page and Markdown of run directories (metric
//!   tables like the paper's, cost, latency, failure reasons, trajectory plots).
//! - [`actors`]: the supervised actix actors (pulled in from `actors/`): the LLM gateway,
//!   the episodes and every model (perception, planner, verifier, followers, locator).
//!
//! Environment, agent and benchmark are kept apart as in habitat-lab: an agent never reads
//! the ground truth except through the oracle baseline, and metrics never run an agent.

pub mod agent;
pub mod benchmark;
pub mod data;
pub mod datadir;
pub mod env;
pub mod follower;
pub mod llm;
pub mod models;
pub mod perception;
pub mod pipeline;
pub mod prompts;
pub mod redact;
pub mod report;

#[path = "../actors/mod.rs"]
pub mod actors;

/// The git revision this binary was built from (`build.rs`: `git rev-parse HEAD`, with
/// `-dirty` when tracked files differed from it), or `unknown` when it was built outside a
/// git checkout (a crates.io package). Run manifests record it: it says what code ran, not
/// what the working tree holds when the run starts.
pub const GIT_REVISION: &str = env!("FLEXVLN_GIT_REVISION");
