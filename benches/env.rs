//! Benchmarks of the environment and the scorer on the real data (skipped without it).
//!
//! - `load_all_graphs`: parse all 90 connectivity files and compute every all-pairs table.
//! - `score_reverie_val_unseen`: validate and score a full REVERIE val_unseen submission
//!   (3,521 episodes) against already-loaded graphs and objects.
//! - `score_reverie_val_unseen_from_files`: the same including reading the split,
//!   BBoxes.json, the graphs and the submission from disk, as `flexvln score` does.
//!
//! Run: `cargo bench --bench env` (data from FLEXVLN_DATA or ../shared/data).

use criterion::{criterion_group, criterion_main, Criterion};
use std::time::Duration;

use flexvln::agents::baseline::{self, BaselineAgent};
use flexvln::benchmark::score::{score_entries, score_file, ScoreOptions, ScoringContext};
use flexvln::benchmark::{submission, DatasetKind};
use flexvln::datadir::DataRoot;
use flexvln::env::store::default_threads;
use flexvln::env::GraphStore;

fn data_root() -> Option<DataRoot> {
    let root = DataRoot::resolve(None);
    if root.connectivity_dir().is_dir() {
        Some(root)
    } else {
        eprintln!("no data at {}: skipping benches", root.path().display());
        None
    }
}

fn benches(c: &mut Criterion) {
    let Some(root) = data_root() else { return };
    let mut g = c.benchmark_group("env");
    g.sample_size(10).measurement_time(Duration::from_secs(10));
    g.bench_function("load_all_graphs", |b| {
        b.iter(|| {
            let store = GraphStore::open(&root.connectivity_dir()).unwrap();
            store.preload(None, default_threads()).unwrap();
            store
        })
    });

    let ctx = ScoringContext::load(&root, DatasetKind::Reverie, "val_unseen").unwrap();
    let entries = baseline::run(&ctx, BaselineAgent::Random, 0).unwrap();
    g.bench_function("score_reverie_val_unseen", |b| {
        b.iter(|| score_entries(&ctx, &entries, ScoreOptions::default(), "bench").unwrap())
    });
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("sub.json");
    std::fs::write(
        &file,
        serde_json::to_vec(&submission::to_json(DatasetKind::Reverie, &entries)).unwrap(),
    )
    .unwrap();
    g.bench_function("score_reverie_val_unseen_from_files", |b| {
        b.iter(|| {
            let ctx = ScoringContext::load(&root, DatasetKind::Reverie, "val_unseen").unwrap();
            score_file(&ctx, &file, ScoreOptions::default()).unwrap()
        })
    });
    g.finish();
}

criterion_group!(env, benches);
criterion_main!(env);
