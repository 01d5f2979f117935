//! The feature contract between the training code (`scripts/train_followers.py`) and the
//! Rust inference: for one step, one row of `width()` floats per choice, and the model
//! scores each row; a softmax over the rows of a step is the policy.
//!
//! Three model kinds, so that the ensemble is worth having:
//! - `xmodal`: the current and the next clause (bag of words over its own vocabulary)
//!   crossed with each neighbour's direction, objects and room cues;
//! - `history`: the whole instruction's bag of words and the directions of the last three
//!   moves, for a model that keeps track of what was already done;
//! - `topo`: a topological-map model in the spirit of DUET: it scores every unvisited
//!   viewpoint next to the map (the frontier), not only the neighbours, and its choice is
//!   executed as the first hop of the shortest path there — so it can backtrack.
//!
//! Every row holds the same blocks in the same order (documented in [`ROW_FEATURES`]); a
//! model's `meta.json` records its kind, width and vocabulary size, and loading refuses a
//! model whose width does not match this code.
//!
//! **Concatenated guidance** (the paper's "map + multi" default): the text a follower gets is
//! every guidance so far, joined, and `start` says where the guidance being executed begins.
//! Its progress features (the clause pointer, words, clauses, expected moves, distance
//! travelled) are those of that guidance, so a new guidance starts at its own first clause;
//! the earlier guidances stay in the text as context (their own match block, their words and
//! clause counts, the distance walked before; and a bag of words for `history`).
//!
//! **What the text is** ([`TextKind`]): a whole instruction as a dataset gives it (the
//! follower-only runs: R2R, REVERIE's `instructions_l` and its short high-level
//! instructions) or a planner's guidance (the pipeline). Trained on both, a model learns
//! that a short guidance ends after its few moves, and without this flag it stopped as
//! early after a short *instruction* too (version 2: REVERIE high-level SR 16.84 → 5.88).

use std::collections::HashMap;
use std::f64::consts::PI;
use std::path::Path;

use super::text::{self, overlap, room_cued};
use super::world::ScanPlaces;
use crate::env::{describe_move, geometry, MoveDirection, NavGraph, NodeIx};

/// The feature-extraction version: bump it whenever any feature changes, and retrain.
///
/// - v1: the clause pointer ran over the whole text, so with concatenated guidance a new
///   guidance started at clause 0 of the first one; the splitter tried only the first
///   occurrence of each connective; the vocabulary held function words.
/// - v2: features of the current guidance, earlier guidances as context (see the module
///   doc); every connective occurrence is tried; no function words in the vocabulary.
/// - v3: `is_instruction`: whether the text is a whole dataset instruction or a planner's
///   guidance ([`TextKind`]).
pub const FEATURE_VERSION: u32 = 3;

/// What the text a follower gets is: it is told, because the two end differently (a
/// planner's guidance after its few moves, a dataset instruction where it says).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum TextKind {
    /// A whole navigation instruction as the dataset gives it (follower-only runs).
    Instruction,
    /// The planner's guidance, after the earlier ones when they are concatenated (the
    /// pipeline); the default.
    #[default]
    Guidance,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ModelKind {
    Xmodal,
    History,
    Topo,
}

impl ModelKind {
    pub const ALL: [ModelKind; 3] = [ModelKind::Xmodal, ModelKind::History, ModelKind::Topo];

    pub fn name(self) -> &'static str {
        match self {
            ModelKind::Xmodal => "xmodal",
            ModelKind::History => "history",
            ModelKind::Topo => "topo",
        }
    }

    pub fn parse(s: &str) -> Option<ModelKind> {
        ModelKind::ALL.into_iter().find(|k| k.name() == s)
    }

    /// How many bag-of-words blocks a row carries.
    fn bow_blocks(self) -> usize {
        match self {
            ModelKind::Xmodal => 2,  // current clause, next clause
            ModelKind::History => 2, // the current guidance, the earlier guidances
            ModelKind::Topo => 2,    // current clause, last clause
        }
    }
}

/// Names of the per-row features before the model-specific blocks (for `meta.json`).
pub const ROW_FEATURES: [&str; 54] = [
    "is_stop",
    "sin_turn",
    "cos_turn",
    "abs_turn",
    "dz",
    "distance",
    "dir_forward",
    "dir_left",
    "dir_right",
    "dir_around",
    "dir_up",
    "dir_down",
    "visited",
    "is_previous",
    "degree",
    "unvisited_neighbours",
    "region_change",
    "region_known",
    // match blocks for S in (current clause, next clause, last clause of the current guidance,
    // the current guidance, the earlier guidances):
    "cur_dir",
    "cur_obj_dir",
    "cur_obj_at",
    "cur_room",
    "cur_region_words",
    "next_dir",
    "next_obj_dir",
    "next_obj_at",
    "next_room",
    "next_region_words",
    "last_dir",
    "last_obj_dir",
    "last_obj_at",
    "last_room",
    "last_region_words",
    "guid_dir",
    "guid_obj_dir",
    "guid_obj_at",
    "guid_room",
    "guid_region_words",
    "earlier_dir",
    "earlier_obj_dir",
    "earlier_obj_at",
    "earlier_room",
    "earlier_region_words",
    // context, the same on every row of a step (words, clauses, travelled, pointer of the
    // current guidance):
    "moves",
    "words",
    "clauses",
    "travelled",
    "pointer",
    "overshoot",
    "at_start",
    "earlier_words",
    "earlier_clauses",
    "travelled_before",
    "is_instruction",
];
const CONTEXT_EXTRA: [&str; 3] = ["stop_in_cur", "stop_in_next", "expected_moves"];
const HISTORY_EXTRA: usize = 6 * 3 + 3; // last three move directions, sin/cos of last turn, same-as-last flag
const TOPO_EXTRA: usize = 3; // path distance, hops, adjacent to current

/// A model's vocabulary: one word per line (`vocab.txt`), bag-of-words index = line.
#[derive(Debug, Clone, PartialEq)]
pub struct Vocab {
    pub words: Vec<String>,
    index: HashMap<String, usize>,
}

impl Vocab {
    pub fn new(words: Vec<String>) -> Vocab {
        let index = words.iter().enumerate().map(|(i, w)| (w.clone(), i)).collect();
        Vocab { words, index }
    }

    pub fn load(path: &Path) -> Result<Vocab, String> {
        let text = std::fs::read_to_string(path).map_err(|e| format!("{}: {e}", path.display()))?;
        let words: Vec<String> = text
            .lines()
            .map(str::trim)
            .filter(|l| !l.is_empty())
            .map(str::to_string)
            .collect();
        if words.is_empty() {
            return Err(format!(
                "{}: empty vocabulary (expected one word per line)",
                path.display()
            ));
        }
        Ok(Vocab::new(words))
    }

    /// The `size` most frequent tokens of `texts` that are not function words (ties by
    /// word), for training.
    pub fn build<'a>(texts: impl Iterator<Item = &'a str>, size: usize) -> Vocab {
        let mut counts: HashMap<String, usize> = HashMap::new();
        for t in texts {
            for w in text::tokens(t).into_iter().filter(|w| !text::is_function_word(w)) {
                *counts.entry(w).or_default() += 1;
            }
        }
        let mut all: Vec<(String, usize)> = counts.into_iter().collect();
        all.sort_by(|a, b| b.1.cmp(&a.1).then_with(|| a.0.cmp(&b.0)));
        Vocab::new(all.into_iter().take(size).map(|(w, _)| w).collect())
    }

    pub fn len(&self) -> usize {
        self.words.len()
    }

    pub fn is_empty(&self) -> bool {
        self.words.is_empty()
    }

    fn bag(&self, tokens: &[String], out: &mut [f32]) {
        for t in tokens {
            if let Some(&i) = self.index.get(t) {
                out[i] = 1.0;
            }
        }
    }
}

/// An instruction parsed once and reused for every step: the guidance being executed and,
/// with concatenated guidance, the earlier ones before it.
#[derive(Debug, Clone)]
pub struct ParsedInstruction {
    /// Tokens of the current guidance.
    pub words: Vec<String>,
    /// Clauses of the earlier guidances, then of the current one (at least one).
    pub clauses: Vec<Clause>,
    /// Index in `clauses` of the current guidance's first clause.
    pub first: usize,
    /// The current guidance as one clause.
    all: Clause,
    /// The earlier guidances as one clause (empty for the first guidance).
    earlier: Clause,
    /// A dataset instruction or a planner's guidance.
    pub kind: TextKind,
}

#[derive(Debug, Clone, Default)]
pub struct Clause {
    pub tokens: Vec<String>,
    pub directions: Vec<MoveDirection>,
    pub rooms: Vec<&'static str>,
    pub stop: bool,
}

impl Clause {
    fn of(tokens: Vec<String>) -> Clause {
        let directions = text::directions(&tokens);
        let rooms = text::rooms(&tokens);
        let stop = tokens.iter().any(|t| t == "stop" || t == "wait");
        Clause {
            tokens,
            directions,
            rooms,
            stop,
        }
    }
}

impl ParsedInstruction {
    /// One text, all of it current: a dataset instruction, or a first guidance.
    pub fn parse(text: &str, kind: TextKind) -> ParsedInstruction {
        ParsedInstruction::parse_at(text, 0, kind)
    }

    /// `text` is every guidance so far, joined; the current one begins at byte `start` (0
    /// when `text` is a single guidance). The two parts are split into clauses apart, so a
    /// guidance boundary is always a clause boundary. A `start` past the end or inside a
    /// character is moved back to the nearest boundary.
    pub fn parse_at(text: &str, start: usize, kind: TextKind) -> ParsedInstruction {
        let mut start = start.min(text.len());
        while !text.is_char_boundary(start) {
            start -= 1;
        }
        let (before, current) = text.split_at(start);
        let clauses_of =
            |t: &str| -> Vec<Clause> { text::clauses(t).iter().map(|c| Clause::of(text::tokens(c))).collect() };
        let mut clauses = clauses_of(before);
        let first = clauses.len();
        clauses.extend(clauses_of(current));
        if clauses.len() == first {
            clauses.push(Clause::default());
        }
        let words = text::tokens(current);
        ParsedInstruction {
            all: Clause::of(words.clone()),
            earlier: Clause::of(text::tokens(before)),
            words,
            clauses,
            first,
            kind,
        }
    }

    /// The current guidance's clauses.
    pub fn current(&self) -> &[Clause] {
        &self.clauses[self.first..]
    }

    /// The earlier guidances' clauses.
    pub fn earlier(&self) -> &[Clause] {
        &self.clauses[..self.first]
    }

    /// Moves an R2R-style instruction of the current guidance's length usually takes.
    pub fn expected_moves(&self) -> f64 {
        (self.words.len() as f64 / 5.5).clamp(2.0, 8.0)
    }

    /// The clause index (into `clauses`) the agent is probably executing after `moves` moves
    /// of the current guidance: from the current guidance's first clause to its last.
    pub fn pointer(&self, moves: usize) -> usize {
        let n = self.clauses.len() - self.first;
        self.first + ((moves as f64 * n as f64 / self.expected_moves()).floor() as usize).min(n - 1)
    }
}

/// One step's state, as the follower sees it.
pub struct StepState<'a> {
    pub graph: &'a NavGraph,
    pub places: &'a ScanPlaces,
    pub current: NodeIx,
    /// Heading (radians) the agent faces.
    pub heading: f64,
    /// Moves already made for the current guidance.
    pub moves: usize,
    /// The trajectory so far (the map: all guidances when it is kept), oldest first, ending
    /// at `current`; its last `moves` moves are the current guidance's.
    pub visited: &'a [NodeIx],
}

/// What a row stands for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RowTarget {
    Stop,
    /// Move to a neighbour (xmodal, history) or go to a frontier viewpoint (topo).
    Node(NodeIx),
}

/// The rows of one step.
#[derive(Debug, Clone, PartialEq)]
pub struct StepRows {
    pub width: usize,
    pub data: Vec<f32>,
    pub targets: Vec<RowTarget>,
}

/// A model's feature layout: its kind and vocabulary.
#[derive(Debug, Clone)]
pub struct FeatureSpec {
    pub kind: ModelKind,
    pub vocab: Vocab,
}

struct Matches {
    dir: bool,
    obj_dir: usize,
    obj_at: usize,
    room: bool,
    region_words: usize,
}

impl FeatureSpec {
    pub fn width(&self) -> usize {
        let extra = match self.kind {
            ModelKind::Xmodal => 0,
            ModelKind::History => HISTORY_EXTRA,
            ModelKind::Topo => TOPO_EXTRA,
        };
        ROW_FEATURES.len() + CONTEXT_EXTRA.len() + extra + self.kind.bow_blocks() * self.vocab.len()
    }

    /// The rows for one step: for xmodal/history the neighbours (graph order) then stop;
    /// for topo the frontier viewpoints (graph order of first discovery) then stop.
    pub fn rows(&self, ins: &ParsedInstruction, s: &StepState<'_>) -> StepRows {
        let g = s.graph;
        let targets: Vec<RowTarget> = match self.kind {
            ModelKind::Xmodal | ModelKind::History => g
                .neighbours(s.current)
                .iter()
                .map(|&(n, _)| RowTarget::Node(n))
                .chain([RowTarget::Stop])
                .collect(),
            ModelKind::Topo => frontier(g, s.visited, s.current)
                .into_iter()
                .map(RowTarget::Node)
                .chain([RowTarget::Stop])
                .collect(),
        };
        let width = self.width();
        let mut data = vec![0f32; width * targets.len()];
        let k = ins.pointer(s.moves);
        let cur = &ins.clauses[k];
        let empty = Clause::default();
        let next = ins.clauses.get(k + 1).unwrap_or(&empty);
        let last = ins.clauses.last().unwrap_or(&empty);
        let texts: [&Clause; 5] = [cur, next, last, &ins.all, &ins.earlier];
        // The current guidance's moves are the last `moves` of the trajectory.
        let split = s.visited.len().saturating_sub(s.moves + 1);
        let travelled = g.path_length(&s.visited[split..]);
        let travelled_before = g.path_length(&s.visited[..(split + 1).min(s.visited.len())]);
        let n_current = ins.current().len();
        let expected = ins.expected_moves();
        let previous = s.visited.len().checked_sub(2).map(|i| s.visited[i]);
        for (r, target) in targets.iter().enumerate() {
            let row = &mut data[r * width..(r + 1) * width];
            let mut f = 0usize;
            let mut put = |row: &mut [f32], v: f64| {
                row[f] = v as f32;
                f += 1;
            };
            match *target {
                RowTarget::Stop => {
                    put(row, 1.0);
                    for _ in 0..17 {
                        put(row, 0.0);
                    }
                    let here = s.places.get(s.current);
                    for t in texts {
                        let m = Matches {
                            dir: false,
                            obj_dir: 0,
                            obj_at: overlap(&t.tokens, &here.objects),
                            room: room_cued(&t.rooms, &here.objects) || room_cued(&t.rooms, &here.region_words),
                            region_words: overlap(&t.tokens, &here.region_words),
                        };
                        put_matches(row, &mut put, &m);
                    }
                }
                RowTarget::Node(n) => {
                    // For topo, a frontier node is judged from the visited node it hangs off.
                    let from = if g.is_neighbour(s.current, n) {
                        s.current
                    } else {
                        parent(g, s.visited, n).unwrap_or(s.current)
                    };
                    let facing = if from == s.current {
                        s.heading
                    } else {
                        arrival_heading(g, s.visited, from).unwrap_or(s.heading)
                    };
                    let heading = g.heading(from, n);
                    let turn = geometry::relative_heading(facing, heading);
                    let dz = g.height_change(from, n);
                    let dir = describe_move(turn, dz);
                    put(row, 0.0);
                    put(row, turn.sin());
                    put(row, turn.cos());
                    put(row, turn.abs() / PI);
                    put(row, dz.clamp(-3.0, 3.0));
                    put(row, g.distance(from, n).min(10.0) / 3.0);
                    for d in DIRECTIONS {
                        put(row, (dir == d) as u8 as f64);
                    }
                    put(row, s.visited.contains(&n) as u8 as f64);
                    put(row, (Some(n) == previous) as u8 as f64);
                    put(row, g.neighbours(n).len() as f64 / 8.0);
                    put(
                        row,
                        g.neighbours(n).iter().filter(|(m, _)| !s.visited.contains(m)).count() as f64 / 8.0,
                    );
                    let (pf, pn) = (s.places.get(from), s.places.get(n));
                    put(
                        row,
                        (pf.region.is_some() && pn.region.is_some() && pf.region != pn.region) as u8 as f64,
                    );
                    put(row, pn.region.is_some() as u8 as f64);
                    let bin = (geometry::wrap_tau(heading) / (PI / 6.0)).round() as usize % 12;
                    let toward: Vec<String> = [11, 0, 1]
                        .iter()
                        .flat_map(|d| pf.by_heading[(bin + d) % 12].iter().cloned())
                        .collect();
                    for t in texts {
                        let m = Matches {
                            dir: t.directions.contains(&dir),
                            obj_dir: overlap(&t.tokens, &toward),
                            obj_at: overlap(&t.tokens, &pn.objects),
                            room: room_cued(&t.rooms, &pn.objects) || room_cued(&t.rooms, &pn.region_words),
                            region_words: overlap(&t.tokens, &pn.region_words),
                        };
                        put_matches(row, &mut put, &m);
                    }
                }
            }
            // Context.
            put(row, s.moves as f64 / 6.0);
            put(row, ins.words.len() as f64 / 40.0);
            put(row, n_current as f64 / 8.0);
            put(row, travelled / 15.0);
            put(row, (k - ins.first) as f64 / n_current as f64);
            put(row, (s.moves as f64 - expected) / 3.0);
            put(row, (s.moves == 0) as u8 as f64);
            put(row, ins.earlier.tokens.len() as f64 / 40.0);
            put(row, ins.earlier().len() as f64 / 8.0);
            put(row, travelled_before / 15.0);
            put(row, (ins.kind == TextKind::Instruction) as u8 as f64);
            put(row, cur.stop as u8 as f64);
            put(row, next.stop as u8 as f64);
            put(row, expected / 8.0);
            // Model-specific blocks.
            match self.kind {
                ModelKind::Xmodal => {}
                ModelKind::History => {
                    let dirs = past_directions(g, s.visited);
                    for back in 0..3 {
                        let d = dirs.len().checked_sub(back + 1).map(|i| dirs[i]);
                        for dd in DIRECTIONS {
                            put(row, (d == Some(dd)) as u8 as f64);
                        }
                    }
                    let last_turn = last_turn(g, s.visited);
                    put(row, last_turn.sin());
                    put(row, last_turn.cos());
                    let same = match (*target, dirs.last()) {
                        (RowTarget::Node(n), Some(&d)) => {
                            describe_move(
                                geometry::relative_heading(s.heading, g.heading(s.current, n)),
                                g.height_change(s.current, n),
                            ) == d
                        }
                        _ => false,
                    };
                    put(row, same as u8 as f64);
                }
                ModelKind::Topo => match *target {
                    RowTarget::Node(n) => {
                        let (d, hops) = match g.shortest_path(s.current, n) {
                            Some(p) => (g.path_length(&p), p.len().saturating_sub(1)),
                            None => (20.0, 10),
                        };
                        put(row, d.min(20.0) / 10.0);
                        put(row, hops.min(10) as f64 / 5.0);
                        put(row, g.is_neighbour(s.current, n) as u8 as f64);
                    }
                    RowTarget::Stop => {
                        for _ in 0..3 {
                            put(row, 0.0);
                        }
                    }
                },
            }
            let v = self.vocab.len();
            let blocks: Vec<&[String]> = match self.kind {
                ModelKind::Xmodal => vec![&cur.tokens, &next.tokens],
                ModelKind::History => vec![&ins.words, &ins.earlier.tokens],
                ModelKind::Topo => vec![&cur.tokens, &last.tokens],
            };
            for b in blocks {
                self.vocab.bag(b, &mut row[f..f + v]);
                f += v;
            }
            debug_assert_eq!(f, width);
        }
        StepRows { width, data, targets }
    }
}

fn put_matches(row: &mut [f32], put: &mut impl FnMut(&mut [f32], f64), m: &Matches) {
    put(row, m.dir as u8 as f64);
    put(row, m.obj_dir.min(3) as f64 / 3.0);
    put(row, m.obj_at.min(3) as f64 / 3.0);
    put(row, m.room as u8 as f64);
    put(row, m.region_words.min(3) as f64 / 3.0);
}

pub const DIRECTIONS: [MoveDirection; 6] = [
    MoveDirection::GoForward,
    MoveDirection::TurnLeft,
    MoveDirection::TurnRight,
    MoveDirection::TurnAround,
    MoveDirection::GoUpstairs,
    MoveDirection::GoDownstairs,
];

/// Unvisited viewpoints adjacent to the visited ones, in order of discovery.
pub fn frontier(g: &NavGraph, visited: &[NodeIx], current: NodeIx) -> Vec<NodeIx> {
    let mut out: Vec<NodeIx> = Vec::new();
    // The current viewpoint's neighbours first, then older ones.
    let order = std::iter::once(current).chain(visited.iter().rev().copied());
    for v in order {
        for &(n, _) in g.neighbours(v) {
            if n != current && !visited.contains(&n) && !out.contains(&n) {
                out.push(n);
            }
        }
    }
    out
}

/// The most recently visited neighbour of `n`.
fn parent(g: &NavGraph, visited: &[NodeIx], n: NodeIx) -> Option<NodeIx> {
    visited.iter().rev().copied().find(|&v| g.is_neighbour(v, n))
}

/// The heading the agent had on arriving at `v` (the last time), if it arrived by a move.
fn arrival_heading(g: &NavGraph, visited: &[NodeIx], v: NodeIx) -> Option<f64> {
    let i = visited.iter().rposition(|&x| x == v)?;
    let prev = *visited.get(i.checked_sub(1)?)?;
    Some(g.heading(prev, v))
}

fn past_directions(g: &NavGraph, visited: &[NodeIx]) -> Vec<MoveDirection> {
    let mut out = Vec::new();
    let mut facing: Option<f64> = None;
    for w in visited.windows(2) {
        let h = g.heading(w[0], w[1]);
        let turn = facing.map(|f| geometry::relative_heading(f, h)).unwrap_or(0.0);
        out.push(describe_move(turn, g.height_change(w[0], w[1])));
        facing = Some(h);
    }
    out
}

fn last_turn(g: &NavGraph, visited: &[NodeIx]) -> f64 {
    match visited.len() {
        0..=2 => 0.0,
        n => geometry::relative_heading(
            g.heading(visited[n - 3], visited[n - 2]),
            g.heading(visited[n - 2], visited[n - 1]),
        ),
    }
}

/// Scores of a step's rows → logits over the current neighbours (graph order) and stop.
/// For topo, a neighbour's logit is the best score among the frontier viewpoints whose
/// shortest path from here starts with it; a neighbour that leads to none gets the lowest
/// score minus 5.
pub fn to_logits(g: &NavGraph, current: NodeIx, rows: &StepRows, scores: &[f32]) -> (Vec<NodeIx>, Vec<f64>, f64) {
    let candidates: Vec<NodeIx> = g.neighbours(current).iter().map(|&(n, _)| n).collect();
    let mut stop = f64::NEG_INFINITY;
    let mut logits = vec![f64::NEG_INFINITY; candidates.len()];
    let min = scores.iter().copied().fold(f32::INFINITY, f32::min) as f64;
    for (t, &s) in rows.targets.iter().zip(scores) {
        match *t {
            RowTarget::Stop => stop = s as f64,
            RowTarget::Node(n) => {
                let first = if g.is_neighbour(current, n) {
                    Some(n)
                } else {
                    g.shortest_path(current, n).and_then(|p| p.get(1).copied())
                };
                if let Some(i) = first.and_then(|f| candidates.iter().position(|&c| c == f)) {
                    logits[i] = logits[i].max(s as f64);
                }
            }
        }
    }
    for l in &mut logits {
        if !l.is_finite() {
            *l = min - 5.0;
        }
    }
    if !stop.is_finite() {
        stop = min - 5.0;
    }
    (candidates, logits, stop)
}

/// The names of a model's features, in row order (for `meta.json`).
pub fn feature_names(spec: &FeatureSpec) -> Vec<String> {
    let mut names: Vec<String> = ROW_FEATURES
        .iter()
        .chain(CONTEXT_EXTRA.iter())
        .map(|s| s.to_string())
        .collect();
    match spec.kind {
        ModelKind::Xmodal => {}
        ModelKind::History => {
            for back in 1..=3 {
                for d in DIRECTIONS {
                    names.push(format!("move-{back}_{}", d.phrase().replace(' ', "_")));
                }
            }
            names.extend(["last_turn_sin", "last_turn_cos", "same_as_last"].map(String::from));
        }
        ModelKind::Topo => names.extend(["path_distance", "hops", "adjacent"].map(String::from)),
    }
    let blocks: &[&str] = match spec.kind {
        ModelKind::Xmodal => &["cur", "next"],
        ModelKind::History => &["guid", "earlier"],
        ModelKind::Topo => &["cur", "last"],
    };
    for b in blocks {
        names.extend(spec.vocab.words.iter().map(|w| format!("bow_{b}_{w}")));
    }
    names
}

#[cfg(test)]
mod tests {
    use super::*;

    fn words(c: &Clause) -> String {
        c.tokens.join(" ")
    }

    #[test]
    fn a_new_guidance_starts_at_its_own_first_clause_with_the_earlier_ones_as_context() {
        let first = "Go forward past the table, turn left at the door.";
        let second = "Go up the stairs and stop at the lamp.";
        let text = format!("{first} {second}");
        let ins = ParsedInstruction::parse_at(&text, first.len() + 1, TextKind::Guidance);
        // The second guidance's first clause at its first move (v1 pointed at clause 0 of
        // the whole text: "go forward past the table").
        assert_eq!(words(&ins.clauses[ins.pointer(0)]), "go up the stair");
        assert_eq!(ins.pointer(0), ins.first);
        assert_eq!(ins.first, 2);
        // It runs through the current guidance only, and ends at its last clause.
        assert_eq!(words(&ins.clauses[ins.pointer(99)]), "stop at the lamp");
        assert_eq!(ins.current().len(), 2);
        assert_eq!(ins.earlier().len(), 2);
        // Progress is that of the current guidance; the earlier words stay as context.
        assert_eq!(ins.words, text::tokens(second));
        assert_eq!(ins.earlier.tokens, text::tokens(first));
        assert_eq!(
            ins.expected_moves(),
            ParsedInstruction::parse(second, TextKind::Guidance).expected_moves()
        );
        // A single guidance is all current; offsets past the end or inside a character are
        // moved back to a boundary.
        let one = ParsedInstruction::parse(&text, TextKind::Instruction);
        assert_eq!((one.first, one.pointer(0)), (0, 0));
        assert_eq!(ParsedInstruction::parse_at(&text, 10_000, TextKind::Guidance).first, 4);
        let accented = "Go past the café. Stop.";
        let at = accented.find('é').unwrap() + 1; // inside the two bytes of é
        assert_eq!(ParsedInstruction::parse_at(accented, at, TextKind::Guidance).first, 1);
    }

    #[test]
    fn function_words_stay_out_of_the_vocabulary() {
        let v = Vocab::build(["Walk to the door and turn left at the table."].into_iter(), 10);
        assert!(!v.words.iter().any(|w| ["the", "to", "and", "at"].contains(&w.as_str())));
        assert!(v.words.contains(&"left".to_string()) && v.words.contains(&"door".to_string()));
    }
}
