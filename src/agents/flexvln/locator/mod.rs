//! Step 5, the Object Locator: the room of the target phrase and the ranking.
//!
//! - here: [`TargetPhrase`], the role that extracts the target from the instruction
//!   (`prompts/locator/`), and [`Locator::locate`], which ranks the objects annotated at the
//!   final viewpoint by similarity to it and names the best.
//! - [`reply`]: the reply schema (`{"target"}`) and the parser (`Target: …`).
//! - [`config`]: the `[locator]` section.
//! - its actor: `actors/flexvln/locator.rs` ([`LocatorActor`], the MiniLM similarity model
//!   on its own arbiter, since ort inference blocks), over [`crate::models::embedding`].

pub mod config;
pub mod reply;

pub use crate::actors::flexvln::locator::{EmbedderFactory, LocatorActor, Rank};
pub use config::{LocatorConfig, Ranker, TieBreak};
pub use reply::{parse, schema, TargetError};

use actix::Addr;

use super::ask::{Asker, Question, Role, Stop};
use crate::actors::supervision::ask_actor;
use crate::agents::EpisodeRecord;
use crate::benchmark::objects::{ObjectAnnotation, ObjectIndex};
use crate::benchmark::{DatasetKind, Episode};
use crate::llm::structured::ReplySchema;
use crate::prompts::{PromptError, PromptSet};

/// The role that extracts the target phrase from the instruction.
#[derive(Debug, Clone)]
pub struct TargetPhrase {
    max_reasks: u32,
}

impl Role for TargetPhrase {
    const NAME: &'static str = "locator";
    type Input<'a> = &'a str;
    type Output = String;

    fn question(&self, prompts: &PromptSet, structured: bool, instruction: &str) -> Result<Question, PromptError> {
        let user = prompts.render("locator/user", &[("instruction", instruction)])?;
        Question::from_files(prompts, structured, "locator/system", "locator/user", user)
    }

    fn schema(&self) -> Option<ReplySchema> {
        Some(reply::schema())
    }

    fn parse(&self, reply: &str) -> Result<String, String> {
        reply::parse(reply).map_err(|e| e.to_string())
    }

    fn max_reasks(&self) -> u32 {
        self.max_reasks
    }
}

/// The locator of one run: its settings and the similarity model's actor.
pub struct Locator {
    config: LocatorConfig,
    actor: Option<Addr<LocatorActor>>,
}

impl Locator {
    /// Start the similarity model's actor when `embedder` is given.
    pub fn start(config: LocatorConfig, embedder: Option<EmbedderFactory>) -> Locator {
        Locator {
            config,
            actor: embedder.map(LocatorActor::start_supervised),
        }
    }

    pub fn actor(&self) -> Option<&Addr<LocatorActor>> {
        self.actor.as_ref()
    }

    /// Whether episodes like `ep` end with Step 5 (REVERIE and SOON, with a ranker).
    pub fn applies(&self, ep: &Episode) -> bool {
        matches!(ep.dataset, DatasetKind::Reverie | DatasetKind::Soon) && self.config.ranker != Ranker::None
    }

    /// Step 5: the target phrase, then the most similar object annotated where the
    /// trajectory ends. REVERIE: its id (`-1` where none is). SOON: its direction, the
    /// centre of its box there ([`ObjectIndex::direction`]); where no object is annotated
    /// (or it has no box), the direction the agent faces at the end, level. `no_llm`: the
    /// whole instruction is ranked against (the followers alone, the oracle planner).
    pub async fn locate(
        &self,
        ask: &Asker,
        objects: &ObjectIndex,
        ep: &Episode,
        rec: &mut EpisodeRecord,
        no_llm: bool,
    ) -> Result<(), Stop> {
        if !self.applies(ep) {
            return Ok(());
        }
        let target = if no_llm {
            ep.instruction.clone()
        } else {
            let role = TargetPhrase {
                max_reasks: self.config.max_reasks,
            };
            ask.ask(&role, &ep.instruction).await?
        };
        let (last, facing) = rec
            .trajectory
            .last()
            .map(|s| (s.viewpoint.clone(), s.heading))
            .unwrap_or_else(|| (ep.start.clone(), ep.heading));
        let here: Vec<_> = objects.objects_at(&ep.scan, &last).to_vec();
        let best = match (here.is_empty(), &self.actor) {
            (true, _) => None,
            (false, Some(locator)) => {
                let names: Vec<String> = here.iter().map(|o| o.name.clone()).collect();
                let ranked = ask_actor(locator, || Rank {
                    target: target.clone(),
                    candidates: names.clone(),
                })
                .await?;
                Some(&here[choose(&here, &ranked, self.config.tie_break)])
            }
            (false, None) => {
                return Err(Stop::Input(
                    "the locator needs the embedding model (scripts/setup_models.sh)".into(),
                ))
            }
        };
        match ep.dataset {
            DatasetKind::Soon => {
                let dir = best.and_then(|o| objects.direction(&ep.scan, &last, &o.obj_id));
                let (h, e) = dir.unwrap_or((crate::env::geometry::wrap_tau(facing), 0.0));
                rec.obj_heading = Some(h);
                rec.obj_elevation = Some(e);
            }
            _ => rec.pred_obj_id = Some(best.map(|o| o.obj_id.clone()).unwrap_or_else(|| "-1".into())),
        }
        rec.target_phrase = Some(target);
        Ok(())
    }
}

/// The object the locator names: the best of `ranked` (`(index into objects, similarity)`,
/// best first), and among objects of exactly that similarity the one `rule` prefers.
pub fn choose(objects: &[ObjectAnnotation], ranked: &[(usize, f32)], rule: TieBreak) -> usize {
    let Some(&(first, best)) = ranked.first() else {
        return 0;
    };
    match rule {
        TieBreak::FileOrder => ranked
            .iter()
            .filter(|r| r.1 == best)
            .map(|r| r.0)
            .min()
            .unwrap_or(first),
        TieBreak::MostViews => ranked
            .iter()
            .filter(|r| r.1 == best)
            .map(|r| r.0)
            .min_by_key(|&i| (std::cmp::Reverse(objects.get(i).map_or(0, |o| o.visible_pos.len())), i))
            .unwrap_or(first),
    }
}
