//! `flexvln llm bench`: N chat requests through the gateway actor at concurrency C, and what
//! came of them — the figures a user needs to size concurrency for a provider.

use actix::Addr;
use futures::StreamExt;
use serde::Serialize;
use std::collections::BTreeMap;
use std::sync::Arc;
use std::time::Instant;

use super::concurrency::InFlightReport;
use super::ledger::Ledger;
use super::request::{ChatRequest, Message};
use crate::actors::gateway::{Chat, LlmGatewayActor, Status};

#[derive(Debug, Clone)]
pub struct BenchOptions {
    /// The model key to call.
    pub model: String,
    pub requests: usize,
    pub concurrency: usize,
    /// Approximate prompt length in tokens.
    pub prompt_tokens: usize,
    pub max_tokens: Option<u32>,
    /// The configured limits, reported next to what was achieved.
    pub rpm_limit: Option<u32>,
    pub tpm_limit: Option<u64>,
}

#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct BenchReport {
    pub ok: usize,
    pub failed: usize,
    pub attempts: u64,
    pub rate_limited: u64,
    pub retries: u64,
    pub wall_s: f64,
    pub achieved_rpm: f64,
    pub achieved_tpm: f64,
    pub rpm_limit: Option<u32>,
    pub tpm_limit: Option<u64>,
    pub p50_ms: f64,
    pub p95_ms: f64,
    pub p99_ms: f64,
    pub queue_p50_ms: f64,
    pub queue_p95_ms: f64,
    pub queue_p99_ms: f64,
    pub tokens: u64,
    pub cost_usd: f64,
    /// The model's in-flight limit at the end: where an adaptive one (no rpm/tpm) settled.
    pub in_flight: Option<InFlightReport>,
    /// Failure messages by count.
    pub errors: BTreeMap<String, usize>,
}

/// The `p`-th percentile (nearest rank) of `sorted`.
pub fn percentile(sorted: &[f64], p: f64) -> f64 {
    if sorted.is_empty() {
        return 0.0;
    }
    let rank = ((p / 100.0) * sorted.len() as f64).ceil() as usize;
    sorted[rank.clamp(1, sorted.len()) - 1]
}

/// A prompt of about `tokens` tokens, distinct per request so no two share a cache key.
fn prompt(i: usize, tokens: usize) -> String {
    let mut s = format!("Request {i}. Reply with one short sentence.");
    for k in 0..tokens.saturating_sub(10) {
        s.push_str(if k % 2 == 0 { " alpha" } else { " beta" });
    }
    s
}

/// Run the benchmark against a started gateway actor whose ledger is `ledger`.
pub async fn run(gateway: &Addr<LlmGatewayActor>, ledger: &Arc<Ledger>, opts: &BenchOptions) -> BenchReport {
    let before = ledger.summary().total;
    let started = Instant::now();
    let results: Vec<_> = futures::stream::iter(0..opts.requests)
        .map(|i| {
            let mut req = ChatRequest::new(
                opts.model.clone(),
                "bench",
                vec![Message::user(prompt(i, opts.prompt_tokens))],
            );
            req.max_tokens = opts.max_tokens;
            let addr = gateway.clone();
            async move {
                match addr.send(Chat(req)).await {
                    Ok(r) => r,
                    Err(_) => Err(super::LlmError::Unavailable),
                }
            }
        })
        .buffer_unordered(opts.concurrency.max(1))
        .collect()
        .await;
    let wall_s = started.elapsed().as_secs_f64();
    let after = ledger.summary().total;
    let in_flight = match gateway.send(Status).await {
        Ok(s) => s.in_flight.get(&opts.model).cloned(),
        Err(_) => None,
    };

    let mut lat = Vec::new();
    let mut queue = Vec::new();
    let mut errors = BTreeMap::new();
    let (mut ok, mut failed, mut tokens, mut cost) = (0, 0, 0, 0.0);
    for r in &results {
        match r {
            Ok(reply) => {
                ok += 1;
                tokens += reply.usage.total();
                cost += reply.cost_usd;
                lat.push(reply.latency.as_secs_f64() * 1000.0);
                queue.push(reply.queue_wait.as_secs_f64() * 1000.0);
            }
            Err(e) => {
                failed += 1;
                *errors
                    .entry(crate::redact::mask_secrets(&e.to_string()).into_owned())
                    .or_insert(0) += 1;
            }
        }
    }
    lat.sort_by(f64::total_cmp);
    queue.sort_by(f64::total_cmp);
    let attempts = after.attempts - before.attempts;
    let per_min = |x: f64| if wall_s > 0.0 { x / wall_s * 60.0 } else { 0.0 };
    BenchReport {
        ok,
        failed,
        attempts,
        rate_limited: after.rate_limited - before.rate_limited,
        retries: attempts.saturating_sub((after.calls - before.calls) - (after.cache_hits - before.cache_hits)),
        wall_s,
        achieved_rpm: per_min(ok as f64),
        achieved_tpm: per_min(tokens as f64),
        rpm_limit: opts.rpm_limit,
        tpm_limit: opts.tpm_limit,
        p50_ms: percentile(&lat, 50.0),
        p95_ms: percentile(&lat, 95.0),
        p99_ms: percentile(&lat, 99.0),
        queue_p50_ms: percentile(&queue, 50.0),
        queue_p95_ms: percentile(&queue, 95.0),
        queue_p99_ms: percentile(&queue, 99.0),
        tokens,
        cost_usd: cost,
        in_flight,
        errors,
    }
}

impl std::fmt::Display for BenchReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        writeln!(
            f,
            "requests: {} ok, {} failed; {} attempts, {} retries, {} answered 429",
            self.ok, self.failed, self.attempts, self.retries, self.rate_limited
        )?;
        writeln!(
            f,
            "latency  p50 {:.1} ms  p95 {:.1} ms  p99 {:.1} ms",
            self.p50_ms, self.p95_ms, self.p99_ms
        )?;
        writeln!(
            f,
            "queue    p50 {:.1} ms  p95 {:.1} ms  p99 {:.1} ms",
            self.queue_p50_ms, self.queue_p95_ms, self.queue_p99_ms
        )?;
        let lim = |l: Option<f64>| l.map(|v| format!(" (limit {v:.0})")).unwrap_or_default();
        writeln!(
            f,
            "achieved {:.0} requests/min{}, {:.0} tokens/min{}",
            self.achieved_rpm,
            lim(self.rpm_limit.map(f64::from)),
            self.achieved_tpm,
            lim(self.tpm_limit.map(|t| t as f64))
        )?;
        writeln!(
            f,
            "tokens {}, cost ${:.6}, wall {:.2} s",
            self.tokens, self.cost_usd, self.wall_s
        )?;
        if let Some(l) = &self.in_flight {
            writeln!(f, "{l}")?;
        }
        for (e, n) in &self.errors {
            writeln!(f, "  {n} x {}", crate::redact::for_terminal(e))?;
        }
        Ok(())
    }
}
