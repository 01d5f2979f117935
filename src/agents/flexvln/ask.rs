//! The one way the FlexVLN agent asks a model for something: [`Asker::ask`] with a [`Role`].
//!
//! Every LLM role (the planner, the verifier, the arbiter, the locator's target phrase, the
//! perception's position and view descriptions) is a [`Role`]: its room assembles the
//! conversation from its prompt files ([`Role::question`]), names the reply schema of
//! structured mode ([`Role::schema`]) and reads the reply strictly ([`Role::parse`]). The
//! asker adds what every request has: the role's model key (`[llm.roles]`), the role name,
//! the episode's tag for the ledger, the schema when the role's model answers in
//! structured-output mode; then it asks with bounded re-asks and returns the parsed value.
//!
//! Who answers is the role's [`Via`]: the gateway actor, or the supervised MLLM verifier
//! actor in front of it (the design card's verifier actor). The call is the same either way.

use actix::Addr;
use std::sync::Arc;

use crate::actors::flexvln::verifier::{AskModel, VerifierActor};
use crate::actors::gateway::{chat, LlmGatewayActor};
use crate::actors::supervision::{ask_actor, ModelError};
use crate::llm::reask::{ask_parsed, AskError};
use crate::llm::structured::ReplySchema;
use crate::llm::{ChatRequest, LlmConfig, LlmError, Message};
use crate::prompts::{PromptError, PromptSet};

/// What a role sends: the conversation, and the hash of the prompt files it was made from
/// (part of the cache key, so an edited prompt never reuses old replies).
#[derive(Debug, Clone)]
pub struct Question {
    pub messages: Vec<Message>,
    pub prompt_hash: String,
    /// Distinguishes repeated samples of one request (the planner's call index).
    pub sample_index: u32,
}

impl Question {
    /// A system prompt and a user message.
    pub fn new(system: String, user: String, prompt_hash: String) -> Question {
        Question {
            messages: vec![Message::system(system), Message::user(user)],
            prompt_hash,
            sample_index: 0,
        }
    }

    /// The system prompt file `system` (its `_json` variant in structured mode) and the
    /// rendered `user` text of prompt `user_prompt`; the hash covers both files.
    pub fn from_files(
        prompts: &PromptSet,
        structured: bool,
        system: &str,
        user_prompt: &str,
        user: String,
    ) -> Result<Question, PromptError> {
        let system = variant(structured, system);
        Ok(Question::new(
            prompts.get(&system)?.text.clone(),
            user,
            prompts.hash_of(&[system.as_str(), user_prompt])?,
        ))
    }
}

/// Prompt `name`, or its `_json` variant when the role answers in structured mode.
pub fn variant(structured: bool, name: &str) -> String {
    if structured {
        format!("{name}_json")
    } else {
        name.to_string()
    }
}

/// Who answers a role's questions.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Via {
    /// The gateway actor (the supervised part of an LLM call that holds no state).
    Gateway,
    /// The MLLM verifier's supervised actor ([`VerifierActor`]), which asks the gateway.
    Verifier,
}

/// One LLM role of the agent.
pub trait Role: Clone + Send + Sync + 'static {
    /// Its key in `[llm.roles]`, its folder under `prompts/` and its tag in the ledger.
    const NAME: &'static str;
    /// What the role is asked about.
    type Input<'a>;
    /// What its reply says.
    type Output: Send + 'static;
    /// The conversation for `input`; `structured`: the role's model answers in JSON-schema
    /// mode (so the role uses its `_json` prompt variants).
    fn question(&self, prompts: &PromptSet, structured: bool, input: Self::Input<'_>) -> Result<Question, PromptError>;
    /// The reply schema of structured mode (`None`: the role never sends one).
    fn schema(&self) -> Option<ReplySchema>;
    /// Read a reply strictly; an `Err` says what was wrong, and the reply is asked again.
    fn parse(&self, reply: &str) -> Result<Self::Output, String>;
    /// How many times an unusable reply is asked again.
    fn max_reasks(&self) -> u32;
    /// Who answers.
    fn via(&self) -> Via {
        Via::Gateway
    }
}

/// Why a step of the agent could not go on (the episode ends with this as its error).
#[derive(Debug, thiserror::Error)]
pub enum Stop {
    #[error("{0}")]
    Prompt(#[from] PromptError),
    #[error("{0}")]
    Ask(#[from] AskError),
    #[error("{0}")]
    Model(#[from] ModelError),
    #[error("{0}")]
    Skybox(#[from] crate::agents::flexvln::perception::skybox::SkyboxError),
    #[error("no model for role `{0}`")]
    NoModel(&'static str),
    #[error("{0}")]
    Other(String),
}

impl Stop {
    /// The gateway's error, when it says the run cannot go on (bad key, no quota, budget).
    pub fn is_fatal(&self) -> bool {
        let llm: Option<&LlmError> = match self {
            Stop::Ask(AskError::Llm(l)) | Stop::Model(ModelError::Llm(AskError::Llm(l))) => Some(l),
            _ => None,
        };
        llm.is_some_and(LlmError::is_fatal)
    }
}

/// Asks the agent's roles on behalf of one episode (or of none: `flexvln perceive`).
#[derive(Clone)]
pub struct Asker {
    llm: Arc<LlmConfig>,
    prompts: Arc<PromptSet>,
    gateway: Addr<LlmGatewayActor>,
    verifier: Option<Addr<VerifierActor>>,
    /// The ledger's tag of every call (the episode id); the gateway never reads it.
    tag: Option<String>,
}

impl Asker {
    pub fn new(
        llm: Arc<LlmConfig>,
        prompts: Arc<PromptSet>,
        gateway: Addr<LlmGatewayActor>,
        verifier: Option<Addr<VerifierActor>>,
    ) -> Asker {
        Asker {
            llm,
            prompts,
            gateway,
            verifier,
            tag: None,
        }
    }

    /// The same asker, tagging its calls with `tag` (an episode id) in the ledger.
    pub fn tagged(&self, tag: &str) -> Asker {
        Asker {
            tag: Some(tag.to_string()),
            ..self.clone()
        }
    }

    pub fn prompts(&self) -> &PromptSet {
        &self.prompts
    }

    /// Whether `role`'s model answers in structured-output (JSON schema) mode.
    pub fn structured(&self, role: &str) -> bool {
        self.llm
            .model_for_role(role)
            .and_then(|k| self.llm.models.get(k))
            .is_some_and(|m| m.structured.is_on())
    }

    /// Ask `role` about `input`.
    pub async fn ask<R: Role>(&self, role: &R, input: R::Input<'_>) -> Result<R::Output, Stop> {
        let structured = self.structured(R::NAME);
        let q = role.question(&self.prompts, structured, input)?;
        let model = self.llm.model_for_role(R::NAME).ok_or(Stop::NoModel(R::NAME))?;
        let mut req = ChatRequest::new(model, R::NAME, q.messages);
        req.episode_id.clone_from(&self.tag);
        req.prompt_hash = Some(q.prompt_hash);
        req.sample_index = q.sample_index;
        if structured {
            req.schema = role.schema();
        }
        let max_reasks = role.max_reasks();
        match role.via() {
            Via::Gateway => {
                let gw = self.gateway.clone();
                let send = move |q| {
                    let gw = gw.clone();
                    async move { chat(&gw, q).await }
                };
                let (v, _) = ask_parsed(send, req, max_reasks, |s| role.parse(s)).await?;
                Ok(v)
            }
            Via::Verifier => {
                let verifier = self.verifier.as_ref().ok_or(Stop::NoModel(R::NAME))?;
                let r = role.clone();
                let parse: crate::actors::flexvln::verifier::Parser<R::Output> = Arc::new(move |s| r.parse(s));
                Ok(ask_actor(verifier, || AskModel {
                    request: req.clone(),
                    max_reasks,
                    parse: parse.clone(),
                })
                .await?)
            }
        }
    }
}
