//! Step 4: instruction followers and their ensemble.
//!
//! A follower proposes logits over the neighbouring viewpoints and *stop*. The ensemble moves
//! when every follower's argmax agrees, and otherwise asks the arbiter LLM a
//! multiple-choice question over the distinct choices ([`decide`]). The paper's "Ensemble"
//! baseline instead takes the argmax of the summed logits ([`summed`]).
//!
//! [`KeywordFollower`] is the simple built-in follower that lets the pipeline run end to end
//! before trained models are plugged in: it reads the guidance clause by clause and scores
//! each move by how well its directional phrase and the objects at its end match the clause;
//! three presets weigh direction, objects and revisits differently, so they can disagree.

use serde::Serialize;

use super::features::TextKind;
use crate::agents::flexvln::planner::clauses;
use crate::env::{describe_move, geometry, MoveDirection, NavGraph, NodeIx};

/// What a follower decides.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize)]
pub enum Choice {
    Stop,
    Move(NodeIx),
}

/// A follower's scores: one logit per candidate neighbour (in `candidates` order) and one
/// for stopping.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Proposal {
    pub candidates: Vec<NodeIx>,
    pub logits: Vec<f64>,
    pub stop: f64,
}

impl Proposal {
    /// The highest-scoring choice; ties go to stop, then to the first candidate.
    pub fn argmax(&self) -> Choice {
        let mut best = Choice::Stop;
        let mut score = self.stop;
        for (&c, &l) in self.candidates.iter().zip(&self.logits) {
            if l > score {
                best = Choice::Move(c);
                score = l;
            }
        }
        best
    }
}

/// The ensemble's verdict for one step.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub enum Decision {
    /// Every follower chose this.
    Agreed(Choice),
    /// They disagree: ask the arbiter among these (distinct, in follower order).
    Arbitrate(Vec<Choice>),
}

pub fn decide(proposals: &[Proposal]) -> Decision {
    let mut choices: Vec<Choice> = Vec::new();
    for p in proposals {
        let c = p.argmax();
        if !choices.contains(&c) {
            choices.push(c);
        }
    }
    match choices.as_slice() {
        [] => Decision::Agreed(Choice::Stop),
        [one] => Decision::Agreed(*one),
        _ => Decision::Arbitrate(choices),
    }
}

/// The "Ensemble" baseline: argmax of the summed logits (candidates must match).
pub fn summed(proposals: &[Proposal]) -> Choice {
    let Some(first) = proposals.first() else {
        return Choice::Stop;
    };
    let mut total = Proposal {
        candidates: first.candidates.clone(),
        logits: vec![0.0; first.candidates.len()],
        stop: 0.0,
    };
    for p in proposals {
        total.stop += p.stop;
        for (i, c) in total.candidates.iter().enumerate() {
            if let Some(j) = p.candidates.iter().position(|x| x == c) {
                total.logits[i] += p.logits[j];
            }
        }
    }
    total.argmax()
}

/// What a follower sees at one step.
pub struct FollowerInput<'a> {
    pub scan: &'a str,
    pub graph: &'a NavGraph,
    pub current: NodeIx,
    pub heading: f64,
    /// The guidance being executed (with the "all guidances" option: all so far, joined).
    pub guidance: &'a str,
    /// Byte offset in `guidance` where the guidance being executed begins (0 unless earlier
    /// guidances come before it); a new guidance starts at its own first clause.
    pub guidance_start: usize,
    /// A dataset instruction (follower-only runs) or the planner's guidance.
    pub kind: TextKind,
    /// Moves already made for this guidance.
    pub moves: usize,
    /// Viewpoints visited in the episode (the topological map, when kept).
    pub visited: &'a [NodeIx],
    /// Names of the objects annotated within 3 m of a viewpoint.
    pub objects_at: &'a dyn Fn(NodeIx) -> Vec<String>,
}

/// `text[start..]`, with `start` clamped to the text and moved back to a char boundary.
pub fn current_guidance(text: &str, start: usize) -> &str {
    let mut start = start.min(text.len());
    while !text.is_char_boundary(start) {
        start -= 1;
    }
    &text[start..]
}

/// A follower model: the built-in one here, trained or remote ones elsewhere.
pub trait Follower: Send {
    fn name(&self) -> &str;
    /// Logits for this step; an error is the model's own failure (it ends the episode).
    fn propose(&mut self, input: &FollowerInput<'_>) -> Result<Proposal, String>;
}

/// The built-in keyword follower.
#[derive(Debug, Clone, PartialEq)]
pub struct KeywordFollower {
    pub name: String,
    pub direction_weight: f64,
    pub object_weight: f64,
    pub revisit_penalty: f64,
}

impl KeywordFollower {
    /// The three presets of the built-in ensemble.
    pub fn presets() -> Vec<KeywordFollower> {
        vec![
            KeywordFollower {
                name: "keyword-direction".into(),
                direction_weight: 2.0,
                object_weight: 1.0,
                revisit_penalty: 0.5,
            },
            KeywordFollower {
                name: "keyword-objects".into(),
                direction_weight: 1.0,
                object_weight: 2.0,
                revisit_penalty: 0.5,
            },
            KeywordFollower {
                name: "keyword-map".into(),
                direction_weight: 1.5,
                object_weight: 1.5,
                revisit_penalty: 2.0,
            },
        ]
    }
}

/// The directional phrase a clause asks for, if any.
pub fn clause_direction(clause: &str) -> Option<MoveDirection> {
    let c = clause.to_ascii_lowercase();
    let has = |p: &str| c.contains(p);
    if has("upstairs") {
        Some(MoveDirection::GoUpstairs)
    } else if has("downstairs") {
        Some(MoveDirection::GoDownstairs)
    } else if has("turn around") {
        Some(MoveDirection::TurnAround)
    } else if has("turn left") || has("to your left") || has("on the left") {
        Some(MoveDirection::TurnLeft)
    } else if has("turn right") || has("to your right") || has("on the right") {
        Some(MoveDirection::TurnRight)
    } else if [
        "go forward",
        "go straight",
        "go through",
        "go past",
        "go to",
        "go into",
        "go out of",
    ]
    .iter()
    .any(|p| has(p))
    {
        Some(MoveDirection::GoForward)
    } else {
        None
    }
}

fn mentions(clause: &str, object: &str) -> bool {
    let c = clause.to_ascii_lowercase();
    object
        .split_whitespace()
        .filter(|w| w.len() > 2)
        .any(|w| c.contains(&w.to_ascii_lowercase()))
}

impl Follower for KeywordFollower {
    fn name(&self) -> &str {
        &self.name
    }

    fn propose(&mut self, input: &FollowerInput<'_>) -> Result<Proposal, String> {
        let g = input.graph;
        // The guidance being executed (earlier guidances, if given, come before it).
        let parts = clauses(current_guidance(input.guidance, input.guidance_start));
        // Each move works through one clause; the last one may be a "stop ..." clause.
        let k = input.moves.min(parts.len().saturating_sub(1));
        let clause = parts.get(k).map(String::as_str).unwrap_or("");
        let wants_stop = clause.to_ascii_lowercase().starts_with("stop") || input.moves > parts.len().max(1);
        let want_dir = clause_direction(clause);
        let candidates: Vec<NodeIx> = g.neighbours(input.current).iter().map(|&(n, _)| n).collect();
        let logits = candidates
            .iter()
            .map(|&n| {
                let turn = geometry::relative_heading(input.heading, g.heading(input.current, n));
                let dir = describe_move(turn, g.height_change(input.current, n));
                let mut score = 0.0;
                if Some(dir) == want_dir {
                    score += self.direction_weight;
                }
                if (input.objects_at)(n).iter().any(|o| mentions(clause, o)) {
                    score += self.object_weight;
                }
                if input.visited.contains(&n) {
                    score -= self.revisit_penalty;
                }
                // Prefer smaller turns among equals, as a follower trained on R2R does.
                score - 0.1 * turn.abs()
            })
            .collect();
        let here = (input.objects_at)(input.current);
        let stop = if wants_stop {
            if here.iter().any(|o| mentions(clause, o))
                || !parts.iter().any(|p| p.to_ascii_lowercase().starts_with("stop"))
            {
                self.direction_weight + self.object_weight
            } else {
                self.object_weight
            }
        } else {
            -1.0
        };
        Ok(Proposal {
            candidates,
            logits,
            stop,
        })
    }
}
