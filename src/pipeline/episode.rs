//! One episode of FlexVLN, as an async state machine:
//! Step 1 perceive → Step 2 plan → Step 3 verify (infeasible: back to 2 with the reason) →
//! Step 4 follow (≤ `max_moves` moves; ensemble agreement or arbitration) → 1 … until the
//! planner says `Finished!` or a budget runs out → Step 5 locate the target object.
//!
//! Every model call goes through the gateway actor; every outcome (success, budget, error)
//! ends in one [`EpisodeRecord`].
//!
//! A role whose model has `structured` on is asked with the `_json` variant of its system
//! prompt (`planner/output_requirements_json`, `verifier/system_json`, ...) and the role's
//! reply schema (see [`crate::llm::structured`]); its replies go through the same parsers.

use actix::Addr;
use rand::SeedableRng;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::sync::{Arc, Mutex};

use crate::actors::followers::{EndEpisode, FollowerHandle};
use crate::actors::gateway::{Chat, LlmGatewayActor};
use crate::actors::models::{
    ask_actor, EmbedderFactory, EnsembleActor, Follow, LocatorActor, ModelError, Perceive, PerceptionActor, Plan,
    PlannerActor, Propose, Rank, VerifierActor, Verify,
};
use crate::agent::baseline::episode_rng;
use crate::agent::flexvln::describe::{self, MoveText, Surroundings};
use crate::agent::flexvln::follower::{decide, summed, Choice, Decision, Proposal};
use crate::agent::flexvln::observation::{self, Observation};
use crate::agent::flexvln::planner::PlannerOutput;
use crate::agent::flexvln::precomputed::{bucket, PrecomputedObservations};
use crate::agent::flexvln::{arbiter, locator};
use crate::benchmark::objects::ObjectIndex;
use crate::benchmark::submission::{Entry, Step};
use crate::benchmark::{DatasetKind, Episode};
use crate::env::geometry::{self, Sector};
use crate::env::{NavGraph, NodeIx};
use crate::llm::reask::{ask_parsed, AskError};
use crate::llm::{ChatReply, ChatRequest, ExperimentConfig, LlmError, Message};
use crate::pipeline::config::PerceptionSource;
use crate::pipeline::config::{EnsembleMode, HistoryMode, PositionMode, Ranker, RunMode};
use crate::pipeline::vlm::{self, VlmInputs, VlmView};
use crate::prompts::{PromptError, PromptSet};

/// The planner's six-part system principle, in order.
pub const PRINCIPLE: [&str; 6] = [
    "planner/role",
    "planner/objective",
    "planner/input_definitions",
    "planner/output_requirements",
    "planner/abilities",
    "planner/constraints",
];

/// Everything episodes share: read-only after construction except the position memo.
pub struct PipelineContext {
    pub config: ExperimentConfig,
    pub prompts: PromptSet,
    pub graphs: Arc<HashMap<String, Arc<NavGraph>>>,
    pub objects: Arc<ObjectIndex>,
    pub models: ModelActors,
    /// Current position per (scan, viewpoint), inferred once per run.
    positions: Mutex<HashMap<(String, String), String>>,
    /// `vlm` perceptions per (scan, viewpoint, heading bucket).
    vlm: Mutex<HashMap<(String, String, u16), Arc<VlmView>>>,
}

/// The supervised actors the episodes call.
#[derive(Clone)]
pub struct ModelActors {
    pub gateway: Addr<LlmGatewayActor>,
    pub perception: Addr<PerceptionActor>,
    pub followers: Vec<FollowerHandle>,
    pub ensemble: Addr<EnsembleActor>,
    pub locator: Option<Addr<LocatorActor>>,
    pub planner: Addr<PlannerActor>,
    pub verifier: Addr<VerifierActor>,
}

impl ModelActors {
    /// Start the model actors (in the current actix system) around the given followers
    /// (see [`crate::actors::followers::start_followers`]); the locator is started only
    /// when `embedder` is given.
    pub fn start(
        gateway: Addr<LlmGatewayActor>,
        graphs: Arc<HashMap<String, Arc<NavGraph>>>,
        objects: Arc<ObjectIndex>,
        precomputed: Option<Arc<PrecomputedObservations>>,
        embedder: Option<EmbedderFactory>,
        followers: Vec<FollowerHandle>,
    ) -> ModelActors {
        let perception = PerceptionActor::start_supervised(graphs.clone(), objects.clone(), precomputed);
        let ensemble = EnsembleActor::start_supervised(followers.clone());
        let locator = embedder.map(LocatorActor::start_supervised);
        let planner = PlannerActor::start_supervised(gateway.clone());
        let verifier = VerifierActor::start_supervised(gateway.clone());
        ModelActors {
            gateway,
            perception,
            followers,
            ensemble,
            locator,
            planner,
            verifier,
        }
    }
}

impl PipelineContext {
    pub fn new(
        config: ExperimentConfig,
        prompts: PromptSet,
        graphs: Arc<HashMap<String, Arc<NavGraph>>>,
        objects: Arc<ObjectIndex>,
        models: ModelActors,
    ) -> PipelineContext {
        PipelineContext {
            config,
            prompts,
            graphs,
            objects,
            models,
            positions: Mutex::new(HashMap::new()),
            vlm: Mutex::new(HashMap::new()),
        }
    }
}

/// A move made while following a guidance.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct MoveRecord {
    pub to: String,
    pub text: String,
    /// `agreement`, `arbiter` or `summed`.
    pub decided_by: String,
}

/// One planner step with what came of it.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct PlanRecord {
    pub thought: String,
    pub direction: String,
    pub guidance: String,
    pub feasible: Option<bool>,
    pub verdict_reason: Option<String>,
    pub moves: Vec<MoveRecord>,
    /// The followers chose to stop before `max_moves`.
    pub stopped: bool,
}

/// The result of one episode, whatever the outcome.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct EpisodeRecord {
    pub instr_id: String,
    pub scan: String,
    pub instruction: String,
    pub trajectory: Vec<Step>,
    pub plans: Vec<PlanRecord>,
    pub planner_calls: u32,
    pub arbitrations: u32,
    /// `finished`, `planner_budget`, `step_cap`, `fatal` or `error`.
    pub end_reason: String,
    pub error: Option<String>,
    pub target_phrase: Option<String>,
    pub pred_obj_id: Option<String>,
    /// This episode's LLM calls, paid tokens and cost (from the ledger).
    #[serde(default)]
    pub llm_calls: u64,
    #[serde(default)]
    pub tokens: u64,
    #[serde(default)]
    pub cost_usd: f64,
    /// Seconds from the episode's start to its record (waits for shared models included).
    #[serde(default)]
    pub elapsed_s: f64,
}

impl EpisodeRecord {
    /// The record of an episode that has not moved yet.
    pub fn new(ep: &Episode) -> EpisodeRecord {
        EpisodeRecord {
            instr_id: ep.instr_id.clone(),
            scan: ep.scan.clone(),
            instruction: ep.instruction.clone(),
            trajectory: vec![Step {
                viewpoint: ep.start.clone(),
                heading: ep.heading,
                elevation: 0.0,
            }],
            plans: Vec::new(),
            planner_calls: 0,
            arbitrations: 0,
            end_reason: String::new(),
            error: None,
            target_phrase: None,
            pred_obj_id: None,
            llm_calls: 0,
            tokens: 0,
            cost_usd: 0.0,
            elapsed_s: 0.0,
        }
    }

    /// The official submission entry of this episode.
    pub fn entry(&self) -> Entry {
        let mut e = Entry::new(self.instr_id.clone(), self.trajectory.clone());
        e.pred_obj_id.clone_from(&self.pred_obj_id);
        e
    }
}

#[derive(Debug, thiserror::Error)]
enum Stop {
    #[error("{0}")]
    Llm(#[from] LlmError),
    #[error("{0}")]
    Ask(#[from] AskError),
    #[error("{0}")]
    Prompt(#[from] PromptError),
    #[error("{0}")]
    Model(#[from] ModelError),
    #[error("{0}")]
    Vlm(#[from] vlm::VlmError),
    #[error("{0}")]
    Other(String),
}

/// A gateway call through the actor; a restarting gateway is retried a few times.
pub async fn chat(gateway: &Addr<LlmGatewayActor>, req: ChatRequest) -> Result<ChatReply, LlmError> {
    let mut last = LlmError::Unavailable;
    for attempt in 0..4u64 {
        match gateway.send(Chat(req.clone())).await {
            Ok(Err(LlmError::Unavailable)) | Err(_) => {
                last = LlmError::Unavailable;
                tokio::time::sleep(std::time::Duration::from_millis(50 * (attempt + 1))).await;
            }
            Ok(r) => return r,
        }
    }
    Err(last)
}

struct Runner<'a> {
    ctx: &'a PipelineContext,
    ep: &'a Episode,
    graph: &'a NavGraph,
    rng: rand_chacha::ChaCha8Rng,
}

impl Runner<'_> {
    fn model(&self, role: &str) -> Result<String, Stop> {
        self.ctx
            .config
            .llm
            .model_for_role(role)
            .map(str::to_string)
            .ok_or_else(|| Stop::Other(format!("no model for role `{role}`")))
    }

    /// Whether `role`'s model answers in structured-output (JSON schema) mode.
    fn structured(&self, role: &str) -> bool {
        let llm = &self.ctx.config.llm;
        llm.model_for_role(role)
            .and_then(|k| llm.models.get(k))
            .is_some_and(|m| m.structured.is_on())
    }

    /// Prompt `name`, or its `_json` variant when `role` answers in structured mode.
    fn prompt_for(&self, role: &str, name: &str) -> String {
        if self.structured(role) {
            format!("{name}_json")
        } else {
            name.to_string()
        }
    }

    /// The request with the role's reply schema when the role answers in structured mode.
    fn with_schema(
        &self,
        mut req: ChatRequest,
        schema: impl FnOnce() -> crate::llm::structured::ReplySchema,
    ) -> ChatRequest {
        if self.structured(&req.role) {
            req.schema = Some(schema());
        }
        req
    }

    /// A request from the system prompt `system` (or its structured variant) and a user text.
    fn request_from(&self, role: &str, system: &str, user_prompt: &str, user: String) -> Result<ChatRequest, Stop> {
        let system = self.prompt_for(role, system);
        let p = &self.ctx.prompts;
        self.request(
            role,
            p.get(&system)?.text.clone(),
            user,
            p.hash_of(&[system.as_str(), user_prompt])?,
        )
    }

    fn request(&self, role: &str, system: String, user: String, prompt_hash: String) -> Result<ChatRequest, Stop> {
        let mut req = ChatRequest::new(
            self.model(role)?,
            role,
            vec![Message::system(system), Message::user(user)],
        )
        .with_episode(self.ep.instr_id.clone());
        req.prompt_hash = Some(prompt_hash);
        Ok(req)
    }

    async fn ask<T>(
        &self,
        req: ChatRequest,
        max_reasks: u32,
        parse: impl Fn(&str) -> Result<T, String>,
    ) -> Result<T, Stop> {
        let gw = self.ctx.models.gateway.clone();
        let (v, _) = ask_parsed(
            move |q| {
                let gw = gw.clone();
                async move { chat(&gw, q).await }
            },
            req,
            max_reasks,
            parse,
        )
        .await?;
        Ok(v)
    }

    fn object_names(&self, ix: NodeIx) -> Vec<String> {
        self.ctx.objects.visible_names(&self.ep.scan, self.graph.id(ix))
    }

    /// The `vlm` perception of `ix` at `heading`'s bucket, memoised.
    async fn vlm_view(&self, ix: NodeIx, heading: f64) -> Result<Arc<VlmView>, Stop> {
        let key = (self.ep.scan.clone(), self.graph.id(ix).to_string(), bucket(heading));
        if let Some(v) = self
            .ctx
            .vlm
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .get(&key)
            .cloned()
        {
            return Ok(v);
        }
        let cfg = &self.ctx.config.perception;
        let root = cfg.images.clone().unwrap_or_default();
        let model = self.model("perception")?;
        let inputs = VlmInputs {
            gateway: &self.ctx.models.gateway,
            prompts: &self.ctx.prompts,
            model: &model,
            images_root: &root,
            image_size: cfg.image_size,
            objects: &self.ctx.objects,
            episode_id: Some(&self.ep.instr_id),
            max_reasks: 1,
        };
        let view = Arc::new(vlm::perceive(&inputs, self.graph, ix, heading).await?);
        self.ctx
            .vlm
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .insert(key, view.clone());
        Ok(view)
    }

    /// Step 1.
    async fn perceive(&self, ix: NodeIx, heading: f64) -> Result<Observation, Stop> {
        if self.ctx.config.perception.source == PerceptionSource::Vlm {
            return Ok(self.vlm_view(ix, heading).await?.observation.clone());
        }
        let scan = self.ep.scan.clone();
        let mut obs = ask_actor(&self.ctx.models.perception, || Perceive {
            scan: scan.clone(),
            viewpoint: ix,
            heading,
        })
        .await?;
        let objects = self.ctx.objects.objects_at(&self.ep.scan, self.graph.id(ix));
        if self.ctx.config.perception.position == PositionMode::Llm
            && self.ctx.config.perception.source == crate::pipeline::config::PerceptionSource::Annotations
        {
            let key = (self.ep.scan.clone(), self.graph.id(ix).to_string());
            let known = self
                .ctx
                .positions
                .lock()
                .unwrap_or_else(|p| p.into_inner())
                .get(&key)
                .cloned();
            let position = match known {
                Some(p) => p,
                None => {
                    // Orientation-independent input so one answer serves every heading.
                    let north = observation::from_annotations(self.graph, ix, 0.0, objects, None);
                    let p = &self.ctx.prompts;
                    let user = p.render("perception/position_user", &[("views", &north.views_for_position())])?;
                    let req = self.request_from(
                        "perception",
                        "perception/position_system",
                        "perception/position_user",
                        user,
                    )?;
                    let req = self.with_schema(req, vlm::position_schema);
                    let pos = self.ask(req, 1, vlm::parse_position).await?;
                    self.ctx
                        .positions
                        .lock()
                        .unwrap_or_else(|p| p.into_inner())
                        .insert(key, pos.clone());
                    pos
                }
            };
            obs.current_position = Some(position);
        }
        Ok(obs)
    }

    fn history_text(&self, moves: &[MoveText], guidances: &[String]) -> String {
        let cfg = &self.ctx.config.planner;
        let mut lines: Vec<String> = match cfg.history {
            HistoryMode::Trajectory2 => moves
                .iter()
                .enumerate()
                .map(|(i, m)| format!("{}. {}.", i + 1, m.text.trim_end_matches('.')))
                .collect(),
            HistoryMode::Trajectory1 => moves
                .iter()
                .enumerate()
                .map(|(i, m)| format!("{}. {}", i + 1, describe::symbolic(m)))
                .collect(),
            HistoryMode::None => Vec::new(),
        };
        if cfg.include_guidances {
            lines.extend(
                guidances
                    .iter()
                    .enumerate()
                    .map(|(i, g)| format!("Guidance {}: {g}", i + 1)),
            );
        }
        if lines.is_empty() {
            "(none)".into()
        } else {
            lines.join("\n")
        }
    }

    fn describe(&mut self, from: NodeIx, to: NodeIx, heading: f64) -> MoveText {
        let names = self.object_names(to);
        let position = self
            .ctx
            .positions
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .get(&(self.ep.scan.clone(), self.graph.id(to).to_string()))
            .cloned();
        describe::describe(
            self.graph,
            from,
            to,
            heading,
            &Surroundings {
                objects: &names,
                position: position.as_deref(),
            },
            &mut self.rng,
        )
    }

    async fn run(&mut self, rec: &mut EpisodeRecord) -> Result<(), Stop> {
        let cfg = &self.ctx.config;
        let start = self
            .graph
            .require(&self.ep.start)
            .map_err(|e| Stop::Other(e.to_string()))?;
        let mut cur = start;
        let mut heading = self.ep.heading;
        let mut visited = vec![start];
        let mut moves: Vec<MoveText> = Vec::new();
        let mut guidances: Vec<String> = Vec::new();
        let mut feedback: Option<String> = None;
        let p = &self.ctx.prompts;
        // The six parts; structured mode asks for JSON in the output requirements.
        let principle: Vec<String> = PRINCIPLE
            .iter()
            .map(|n| {
                if *n == "planner/output_requirements" {
                    self.prompt_for("planner", n)
                } else {
                    n.to_string()
                }
            })
            .collect();
        let mut planner_names: Vec<&str> = principle.iter().map(String::as_str).collect();
        let system = p.join(&planner_names)?;
        planner_names.push("planner/user");
        let planner_hash = p.hash_of(&planner_names)?;
        loop {
            if rec.planner_calls >= cfg.planner.max_calls {
                rec.end_reason = "planner_budget".into();
                return Ok(());
            }
            // Step 1.
            let obs = self.perceive(cur, heading).await?;
            // Step 2.
            let fb = feedback.take().map(|f| format!("\nFeedback: {f}")).unwrap_or_default();
            let user = p.render(
                "planner/user",
                &[
                    ("instruction", &self.ep.instruction),
                    ("history", &self.history_text(&moves, &guidances)),
                    ("observation", &obs.text()),
                    ("feedback", &fb),
                ],
            )?;
            let req = self.request("planner", system.clone(), user, planner_hash.clone())?;
            let mut req = self.with_schema(req, || crate::agent::flexvln::planner::schema(cfg.planner.action_space));
            req.sample_index = rec.planner_calls;
            rec.planner_calls += 1;
            let (check, reasks) = (cfg.planner.action_space, cfg.planner.max_reasks);
            let plan = ask_actor(&self.ctx.models.planner, || Plan {
                request: req.clone(),
                check_actions: check,
                max_reasks: reasks,
            })
            .await?;
            let (thought, direction, guidance) = match plan {
                PlannerOutput::Finished { .. } => {
                    rec.end_reason = "finished".into();
                    return Ok(());
                }
                PlannerOutput::Step {
                    thought,
                    direction,
                    guidance,
                } => (thought, direction, guidance),
            };
            let mut plan_rec = PlanRecord {
                thought,
                direction: direction.name().into(),
                guidance: guidance.clone(),
                feasible: None,
                verdict_reason: None,
                moves: Vec::new(),
                stopped: false,
            };
            // Step 3: the view in the chosen direction, as an image when the source has one.
            if cfg.verifier.enabled {
                let user = p.render(
                    "verifier/user",
                    &[
                        ("direction", direction.name()),
                        ("view", &obs.view_text(direction)),
                        ("guidance", &guidance),
                    ],
                )?;
                let req = self.request_from("verifier", "verifier/system", "verifier/user", user)?;
                let mut req = self.with_schema(req, crate::agent::flexvln::verifier::schema);
                if cfg.perception.source == PerceptionSource::Vlm {
                    let view = self.vlm_view(cur, heading).await?;
                    if let Some(m) = req.messages.last_mut() {
                        m.content.push(crate::llm::Part::Image {
                            mime: "image/jpeg".into(),
                            data: view.images[direction as usize].clone(),
                        });
                    }
                }
                let reasks = cfg.verifier.max_reasks;
                let verdict = ask_actor(&self.ctx.models.verifier, || Verify {
                    request: req.clone(),
                    max_reasks: reasks,
                })
                .await?;
                plan_rec.feasible = Some(verdict.feasible);
                plan_rec.verdict_reason = Some(verdict.reason.clone());
                if !verdict.feasible {
                    feedback = Some(format!(
                        "your previous guidance \"{guidance}\" is not feasible: {}. Give a different guidance.",
                        verdict.reason
                    ));
                    rec.plans.push(plan_rec);
                    continue;
                }
            }
            guidances.push(guidance.clone());
            // Step 4: face the chosen direction, then follow.
            heading = geometry::wrap_tau(heading + sector_offset(direction));
            // With concatenated guidance the followers get every guidance so far and where
            // this one begins, so that they start it at its own first clause.
            let (follow_text, guidance_start) = if cfg.follower.concat_guidances {
                let text = guidances.join(" ");
                let start = text.len() - guidance.len();
                (text, start)
            } else {
                (guidance.clone(), 0)
            };
            if !cfg.follower.keep_map {
                visited = vec![cur];
            }
            let mut guidance_moves: Vec<MoveText> = Vec::new();
            for m in 0..cfg.follower.max_moves {
                let step = Follow {
                    episode: self.ep.instr_id.clone(),
                    scan: self.ep.scan.clone(),
                    current: cur,
                    heading,
                    guidance: follow_text.clone(),
                    guidance_start,
                    guidance_index: guidances.len() - 1,
                    keep_map: cfg.follower.keep_map,
                    moves: m,
                    visited: visited.clone(),
                };
                let proposals: Vec<Proposal> = ask_actor(&self.ctx.models.ensemble, || Propose(step.clone())).await?;
                let (choice, how) = match cfg.follower.ensemble {
                    EnsembleMode::Summed => (summed(&proposals), "summed"),
                    EnsembleMode::Arbiter => match decide(&proposals) {
                        Decision::Agreed(c) => (c, "agreement"),
                        Decision::Arbitrate(choices) => {
                            rec.arbitrations += 1;
                            (
                                self.arbitrate(cur, heading, &guidance, &guidance_moves, &choices)
                                    .await?,
                                "arbiter",
                            )
                        }
                    },
                };
                let next = match choice {
                    Choice::Stop => {
                        plan_rec.stopped = true;
                        break;
                    }
                    Choice::Move(n) => n,
                };
                let mv = self.describe(cur, next, heading);
                heading = self.graph.heading(cur, next);
                plan_rec.moves.push(MoveRecord {
                    to: mv.to.clone(),
                    text: mv.text.clone(),
                    decided_by: how.into(),
                });
                guidance_moves.push(mv.clone());
                moves.push(mv);
                cur = next;
                visited.push(next);
                rec.trajectory.push(Step {
                    viewpoint: self.graph.id(next).to_string(),
                    heading,
                    elevation: 0.0,
                });
                if rec.trajectory.len() > cfg.run.max_steps {
                    rec.plans.push(plan_rec);
                    rec.end_reason = "step_cap".into();
                    return Ok(());
                }
            }
            rec.plans.push(plan_rec);
        }
    }

    /// The followers alone on the episode's instruction (`run.mode = "follower"`): summed
    /// logits every step, until they stop or `run.max_steps` moves.
    async fn follow_only(&mut self, rec: &mut EpisodeRecord) -> Result<(), Stop> {
        let cfg = &self.ctx.config;
        let start = self
            .graph
            .require(&self.ep.start)
            .map_err(|e| Stop::Other(e.to_string()))?;
        let (mut cur, mut heading) = (start, self.ep.heading);
        let mut visited = vec![start];
        let mut plan_rec = PlanRecord {
            thought: String::new(),
            direction: "front".into(),
            guidance: self.ep.instruction.clone(),
            feasible: None,
            verdict_reason: None,
            moves: Vec::new(),
            stopped: false,
        };
        rec.end_reason = "step_cap".into();
        for m in 0..cfg.run.max_steps {
            let step = Follow {
                episode: self.ep.instr_id.clone(),
                scan: self.ep.scan.clone(),
                current: cur,
                heading,
                guidance: self.ep.instruction.clone(),
                guidance_start: 0,
                guidance_index: 0,
                keep_map: true,
                moves: m,
                visited: visited.clone(),
            };
            let proposals: Vec<Proposal> = ask_actor(&self.ctx.models.ensemble, || Propose(step.clone())).await?;
            let next = match summed(&proposals) {
                Choice::Stop => {
                    plan_rec.stopped = true;
                    rec.end_reason = "finished".into();
                    break;
                }
                Choice::Move(n) => n,
            };
            let mv = self.describe(cur, next, heading);
            heading = self.graph.heading(cur, next);
            plan_rec.moves.push(MoveRecord {
                to: mv.to.clone(),
                text: mv.text.clone(),
                decided_by: "summed".into(),
            });
            cur = next;
            visited.push(next);
            rec.trajectory.push(Step {
                viewpoint: self.graph.id(next).to_string(),
                heading,
                elevation: 0.0,
            });
        }
        rec.plans.push(plan_rec);
        Ok(())
    }

    async fn arbitrate(
        &mut self,
        cur: NodeIx,
        heading: f64,
        guidance: &str,
        done: &[MoveText],
        choices: &[Choice],
    ) -> Result<Choice, Stop> {
        let options: Vec<MoveText> = choices
            .iter()
            .map(|c| match c {
                Choice::Move(n) => self.describe(cur, *n, heading),
                Choice::Stop => MoveText {
                    to: self.graph.id(cur).to_string(),
                    direction: crate::env::MoveDirection::GoForward,
                    turn_deg: 0.0,
                    distance_m: 0.0,
                    text: "Stop here".into(),
                },
            })
            .collect();
        let history = if done.is_empty() {
            "(nothing yet)".to_string()
        } else {
            done.iter()
                .map(|m| format!("- {}", m.text))
                .collect::<Vec<_>>()
                .join("\n")
        };
        let p = &self.ctx.prompts;
        let user = p.render(
            "arbiter/user",
            &[
                ("guidance", guidance),
                ("history", &history),
                ("options", &arbiter::options(&options)),
            ],
        )?;
        let req = self.request_from("arbiter", "arbiter/system", "arbiter/user", user)?;
        let req = self.with_schema(req, || arbiter::schema(options.len()));
        let i = self
            .ask(req, self.ctx.config.follower.max_reasks, |s| {
                arbiter::parse(s, &options).map_err(|e| e.to_string())
            })
            .await?;
        Ok(choices[i])
    }

    /// Step 5 (REVERIE): the target phrase, then the most similar annotated object.
    async fn locate(&self, rec: &mut EpisodeRecord) -> Result<(), Stop> {
        if self.ep.dataset != DatasetKind::Reverie || self.ctx.config.locator.ranker == Ranker::None {
            return Ok(());
        }
        let target = if self.ctx.config.run.mode == RunMode::Follower {
            // No LLM in a follower-only run: rank the objects against the whole instruction.
            self.ep.instruction.clone()
        } else {
            let p = &self.ctx.prompts;
            let user = p.render("locator/user", &[("instruction", &self.ep.instruction)])?;
            let req = self.request_from("locator", "locator/system", "locator/user", user)?;
            let req = self.with_schema(req, locator::schema);
            self.ask(req, self.ctx.config.locator.max_reasks, |s| {
                locator::parse(s).map_err(|e| e.to_string())
            })
            .await?
        };
        let last = rec
            .trajectory
            .last()
            .map(|s| s.viewpoint.clone())
            .unwrap_or_else(|| self.ep.start.clone());
        let here: Vec<_> = self.ctx.objects.objects_at(&self.ep.scan, &last).to_vec();
        rec.pred_obj_id = Some(match (here.is_empty(), &self.ctx.models.locator) {
            (true, _) => "-1".into(),
            (false, Some(locator)) => {
                let names: Vec<String> = here.iter().map(|o| o.name.clone()).collect();
                let ranked = ask_actor(locator, || Rank {
                    target: target.clone(),
                    candidates: names.clone(),
                })
                .await?;
                here[ranked.first().map(|r| r.0).unwrap_or(0)].obj_id.clone()
            }
            (false, None) => {
                return Err(Stop::Other(
                    "the locator needs the embedding model (scripts/setup_models.sh)".into(),
                ))
            }
        });
        rec.target_phrase = Some(target);
        Ok(())
    }
}

fn sector_offset(s: Sector) -> f64 {
    std::f64::consts::FRAC_PI_2 * (s as u8) as f64
}

/// Run one episode to its record. Never fails: errors end the episode with a reason.
pub async fn run_episode(ctx: Arc<PipelineContext>, ep: Episode) -> EpisodeRecord {
    let mut rec = EpisodeRecord::new(&ep);
    let Some(graph) = ctx.graphs.get(&ep.scan).cloned() else {
        rec.end_reason = "error".into();
        rec.error = Some(format!("no graph loaded for scan {}", ep.scan));
        return rec;
    };
    let mut runner = Runner {
        ctx: &ctx,
        ep: &ep,
        graph: &graph,
        rng: rand_chacha::ChaCha8Rng::from_rng(episode_rng(ctx.config.run.seed, &ep.instr_id))
            .unwrap_or_else(|_| rand_chacha::ChaCha8Rng::seed_from_u64(0)),
    };
    let walked = match ctx.config.run.mode {
        RunMode::Flexvln => runner.run(&mut rec).await,
        RunMode::Follower => runner.follow_only(&mut rec).await,
    };
    let outcome = match walked {
        Ok(()) => runner.locate(&mut rec).await,
        Err(e) => Err(e),
    };
    // Remote followers close the episode's session.
    ctx.models.ensemble.do_send(EndEpisode {
        episode: ep.instr_id.clone(),
    });
    if let Err(e) = outcome {
        let fatal = matches!(&e, Stop::Llm(l) | Stop::Ask(AskError::Llm(l)) | Stop::Model(ModelError::Llm(AskError::Llm(l))) if l.is_fatal());
        rec.end_reason = if fatal { "fatal" } else { "error" }.into();
        rec.error = Some(e.to_string());
        // The walk so far is still a trajectory; a locator failure keeps the navigation.
        if ep.dataset == DatasetKind::Reverie && ctx.config.locator.ranker != Ranker::None && rec.pred_obj_id.is_none()
        {
            rec.pred_obj_id = Some("-1".into());
        }
    }
    rec
}
