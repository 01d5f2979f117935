//! One episode of NavGPT: the ReAct loop.
//!
//! At each step: perceive the current viewpoint (the shared perception room), list its
//! navigable viewpoints, ask the ReAct role for `Thought` and `Action` ([`super::react`]).
//! `stop` ends the walk; a viewpoint id moves the agent there (facing the direction of the
//! move), then the history summariser updates the history with the move and the new
//! observation ([`super::summary`]), which becomes that step's `Observation` in the
//! scratchpad. The walk also ends after `navgpt.max_steps` steps or `run.max_steps` moves (when set)
//! (the last move then gets no summary: nothing would read it). REVERIE episodes end with
//! the FlexVLN locator on the final viewpoint, as FlexVLN's do. Every outcome ends in one
//! [`EpisodeRecord`].

use std::sync::Arc;

use super::observe::{self, Candidate};
use super::react::{Decision, Navigator, ShownStep, StepInput};
use super::summary::{self, Summariser, SummaryInput};
use super::{HistoryMode, Shared};
use crate::agents::flexvln::ask::{Asker, Stop};
use crate::agents::{EndReason, EpisodeRecord, StepRecord};
use crate::benchmark::submission::Step;
use crate::benchmark::Episode;
use crate::env::NavGraph;

/// Run one episode to its record. Never fails: errors end the episode with a reason.
pub(crate) async fn run(s: Arc<Shared>, ep: Episode) -> EpisodeRecord {
    let mut rec = EpisodeRecord::new(&ep);
    let Some(graph) = s.graphs.get(&ep.scan).cloned() else {
        rec.end_reason = EndReason::Error;
        rec.error = Some(format!("no graph loaded for scan {}", ep.scan));
        return rec;
    };
    let ask = s.asker.tagged(&ep.instr_id);
    let outcome = match walk(&s, &ask, &ep, &graph, &mut rec).await {
        Ok(end) => {
            rec.end_reason = end;
            s.locator.locate(&ask, &s.objects, &ep, &mut rec, false).await
        }
        Err(e) => Err(e),
    };
    if let Err(e) = outcome {
        rec.end_reason = if e.is_fatal() {
            EndReason::Fatal
        } else {
            EndReason::Error
        };
        rec.error = Some(e.to_string());
        // The walk so far is still a trajectory; a locator failure keeps the navigation.
        if s.locator.applies(&ep) && rec.pred_obj_id.is_none() {
            rec.pred_obj_id = Some("-1".into());
        }
    }
    rec
}

/// The ReAct loop until `stop` or a step limit.
async fn walk(
    s: &Shared,
    ask: &Asker,
    ep: &Episode,
    graph: &NavGraph,
    rec: &mut EpisodeRecord,
) -> Result<EndReason, Stop> {
    let cfg = &s.settings.navgpt;
    let mut cur = graph.require(&ep.start).map_err(|e| Stop::Other(e.to_string()))?;
    let mut heading = ep.heading;
    let mut obs = s.perception.observe(ask, graph, cur, heading).await?;
    let start = observe::start_text(&obs);
    let mut history = start.clone();
    let mut shown: Vec<ShownStep> = Vec::new();
    loop {
        let candidates = observe::candidates(graph, cur, heading);
        let current = observe::text(&obs, &candidates);
        let role = Navigator {
            candidates: candidates.iter().map(|c| c.id.clone()).collect(),
            must_move: rec.planner_calls == 0,
            max_reasks: cfg.max_reasks,
            scratchpad_chars: cfg.scratchpad_chars,
        };
        let input = StepInput {
            instruction: &ep.instruction,
            start: &start,
            steps: &shown,
            current: &current,
            index: rec.planner_calls,
        };
        let reply = ask.ask(&role, input).await?;
        rec.planner_calls += 1;
        let next: Candidate = match &reply.decision {
            Decision::Stop => {
                rec.steps.push(StepRecord {
                    thought: reply.thought,
                    action: "stop".into(),
                    summary: None,
                });
                return Ok(EndReason::Finished);
            }
            // The parser accepts only this step's candidates.
            Decision::Move(id) => candidates
                .iter()
                .find(|c| &c.id == id)
                .cloned()
                .ok_or_else(|| Stop::Other(format!("viewpoint {id} is not navigable from {}", graph.id(cur))))?,
        };
        heading = graph.heading(cur, next.ix);
        cur = next.ix;
        rec.trajectory.push(Step {
            viewpoint: next.id.clone(),
            heading,
            elevation: 0.0,
        });
        let mut step = StepRecord {
            thought: reply.thought,
            action: next.id.clone(),
            summary: None,
        };
        if rec.planner_calls as usize >= cfg.max_steps
            || s.settings.max_steps.is_some_and(|cap| rec.trajectory.len() > cap)
        {
            rec.steps.push(step);
            return Ok(EndReason::StepCap);
        }
        obs = s.perception.observe(ask, graph, cur, heading).await?;
        let action = observe::action_text(&next);
        let summary = match cfg.history {
            HistoryMode::Llm => {
                let role = Summariser {
                    max_reasks: cfg.max_reasks,
                    max_chars: cfg.summary_chars,
                };
                let observation = observe::scene_text(&obs);
                let input = SummaryInput {
                    history: &history,
                    action: &action,
                    observation: &observation,
                };
                ask.ask(&role, input).await?
            }
            HistoryMode::Template => {
                let objects: Vec<String> = obs.views.iter().flat_map(|v| v.objects.iter().cloned()).collect();
                summary::template(&action, obs.current_position.as_deref(), &objects)
            }
        };
        history.clone_from(&summary);
        shown.push(ShownStep {
            thought: step.thought.clone(),
            action: next.id.clone(),
            summary: summary.clone(),
        });
        step.summary = Some(summary);
        rec.steps.push(step);
    }
}
