//! One episode of FlexVLN as an async state machine, in the paper's order:
//!
//! Step 1 perceive → Step 2 plan (`Finished!` ends the walk) → Step 3 verify (infeasible:
//! back to Step 2 with the reason) → Step 4 follow (≤ `max_moves` moves; the ensemble
//! agrees or the arbiter picks) → Step 1 … until the planner finishes or a budget runs out
//! → Step 5 locate the target object.
//!
//! Each step is its room's; this file only moves the agent and keeps the record. Every
//! outcome (success, budget, error) ends in one [`EpisodeRecord`].

use rand::SeedableRng;
use std::sync::Arc;

use super::ask::{Asker, Role, Stop};
use super::describe::{self, MoveText, Surroundings};
use super::followers::arbiter::Arbiter;
use super::followers::{decide, summed, Choice, Decision, EnsembleMode, Follow, TextKind};
use super::planner::oracle::{self, OraclePlan};
use super::planner::{PlanInput, Planner, PlannerOutput, PlannerSource};
use super::verifier::{Verifier, VerifyInput};
use super::Shared;
use crate::agents::baseline::episode_rng;
use crate::agents::{EndReason, EpisodeRecord, MoveRecord, PlanRecord};
use crate::benchmark::submission::Step;
use crate::benchmark::Episode;
use crate::env::geometry::{self, Sector};
use crate::env::{NavGraph, NodeIx};

/// Run one episode to its record. Never fails: errors end the episode with a reason.
pub(crate) async fn run(shared: Arc<Shared>, ep: Episode) -> EpisodeRecord {
    let mut rec = EpisodeRecord::new(&ep);
    let Some(graph) = shared.graphs.get(&ep.scan).cloned() else {
        rec.end_reason = EndReason::Infrastructure;
        rec.error = Some(format!("no graph loaded for scan {}", ep.scan));
        return rec;
    };
    let mut walk = Walk::new(&shared, &ep, &graph);
    let walked = match (shared.settings.followers_only, shared.settings.planner.source) {
        (true, _) => walk.followers_alone(&mut rec).await,
        (false, PlannerSource::Llm) => walk.flexvln(&mut rec).await,
        (false, PlannerSource::Oracle) => walk.oracle(&mut rec).await,
    };
    let outcome = match walked {
        // Step 5.
        Ok(end) => {
            rec.end_reason = end;
            let locator = &shared.locator;
            locator
                .locate(
                    &walk.ask,
                    &shared.objects,
                    &ep,
                    &mut rec,
                    shared.settings.locator_without_llm(),
                )
                .await
        }
        Err(e) => Err(e),
    };
    // Remote followers close the episode's session.
    shared.followers.end_episode(&ep.instr_id);
    if let Err(e) = outcome {
        rec.end_reason = e.end_reason();
        rec.error = Some(e.to_string());
        // The walk so far is still a trajectory; a locator failure keeps the navigation.
        if shared.locator.applies(&ep)
            && ep.dataset == crate::benchmark::DatasetKind::Reverie
            && rec.pred_obj_id.is_none()
        {
            rec.pred_obj_id = Some("-1".into());
        }
    }
    rec
}

/// What the followers read while they execute one guidance.
struct Reading<'t> {
    /// The guidance, after the earlier ones with `concat_guidances`, or the dataset
    /// instruction when the followers run alone.
    text: &'t str,
    /// Byte offset in `text` where the guidance being executed begins.
    start: usize,
    /// The dataset's instruction (followers alone) or the planner's guidance.
    kind: TextKind,
    /// Which guidance of the episode this is (0, 1, ...).
    index: usize,
    /// `follower.keep_map`: a remote follower forgets its map at each new guidance if false.
    keep_map: bool,
}

/// Where the agent is, and what it has done, in one episode.
struct Walk<'a> {
    s: &'a Shared,
    ep: &'a Episode,
    graph: &'a NavGraph,
    ask: Asker,
    rng: rand_chacha::ChaCha8Rng,
    cur: NodeIx,
    heading: f64,
    /// The topological map the followers keep (reset per guidance without `keep_map`).
    visited: Vec<NodeIx>,
}

impl<'a> Walk<'a> {
    fn new(s: &'a Shared, ep: &'a Episode, graph: &'a NavGraph) -> Walk<'a> {
        Walk {
            s,
            ep,
            graph,
            ask: s.asker.tagged(&ep.instr_id),
            rng: rand_chacha::ChaCha8Rng::from_rng(episode_rng(s.settings.seed, &ep.instr_id))
                .unwrap_or_else(|_| rand_chacha::ChaCha8Rng::seed_from_u64(0)),
            cur: 0,
            heading: ep.heading,
            visited: Vec::new(),
        }
    }

    fn start(&mut self) -> Result<(), Stop> {
        self.cur = self
            .graph
            .require(&self.ep.start)
            .map_err(|e| Stop::Input(e.to_string()))?;
        self.visited = vec![self.cur];
        Ok(())
    }

    /// Steps 1–4 until the planner finishes or a budget ends the walk.
    async fn flexvln(&mut self, rec: &mut EpisodeRecord) -> Result<EndReason, Stop> {
        let cfg = &self.s.settings;
        self.start()?;
        let planner = Planner::new(&cfg.planner, self.ask.prompts(), self.ask.structured(Planner::NAME))?;
        let (mut moves, mut guidances): (Vec<MoveText>, Vec<String>) = (Vec::new(), Vec::new());
        let mut feedback: Option<String> = None;
        loop {
            if rec.planner_calls >= cfg.planner.max_calls {
                return Ok(EndReason::PlannerBudget);
            }
            // Step 1: perceive.
            let obs = self
                .s
                .perception
                .observe(&self.ask, self.graph, self.cur, self.heading)
                .await?;
            // Step 2: plan.
            let call = rec.planner_calls;
            rec.planner_calls += 1;
            let input = PlanInput {
                instruction: &self.ep.instruction,
                moves: &moves,
                guidances: &guidances,
                observation: &obs,
                feedback: feedback.take(),
                call,
            };
            let (thought, direction, guidance) = match self.ask.ask(&planner, input).await? {
                PlannerOutput::Finished { .. } => return Ok(EndReason::Finished),
                PlannerOutput::Step {
                    thought,
                    direction,
                    guidance,
                } => (thought, direction, guidance),
            };
            let mut plan = PlanRecord {
                thought,
                direction: direction.name().into(),
                guidance: guidance.clone(),
                feasible: None,
                verdict_reason: None,
                moves: Vec::new(),
                stopped: false,
            };
            // Step 3: verify, against the view in the chosen direction (its image, if any).
            if cfg.verifier.enabled {
                let image = self
                    .s
                    .perception
                    .image(&self.ask, self.graph, self.cur, self.heading, direction)
                    .await?;
                let verifier = Verifier::new(&cfg.verifier);
                let input = VerifyInput {
                    direction,
                    view: obs.view_text(direction),
                    guidance: &guidance,
                    image,
                };
                let verdict = self.ask.ask(&verifier, input).await?;
                plan.feasible = Some(verdict.feasible);
                plan.verdict_reason = Some(verdict.reason.clone());
                if !verdict.feasible {
                    feedback = Some(super::verifier::feedback(&guidance, &verdict));
                    rec.plans.push(plan);
                    continue;
                }
            }
            // Step 4: follow (facing the chosen direction first with `follower.face_direction`;
            // the paper uses the Direction only for the verifier's view).
            guidances.push(guidance.clone());
            if cfg.follower.face_direction {
                self.heading = geometry::wrap_tau(self.heading + sector_offset(direction));
            }
            let capped = self.execute(rec, plan, &guidances, &mut moves).await?;
            if capped {
                return Ok(EndReason::StepCap);
            }
        }
    }

    /// The oracle planner's walk (`planner.source = "oracle"`): Steps 2 and 4 with the
    /// guidance written from the ground truth ([`oracle::plan`]); no perception and no
    /// verification (the guidance is feasible by construction), the same budgets, the same
    /// Step 4 as FlexVLN's.
    async fn oracle(&mut self, rec: &mut EpisodeRecord) -> Result<EndReason, Stop> {
        let cfg = &self.s.settings;
        self.start()?;
        let mut moves: Vec<MoveText> = Vec::new();
        let mut guidances: Vec<String> = Vec::new();
        loop {
            if rec.planner_calls >= cfg.planner.max_calls {
                return Ok(EndReason::PlannerBudget);
            }
            rec.planner_calls += 1;
            let (graph, ep, cur, heading) = (self.graph, self.ep, self.cur, self.heading);
            let planned = oracle::plan(graph, ep, cur, heading, cfg.follower.max_moves, |from, to, h| {
                self.describe(from, to, h)
            })
            .map_err(|e| Stop::Other(e.to_string()))?;
            let (direction, guidance, route) = match planned {
                OraclePlan::Finished => return Ok(EndReason::Finished),
                OraclePlan::Step {
                    direction,
                    guidance,
                    route,
                } => (direction, guidance, route),
            };
            let plan = PlanRecord {
                thought: format!("oracle: the next {} moves of the route to the goal", route.len() - 1),
                direction: direction.name().into(),
                guidance: guidance.clone(),
                feasible: None,
                verdict_reason: None,
                moves: Vec::new(),
                stopped: false,
            };
            guidances.push(guidance.clone());
            self.heading = geometry::wrap_tau(self.heading + sector_offset(direction));
            let capped = self.execute(rec, plan, &guidances, &mut moves).await?;
            if capped {
                return Ok(EndReason::StepCap);
            }
        }
    }

    /// Step 4 for the last of `guidances` (the planner's or the oracle's), recorded in `rec`
    /// with its `plan`: what the followers read (with concatenated guidance every guidance so
    /// far and where this one begins, so that they start it at its own first clause), the map
    /// forgotten without `keep_map`, then [`Self::follow`]. True when the step cap ended the walk.
    async fn execute(
        &mut self,
        rec: &mut EpisodeRecord,
        mut plan: PlanRecord,
        guidances: &[String],
        moves: &mut Vec<MoveText>,
    ) -> Result<bool, Stop> {
        let cfg = &self.s.settings;
        let Some(guidance) = guidances.last() else {
            return Err(Stop::Other("no guidance to follow".into()));
        };
        let (text, start) = if cfg.follower.concat_guidances {
            let text = guidances.join(" ");
            let start = text.len() - guidance.len();
            (text, start)
        } else {
            (guidance.clone(), 0)
        };
        if !cfg.follower.keep_map {
            self.visited = vec![self.cur];
        }
        let reading = Reading {
            text: &text,
            start,
            kind: TextKind::Guidance,
            index: guidances.len() - 1,
            keep_map: cfg.follower.keep_map,
        };
        let capped = self.follow(rec, &mut plan, &reading, guidance, moves).await?;
        rec.plans.push(plan);
        Ok(capped)
    }

    /// Step 4 for one guidance: at most `max_moves` moves. `reading` is what the followers
    /// read (all guidances so far, with `concat_guidances`); true when the step cap ended
    /// the walk.
    async fn follow(
        &mut self,
        rec: &mut EpisodeRecord,
        plan: &mut PlanRecord,
        reading: &Reading<'_>,
        guidance: &str,
        moves: &mut Vec<MoveText>,
    ) -> Result<bool, Stop> {
        let cfg = &self.s.settings;
        let mut done: Vec<MoveText> = Vec::new();
        for m in 0..cfg.follower.max_moves {
            let proposals = self.propose(reading, m).await?;
            let (choice, how) = match cfg.follower.ensemble {
                EnsembleMode::Summed => (summed(&proposals), "summed"),
                EnsembleMode::Arbiter => match decide(&proposals) {
                    Decision::Agreed(c) => (c, "agreement"),
                    Decision::Arbitrate(choices) => {
                        rec.arbitrations += 1;
                        (self.arbitrate(guidance, &done, &choices).await?, "arbiter")
                    }
                },
            };
            let Choice::Move(next) = choice else {
                plan.stopped = true;
                break;
            };
            let mv = self.advance(next, how, plan, rec);
            done.push(mv.clone());
            moves.push(mv);
            // The start is the trajectory's first entry: more entries than the cap, capped.
            if cfg.max_steps.is_some_and(|cap| rec.trajectory.len() > cap) {
                return Ok(true);
            }
        }
        Ok(false)
    }

    /// The followers alone on the episode's instruction (`run.mode = "follower"`): summed
    /// logits every step, until they stop or `run.max_steps` moves (unset: 30).
    async fn followers_alone(&mut self, rec: &mut EpisodeRecord) -> Result<EndReason, Stop> {
        self.start()?;
        let instruction = self.ep.instruction.clone();
        let mut plan = PlanRecord {
            thought: String::new(),
            direction: "front".into(),
            guidance: instruction.clone(),
            feasible: None,
            verdict_reason: None,
            moves: Vec::new(),
            stopped: false,
        };
        let reading = Reading {
            text: &instruction,
            start: 0,
            kind: TextKind::Instruction,
            index: 0,
            keep_map: true,
        };
        let mut end = EndReason::StepCap;
        let cap = self.s.settings.max_steps.unwrap_or(super::FOLLOWER_MAX_STEPS);
        for m in 0..cap {
            let Choice::Move(next) = summed(&self.propose(&reading, m).await?) else {
                plan.stopped = true;
                end = EndReason::Finished;
                break;
            };
            self.advance(next, "summed", &mut plan, rec);
        }
        rec.plans.push(plan);
        Ok(end)
    }

    /// Every follower's proposal for this step.
    async fn propose(&self, reading: &Reading<'_>, moves: usize) -> Result<Vec<super::followers::Proposal>, Stop> {
        let step = Follow {
            episode: self.ep.instr_id.clone(),
            scan: self.ep.scan.clone(),
            current: self.cur,
            heading: self.heading,
            guidance: reading.text.to_string(),
            guidance_start: reading.start,
            kind: reading.kind,
            guidance_index: reading.index,
            keep_map: reading.keep_map,
            moves,
            visited: self.visited.clone(),
        };
        Ok(self.s.followers.propose(&step).await?)
    }

    /// The followers disagree: the arbiter picks one of their choices.
    async fn arbitrate(&mut self, guidance: &str, done: &[MoveText], choices: &[Choice]) -> Result<Choice, Stop> {
        let options: Vec<MoveText> = choices
            .iter()
            .map(|c| match c {
                Choice::Move(n) => self.describe(self.cur, *n, self.heading),
                Choice::Stop => describe::stop_here(self.graph, self.cur),
            })
            .collect();
        let arbiter = Arbiter::new(self.s.settings.follower.max_reasks, options);
        let i = self.ask.ask(&arbiter, (guidance, done)).await?;
        Ok(choices[i])
    }

    /// Move to `next`: describe the move, turn, record it.
    fn advance(&mut self, next: NodeIx, how: &str, plan: &mut PlanRecord, rec: &mut EpisodeRecord) -> MoveText {
        let mv = self.describe(self.cur, next, self.heading);
        self.heading = self.graph.heading(self.cur, next);
        plan.moves.push(MoveRecord {
            to: mv.to.clone(),
            text: mv.text.clone(),
            decided_by: how.into(),
        });
        self.cur = next;
        self.visited.push(next);
        rec.trajectory.push(Step {
            viewpoint: self.graph.id(next).to_string(),
            heading: self.heading,
            elevation: 0.0,
        });
        mv
    }

    fn describe(&mut self, from: NodeIx, to: NodeIx, heading: f64) -> MoveText {
        let names = self.s.objects.visible_names(&self.ep.scan, self.graph.id(to));
        // The next viewpoint's scene facing the way the move arrives.
        let scene = self
            .s
            .perception
            .scene_toward(self.graph, to, self.graph.heading(from, to));
        let at_to = Surroundings {
            objects: &names,
            scene: scene.as_deref(),
        };
        describe::describe(self.graph, from, to, heading, &at_to, &mut self.rng)
    }
}

fn sector_offset(s: Sector) -> f64 {
    std::f64::consts::FRAC_PI_2 * (s as u8) as f64
}
