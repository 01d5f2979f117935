//! The whole pipeline at full scale: REVERIE val_unseen (3,521 episodes) through `flexvln
//! eval` against the mock endpoint answering every prompt by rule (`--flexvln`) after 1 s,
//! at concurrency 256 and 512. Prints the wall time, the ideal bound (Σ over episodes of
//! their sequential LLM calls × 1 s, divided by the concurrency), their ratio, and the eval
//! process's peak memory. Targets: ratio ≥ 0.9; ≤ 1 GiB at 512.
//!
//! It also prints the schedule bound: the episodes started in the order the run started
//! them, each taking its calls × 1 s, `concurrency` at a time, with no time between calls.
//! The last wave's long episodes keep that above the ideal bound whatever the harness does;
//! wall / schedule bound is the harness's own overhead.
//!
//! Run: `cargo bench --bench pipeline` (about 5 minutes; `FLEXVLN_BENCH_EPISODES=N` for fewer).

use std::collections::HashMap;
use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};

fn main() {
    let bin = env!("CARGO_BIN_EXE_flexvln");
    let root = env!("CARGO_MANIFEST_DIR");
    let latency_s = 1.0;
    let mut mock = Command::new(bin)
        .args(["llm", "mock-server", "--flexvln", "--latency-ms", "1000"])
        .stdout(Stdio::piped())
        .spawn()
        .expect("mock server");
    let mut url = String::new();
    BufReader::new(mock.stdout.take().unwrap()).read_line(&mut url).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let config = dir.path().join("bench.toml");
    std::fs::write(
        &config,
        format!(
            "[llm.models.m]\nbase_url = \"{}\"\nmodel = \"mock-model\"\nmax_in_flight = 4096\ntimeout_s = 30\n\
             [llm.roles]\nplanner = \"m\"\nverifier = \"m\"\narbiter = \"m\"\nlocator = \"m\"\nperception = \"m\"\n\
             [llm.cache]\nmode = \"off\"\n[run]\ndataset = \"reverie\"\nsplit = \"val_unseen\"\n",
            url.trim()
        ),
    )
    .unwrap();
    let limit = std::env::var("FLEXVLN_BENCH_EPISODES").ok();
    for concurrency in [256, 512] {
        let out = dir.path().join(format!("run{concurrency}"));
        let mut args = vec![
            "-f",
            "%M",
            bin,
            "eval",
            "--config",
            config.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--concurrency",
        ];
        let c = concurrency.to_string();
        args.push(&c);
        if let Some(l) = &limit {
            args.extend(["--limit", l.as_str()]);
        }
        let t = std::time::Instant::now();
        let o = Command::new("/usr/bin/time")
            .args(&args)
            .current_dir(root)
            .env("RUST_LOG", "warn")
            .output()
            .expect("run /usr/bin/time flexvln eval");
        let wall = t.elapsed().as_secs_f64();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let peak_kb: f64 = String::from_utf8_lossy(&o.stderr)
            .lines()
            .last()
            .and_then(|l| l.trim().parse().ok())
            .unwrap_or(f64::NAN);
        // Σ critical paths: every call of an episode is sequential. An episode starts at its
        // first call (the reply's time less its latency).
        let mut calls: HashMap<String, (u64, f64)> = HashMap::new();
        for line in std::fs::read_to_string(out.join("ledger.jsonl")).unwrap().lines() {
            let v: serde_json::Value = serde_json::from_str(line).unwrap();
            if !v["cache_hit"].as_bool().unwrap_or(false) {
                let start = v["ts_ms"].as_f64().unwrap_or(0.0) - v["latency_ms"].as_f64().unwrap_or(0.0);
                let e = calls
                    .entry(v["episode_id"].as_str().unwrap_or("").to_string())
                    .or_insert((0, f64::INFINITY));
                e.0 += 1;
                e.1 = e.1.min(start);
            }
        }
        let episodes = calls.len();
        let critical: f64 = calls.values().map(|&(c, _)| c as f64 * latency_s).sum();
        let bound = critical / concurrency as f64;
        let schedule = schedule_bound(&calls, concurrency, latency_s);
        println!(
            "concurrency {concurrency}: {episodes} episodes, {} calls, wall {wall:.1} s, ideal bound {bound:.1} s, ratio {:.3} (target >= 0.9), schedule bound {schedule:.1} s (ratio {:.3}), peak memory {:.0} MiB (target <= 1024 at 512)",
            calls.values().map(|&(c, _)| c).sum::<u64>(),
            bound / wall,
            schedule / wall,
            peak_kb / 1024.0
        );
    }
    let _ = mock.kill();
    let _ = mock.wait();
}

/// The makespan of the episodes started in their start order, each `calls × latency` long,
/// `concurrency` at a time, with no gap between calls: the best any harness can do with that
/// order.
fn schedule_bound(calls: &HashMap<String, (u64, f64)>, concurrency: usize, latency_s: f64) -> f64 {
    use std::cmp::Reverse;
    let mut order: Vec<&(u64, f64)> = calls.values().collect();
    order.sort_by(|a, b| a.1.total_cmp(&b.1));
    // Slots' free times in microseconds (integers for the heap).
    let mut free: std::collections::BinaryHeap<Reverse<u64>> = (0..concurrency.max(1)).map(|_| Reverse(0)).collect();
    for &(c, _) in order {
        let Reverse(t) = free.pop().unwrap_or(Reverse(0));
        free.push(Reverse(t + (c as f64 * latency_s * 1e6) as u64));
    }
    free.into_iter().map(|Reverse(t)| t).max().unwrap_or(0) as f64 / 1e6
}
