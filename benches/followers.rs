//! Follower inference per step, per trained model: the step's rows (features computed from
//! the instruction, the graph, the objects and the regions) and one ONNX Runtime run, on
//! real R2R val_unseen states (each model walks the first episodes; every step is timed).
//! Target: ≤ 2 ms per step per model on 2 cores, so the followers never bottleneck the
//! pipeline. Also times the three together (what one ensemble step costs in sequence).
//!
//! Run: `cargo bench --bench followers` (needs the shared data and ORT_DYLIB_PATH).

use std::sync::Arc;
use std::time::Instant;

use flexvln::agents::flexvln::followers::model::{followers_root, FollowerModel, OnnxFollower};
use flexvln::agents::flexvln::followers::spec::TRAINED;
use flexvln::agents::flexvln::followers::world::{FollowerWorld, RegionIndex};
use flexvln::agents::flexvln::followers::{Follower, FollowerInput, TextKind};
use flexvln::benchmark::objects::ObjectIndex;
use flexvln::benchmark::score::ScoringContext;
use flexvln::benchmark::DatasetKind;
use flexvln::datadir::DataRoot;

fn main() {
    let root = DataRoot::resolve(None);
    let ctx = ScoringContext::load(&root, DatasetKind::R2r, "val_unseen").expect("R2R val_unseen");
    let objects = ObjectIndex::load(&root.reverie_bboxes()).expect("BBoxes.json");
    let regions = RegionIndex::load(&root).expect("regions");
    let world = Arc::new(FollowerWorld::build(&ctx.graphs, &objects, &regions));
    let episodes = &ctx.episodes[..300.min(ctx.episodes.len())];
    let mut all = 0.0;
    for name in TRAINED {
        let model = FollowerModel::load(&followers_root().join(name)).expect("model");
        let mut f = OnnxFollower::new(name.into(), model, world.clone());
        let (mut steps, mut total) = (0usize, 0.0f64);
        let mut worst = 0.0f64;
        for ep in episodes {
            let g = &ctx.graphs[&ep.scan];
            let mut cur = g.ix(&ep.start).unwrap();
            let mut heading = ep.heading;
            let mut visited = vec![cur];
            let nothing = |_| Vec::new();
            for moves in 0..15 {
                let input = FollowerInput {
                    scan: &ep.scan,
                    graph: g,
                    current: cur,
                    heading,
                    guidance: &ep.instruction,
                    guidance_start: 0,
                    kind: TextKind::Instruction,
                    moves,
                    visited: &visited,
                    objects_at: &nothing,
                };
                let t = Instant::now();
                let p = f.propose(&input).expect("propose");
                let dt = t.elapsed().as_secs_f64();
                total += dt;
                worst = worst.max(dt);
                steps += 1;
                match p.argmax() {
                    flexvln::agents::flexvln::followers::Choice::Stop => break,
                    flexvln::agents::flexvln::followers::Choice::Move(n) => {
                        heading = g.heading(cur, n);
                        cur = n;
                        visited.push(n);
                    }
                }
            }
        }
        let mean_ms = 1e3 * total / steps as f64;
        all += mean_ms;
        println!(
            "{name:>8}: {steps} steps, {mean_ms:.3} ms per step (worst {:.2} ms); target <= 2 ms",
            worst * 1e3
        );
    }
    println!("ensemble: {all:.3} ms per step for the three in sequence");
}
