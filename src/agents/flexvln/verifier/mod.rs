//! Step 3, feasibility verification: the room of everything the MLLM verifier is asked and
//! answers.
//!
//! - here: [`Verifier`], the role: `prompts/verifier/system.txt` (its `_json` variant in
//!   structured mode) and `user.txt` with the chosen direction, the view's text and the
//!   guidance; the view's image is attached when the perception source has one (`vlm`).
//!   [`feedback`]: what goes back to the planner when the guidance is infeasible.
//! - [`reply`]: the reply schema (`{"feasible", "reason"}`) and the strict parser
//!   (`Feasible: Yes|No` / `Reason: …`).
//! - [`config`]: the `[verifier]` section.
//! - its actor: `actors/flexvln/verifier.rs` ([`VerifierActor`], the design card's
//!   supervised MLLM verifier), which the role is asked through ([`Via::Verifier`]).

pub mod config;
pub mod reply;

pub use crate::actors::flexvln::verifier::VerifierActor;
pub use config::VerifierConfig;
pub use reply::{parse, schema, Verdict, VerdictError};

use std::sync::Arc;

use super::ask::{Question, Role, Via};
use crate::env::geometry::Sector;
use crate::llm::structured::ReplySchema;
use crate::llm::Part;
use crate::prompts::{PromptError, PromptSet};

/// The verifier role.
#[derive(Debug, Clone)]
pub struct Verifier {
    max_reasks: u32,
}

impl Verifier {
    pub fn new(cfg: &VerifierConfig) -> Verifier {
        Verifier {
            max_reasks: cfg.max_reasks,
        }
    }
}

/// What the verifier is asked: can `guidance` be carried out towards `direction`?
pub struct VerifyInput<'a> {
    pub direction: Sector,
    /// The view's text (objects, scene) in that direction.
    pub view: String,
    pub guidance: &'a str,
    /// The view's JPEG, when the perception source rendered one.
    pub image: Option<Arc<Vec<u8>>>,
}

impl Role for Verifier {
    const NAME: &'static str = "verifier";
    type Input<'a> = VerifyInput<'a>;
    type Output = Verdict;

    fn question(&self, prompts: &PromptSet, structured: bool, input: VerifyInput<'_>) -> Result<Question, PromptError> {
        let user = prompts.render(
            "verifier/user",
            &[
                ("direction", input.direction.name()),
                ("view", &input.view),
                ("guidance", input.guidance),
            ],
        )?;
        let mut q = Question::from_files(prompts, structured, "verifier/system", "verifier/user", user)?;
        if let (Some(data), Some(m)) = (input.image, q.messages.last_mut()) {
            m.content.push(Part::Image {
                mime: "image/jpeg".into(),
                data,
            });
        }
        Ok(q)
    }

    fn schema(&self) -> Option<ReplySchema> {
        Some(reply::schema())
    }

    fn parse(&self, reply: &str) -> Result<Verdict, String> {
        reply::parse(reply).map_err(|e| e.to_string())
    }

    fn max_reasks(&self) -> u32 {
        self.max_reasks
    }

    fn via(&self) -> Via {
        Via::Verifier
    }
}

/// What the planner is told when its guidance is infeasible.
pub fn feedback(guidance: &str, verdict: &Verdict) -> String {
    format!(
        "your previous guidance \"{guidance}\" is not feasible: {}. Give a different guidance.",
        verdict.reason
    )
}
