//! Confidence intervals for the aggregate metrics: a seeded percentile bootstrap, over
//! episodes or over scans (a cluster bootstrap).
//!
//! Why scans: the episodes of one scan share its layout, its objects and its difficulty, so
//! their outcomes are correlated, and VLN's unseen splits have few scans (REVERIE and R2R
//! val_unseen: 10 and 11; the ablation split: 10 scans × 10 episodes). Resampling episodes
//! as if they were independent then gives intervals that are too narrow; resampling whole
//! scans (with all their episodes) keeps the between-scan variation in.
//!
//! [`CiMethod::Auto`] (the default) resamples scans when the episodes come from at least 2
//! scans and there are at least 2 episodes per scan on average (`2 · scans ≤ episodes`), and
//! episodes otherwise: with about one episode per scan the two schemes are the same, and a
//! single scan has no between-scan variation to resample. See docs/statistics.md.
//!
//! The statistic of a resample is the one [`super::metrics::Summary`] reports: the values
//! summed over the resample's episodes, divided by their number (for the scan bootstrap a
//! ratio estimator, since scans differ in size). The interval is the percentile interval of
//! the replicates (quantiles interpolated linearly between order statistics, numpy's
//! default), in the units the summary uses (×100 for rates). Every metric of one call is
//! computed from the same resamples. Output is a function of the values, the scans, the
//! options and the seed only (ChaCha8, scans in name order), never NaN: a metric that is
//! not present in every row gets no interval.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use serde_json::{json, Value};
use std::collections::BTreeMap;

use super::metrics::{is_percentage, EpisodeMetrics};

/// Resampling asked for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum CiMethod {
    /// Scans where episodes share scans (2 · scans ≤ episodes, at least 2 scans), else episodes.
    #[default]
    Auto,
    /// Episodes, as if independent.
    Episodes,
    /// Whole scans with all their episodes (a cluster bootstrap).
    Scans,
}

impl CiMethod {
    pub const NAMES: [&'static str; 3] = ["auto", "episodes", "scans"];
}

impl std::str::FromStr for CiMethod {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "auto" => Ok(CiMethod::Auto),
            "episodes" => Ok(CiMethod::Episodes),
            "scans" => Ok(CiMethod::Scans),
            _ => Err(format!("`{s}`: expected one of auto, episodes, scans")),
        }
    }
}

/// Resampling done.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Resampling {
    Episodes,
    Scans,
}

impl Resampling {
    pub fn name(self) -> &'static str {
        match self {
            Resampling::Episodes => "episodes",
            Resampling::Scans => "scans",
        }
    }
}

/// Default number of bootstrap resamples.
pub const DEFAULT_RESAMPLES: usize = 10_000;
/// Fewer resamples make the 2.5 % and 97.5 % quantiles mostly noise.
pub const MIN_RESAMPLES: usize = 200;
/// More cost minutes on a large split for no visible gain.
pub const MAX_RESAMPLES: usize = 1_000_000;

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum StatsError {
    #[error("resamples = {0}: expected {MIN_RESAMPLES} to {MAX_RESAMPLES} (default {DEFAULT_RESAMPLES})")]
    Resamples(usize),
    #[error("confidence level {0}: expected a number strictly between 0 and 1 (e.g. 0.95)")]
    Level(f64),
}

/// How intervals are computed.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CiOptions {
    pub method: CiMethod,
    pub resamples: usize,
    pub seed: u64,
    /// Coverage, e.g. 0.95.
    pub level: f64,
}

impl Default for CiOptions {
    fn default() -> Self {
        CiOptions {
            method: CiMethod::Auto,
            resamples: DEFAULT_RESAMPLES,
            seed: 0,
            level: 0.95,
        }
    }
}

impl CiOptions {
    pub fn validate(&self) -> Result<(), StatsError> {
        if !(MIN_RESAMPLES..=MAX_RESAMPLES).contains(&self.resamples) {
            return Err(StatsError::Resamples(self.resamples));
        }
        if !(self.level > 0.0 && self.level < 1.0) {
            return Err(StatsError::Level(self.level));
        }
        Ok(())
    }
}

/// The scheme `requested` resolves to for `episodes` episodes from `scans` scans, and what a
/// reader should know about it.
pub fn resolve(requested: CiMethod, episodes: usize, scans: usize) -> (Resampling, Option<String>) {
    let shared = scans >= 2 && 2 * scans <= episodes;
    match requested {
        CiMethod::Auto if shared => (Resampling::Scans, few_scans_note(scans)),
        CiMethod::Auto if scans == 1 && episodes > 1 => (
            Resampling::Episodes,
            Some(format!(
                "all {episodes} episodes come from one scan: resampled over episodes, so the interval shows episode noise only, not how results vary between scans"
            )),
        ),
        CiMethod::Auto | CiMethod::Episodes if episodes == 1 => (
            Resampling::Episodes,
            Some("one episode: no interval can be estimated (lo = hi = the value)".into()),
        ),
        CiMethod::Auto => (Resampling::Episodes, None),
        CiMethod::Episodes if shared => (
            Resampling::Episodes,
            Some(format!(
                "resampled over episodes as asked: the {episodes} episodes come from {scans} scans, whose correlation this interval ignores (auto would resample scans)"
            )),
        ),
        CiMethod::Episodes => (Resampling::Episodes, None),
        CiMethod::Scans if scans >= 2 => (Resampling::Scans, few_scans_note(scans)),
        CiMethod::Scans => (
            Resampling::Episodes,
            Some(format!(
                "the scan bootstrap needs at least 2 scans and the episodes come from {scans}: resampled over episodes instead, so the interval shows episode noise only"
            )),
        ),
    }
}

fn few_scans_note(scans: usize) -> Option<String> {
    (scans < 5)
        .then(|| format!("only {scans} scans: the scan bootstrap's interval is coarse and tends to be too narrow"))
}

/// One metric's interval.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Interval {
    pub lo: f64,
    pub hi: f64,
    /// The standard deviation of the replicates (the bootstrap standard error).
    pub se: f64,
}

impl Interval {
    /// Whether `x` lies outside `[lo, hi]`.
    pub fn excludes(&self, x: f64) -> bool {
        x < self.lo || x > self.hi
    }
}

/// Per-episode values of several metrics, each episode with its scan.
#[derive(Debug, Clone, Default)]
pub struct Sample {
    pub keys: Vec<&'static str>,
    /// Row-major: `values[i * keys.len() + k]`, in the metric's own units (0/1, not %).
    values: Vec<f64>,
    /// Index into `scans` of each episode.
    cluster: Vec<usize>,
    /// The scans, in name order.
    pub scans: Vec<String>,
}

impl Sample {
    /// From rows of values (one per episode, `keys.len()` each) and their scans. Rows of
    /// another length, or with a non-finite value, are an error naming the row.
    pub fn new(keys: Vec<&'static str>, rows: &[(&str, Vec<f64>)]) -> Result<Sample, String> {
        let mut scans: Vec<String> = rows.iter().map(|(s, _)| s.to_string()).collect();
        scans.sort_unstable();
        scans.dedup();
        let mut values = Vec::with_capacity(rows.len() * keys.len());
        let mut cluster = Vec::with_capacity(rows.len());
        for (i, (scan, row)) in rows.iter().enumerate() {
            if row.len() != keys.len() {
                return Err(format!("row {i}: {} values for {} metrics", row.len(), keys.len()));
            }
            if let Some(k) = row.iter().position(|v| !v.is_finite()) {
                return Err(format!("row {i}: {} is not a finite number", keys[k]));
            }
            values.extend_from_slice(row);
            cluster.push(scans.binary_search_by(|s| s.as_str().cmp(scan)).unwrap_or(0));
        }
        Ok(Sample {
            keys,
            values,
            cluster,
            scans,
        })
    }

    /// The metrics of `rows` that every row has (finite), in the canonical order;
    /// `scans[i]` is the scan of `rows[i]`.
    pub fn from_rows(rows: &[EpisodeMetrics], scans: &[String]) -> Sample {
        let keys: Vec<&'static str> = match rows.first() {
            None => Vec::new(),
            Some(first) => first
                .values()
                .map(|(k, _)| k)
                .filter(|k| rows.iter().all(|r| r.values().any(|(k2, v)| k2 == *k && v.is_finite())))
                .collect(),
        };
        let table: Vec<(&str, Vec<f64>)> = rows
            .iter()
            .enumerate()
            .map(|(i, r)| {
                let scan = scans.get(i).map(String::as_str).unwrap_or("");
                let vals = keys
                    .iter()
                    .map(|k| r.values().find(|(k2, _)| k2 == k).map(|(_, v)| v).unwrap_or(0.0))
                    .collect();
                (scan, vals)
            })
            .collect();
        // Every value is finite and every row has every key, by construction.
        Sample::new(keys, &table).unwrap_or_default()
    }

    pub fn len(&self) -> usize {
        self.cluster.len()
    }

    pub fn is_empty(&self) -> bool {
        self.cluster.is_empty()
    }

    pub fn value(&self, i: usize, k: usize) -> f64 {
        self.values[i * self.keys.len() + k]
    }

    /// The mean of each metric over all episodes (in the metric's own units).
    pub fn means(&self) -> Vec<f64> {
        let k = self.keys.len();
        let mut sums = vec![0.0; k];
        for i in 0..self.len() {
            for (j, s) in sums.iter_mut().enumerate() {
                *s += self.values[i * k + j];
            }
        }
        sums.iter().map(|s| s / self.len().max(1) as f64).collect()
    }

    /// Per scan: the sum of each metric and the number of episodes.
    pub fn scan_totals(&self) -> (Vec<Vec<f64>>, Vec<usize>) {
        let k = self.keys.len();
        let mut sums = vec![vec![0.0; k]; self.scans.len()];
        let mut counts = vec![0usize; self.scans.len()];
        for (i, &c) in self.cluster.iter().enumerate() {
            counts[c] += 1;
            for (s, v) in sums[c].iter_mut().zip(&self.values[i * k..(i + 1) * k]) {
                *s += v;
            }
        }
        (sums, counts)
    }

    /// `resamples` bootstrap replicates of every metric's mean: `out[k][r]`.
    pub fn replicates(&self, scheme: Resampling, resamples: usize, seed: u64) -> Vec<Vec<f64>> {
        let k = self.keys.len();
        let mut out = vec![Vec::with_capacity(resamples); k];
        let n = self.len();
        if n == 0 || k == 0 {
            return out;
        }
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut sums = vec![0.0; k];
        match scheme {
            Resampling::Episodes => {
                for _ in 0..resamples {
                    sums.iter_mut().for_each(|s| *s = 0.0);
                    for _ in 0..n {
                        let i = rng.gen_range(0..n);
                        let row = &self.values[i * k..(i + 1) * k];
                        for (s, v) in sums.iter_mut().zip(row) {
                            *s += v;
                        }
                    }
                    for (o, s) in out.iter_mut().zip(&sums) {
                        o.push(s / n as f64);
                    }
                }
            }
            Resampling::Scans => {
                let (totals, counts) = self.scan_totals();
                let g = totals.len();
                for _ in 0..resamples {
                    sums.iter_mut().for_each(|s| *s = 0.0);
                    let mut count = 0usize;
                    for _ in 0..g {
                        let c = rng.gen_range(0..g);
                        count += counts[c];
                        for (s, v) in sums.iter_mut().zip(&totals[c]) {
                            *s += v;
                        }
                    }
                    // Every scan holds at least one episode, so count > 0.
                    for (o, s) in out.iter_mut().zip(&sums) {
                        o.push(s / count.max(1) as f64);
                    }
                }
            }
        }
        out
    }
}

/// The `p`-quantile of sorted values, interpolated linearly between order statistics
/// (numpy's default, Hyndman and Fan's type 7). 0 for no values.
pub fn quantile(sorted: &[f64], p: f64) -> f64 {
    match sorted.len() {
        0 => 0.0,
        1 => sorted[0],
        n => {
            let h = (n - 1) as f64 * p.clamp(0.0, 1.0);
            let lo = h.floor() as usize;
            let hi = (lo + 1).min(n - 1);
            sorted[lo] + (h - lo as f64) * (sorted[hi] - sorted[lo])
        }
    }
}

/// The percentile interval and standard error of replicates, scaled by `scale`.
pub fn percentile_interval(replicates: &[f64], level: f64, scale: f64) -> Interval {
    let mut v: Vec<f64> = replicates.iter().map(|x| x * scale).collect();
    v.sort_by(f64::total_cmp);
    let alpha = (1.0 - level) / 2.0;
    let n = v.len();
    let mean = v.iter().sum::<f64>() / n.max(1) as f64;
    let var = if n > 1 {
        v.iter().map(|x| (x - mean) * (x - mean)).sum::<f64>() / (n - 1) as f64
    } else {
        0.0
    };
    Interval {
        lo: quantile(&v, alpha),
        hi: quantile(&v, 1.0 - alpha),
        se: var.sqrt(),
    }
}

/// The intervals of every metric of a sample, and how they were made.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct IntervalSet {
    pub method: Resampling,
    pub requested: CiMethod,
    pub level: f64,
    pub resamples: usize,
    pub seed: u64,
    pub episodes: usize,
    /// Scans among the episodes (whatever the method).
    pub clusters: usize,
    pub note: Option<String>,
    /// Metric key → interval, in the summary's units (×100 for rates).
    pub intervals: BTreeMap<&'static str, Interval>,
}

impl IntervalSet {
    /// Bootstrap every metric of `sample`. An empty sample has no intervals.
    pub fn compute(sample: &Sample, opts: &CiOptions) -> IntervalSet {
        let (method, note) = resolve(opts.method, sample.len(), sample.scans.len());
        let reps = sample.replicates(method, opts.resamples, opts.seed);
        let intervals = sample
            .keys
            .iter()
            .zip(&reps)
            .filter(|(_, r)| !r.is_empty())
            .map(|(k, r)| (*k, percentile_interval(r, opts.level, scale(k))))
            .collect();
        IntervalSet {
            method,
            requested: opts.method,
            level: opts.level,
            resamples: opts.resamples,
            seed: opts.seed,
            episodes: sample.len(),
            clusters: sample.scans.len(),
            note,
            intervals,
        }
    }

    pub fn get(&self, key: &str) -> Option<&Interval> {
        self.intervals.get(key)
    }

    /// `flexvln score --json`'s `ci` object: per metric `{lo, hi, se, level, method,
    /// resamples, seed, clusters, episodes}` (and `note` when there is one).
    pub fn to_json(&self, order: &[&str]) -> Value {
        let mut m = serde_json::Map::new();
        for key in order {
            let Some(iv) = self.intervals.get(key) else { continue };
            let mut o = json!({
                "lo": iv.lo, "hi": iv.hi, "se": iv.se, "level": self.level,
                "method": self.method.name(), "resamples": self.resamples, "seed": self.seed,
                "clusters": self.clusters, "episodes": self.episodes,
            });
            if let Some(n) = &self.note {
                o["note"] = n.clone().into();
            }
            m.insert((*key).to_string(), o);
        }
        Value::Object(m)
    }

    /// One line saying how the intervals were made, e.g. `95 % bootstrap over 10 scans
    /// (100 episodes), 10,000 resamples, seed 0`.
    pub fn describe(&self) -> String {
        let over = match self.method {
            Resampling::Scans => format!("over {} scans ({} episodes)", self.clusters, self.episodes),
            Resampling::Episodes => format!("over {} episodes ({} scans)", self.episodes, self.clusters),
        };
        format!(
            "{} % bootstrap {over}, {} resamples, seed {}",
            fmt_level(self.level),
            self.resamples,
            self.seed
        )
    }
}

pub fn fmt_level(level: f64) -> String {
    let p = level * 100.0;
    if (p - p.round()).abs() < 1e-9 {
        format!("{}", p.round() as i64)
    } else {
        format!("{p}")
    }
}

/// 100 for rates, 1 for metres.
pub fn scale(key: &str) -> f64 {
    if is_percentage(key) {
        100.0
    } else {
        1.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample(rows: &[(&str, f64)]) -> Sample {
        let rows: Vec<(&str, Vec<f64>)> = rows.iter().map(|(s, v)| (*s, vec![*v])).collect();
        Sample::new(vec!["sr"], &rows).unwrap()
    }

    #[test]
    fn quantiles_interpolate_like_numpy() {
        let v = [1.0, 2.0, 3.0, 4.0];
        // numpy.quantile([1, 2, 3, 4], [0, 0.025, 0.5, 0.975, 1]) = 1, 1.075, 2.5, 3.925, 4
        for (p, q) in [(0.0, 1.0), (0.025, 1.075), (0.5, 2.5), (0.975, 3.925), (1.0, 4.0)] {
            assert!((quantile(&v, p) - q).abs() < 1e-12, "{p}");
        }
        assert_eq!(quantile(&[], 0.5), 0.0);
        assert_eq!(quantile(&[7.0], 0.1), 7.0);
    }

    #[test]
    fn auto_resamples_scans_only_where_episodes_share_scans() {
        assert_eq!(resolve(CiMethod::Auto, 100, 10), (Resampling::Scans, None));
        assert_eq!(resolve(CiMethod::Auto, 3521, 10).0, Resampling::Scans);
        assert_eq!(resolve(CiMethod::Auto, 72, 72), (Resampling::Episodes, None));
        assert_eq!(resolve(CiMethod::Auto, 100, 51).0, Resampling::Episodes);
        assert_eq!(resolve(CiMethod::Auto, 100, 50).0, Resampling::Scans);
        let (m, note) = resolve(CiMethod::Auto, 6, 1);
        assert_eq!(m, Resampling::Episodes);
        assert!(note.unwrap().contains("one scan"));
        let (m, note) = resolve(CiMethod::Scans, 6, 1);
        assert_eq!(m, Resampling::Episodes);
        assert!(note.unwrap().contains("at least 2 scans"));
        let (m, note) = resolve(CiMethod::Scans, 6, 3);
        assert_eq!(m, Resampling::Scans);
        assert!(note.unwrap().contains("only 3 scans"));
        assert!(resolve(CiMethod::Episodes, 100, 10).1.unwrap().contains("ignores"));
        assert!(resolve(CiMethod::Auto, 1, 1).1.unwrap().contains("one episode"));
    }

    #[test]
    fn degenerate_samples_give_finite_intervals_or_none() {
        let opts = CiOptions::default();
        // Empty: no interval, no NaN.
        let s = IntervalSet::compute(&Sample::from_rows(&[], &[]), &opts);
        assert!(s.intervals.is_empty());
        assert_eq!(s.episodes, 0);
        // One episode: a point.
        let s = IntervalSet::compute(&sample(&[("a", 1.0)]), &opts);
        assert_eq!(
            s.get("sr"),
            Some(&Interval {
                lo: 100.0,
                hi: 100.0,
                se: 0.0
            })
        );
        // All successes, many scans: a point at 100.
        let rows: Vec<(&str, f64)> = ["a", "a", "b", "b", "c", "c"].iter().map(|s| (*s, 1.0)).collect();
        let s = IntervalSet::compute(&sample(&rows), &opts);
        assert_eq!(s.method, Resampling::Scans);
        assert_eq!(
            s.get("sr"),
            Some(&Interval {
                lo: 100.0,
                hi: 100.0,
                se: 0.0
            })
        );
    }

    #[test]
    fn same_seed_same_interval_and_the_scan_bootstrap_is_wider_when_scans_differ() {
        // 10 scans × 10 episodes; scan j succeeds in j of its 10 episodes: strongly clustered.
        let mut rows = Vec::new();
        let names: Vec<String> = (0..10).map(|j| format!("s{j}")).collect();
        for (j, name) in names.iter().enumerate() {
            for i in 0..10 {
                rows.push((name.as_str(), if i < j { 1.0 } else { 0.0 }));
            }
        }
        let s = sample(&rows);
        let mut opts = CiOptions::default();
        let a = IntervalSet::compute(&s, &opts);
        let b = IntervalSet::compute(&s, &opts);
        assert_eq!(a, b, "deterministic for a seed");
        opts.seed = 1;
        let c = IntervalSet::compute(&s, &opts);
        assert_ne!(a.get("sr"), c.get("sr"), "another seed, other resamples");
        opts.method = CiMethod::Episodes;
        let e = IntervalSet::compute(&s, &opts);
        let (sa, se) = (a.get("sr").unwrap(), e.get("sr").unwrap());
        assert!(sa.lo < 45.0 && sa.hi > 45.0 && se.lo < 45.0 && se.hi > 45.0);
        assert!(sa.se > 1.3 * se.se, "scan {sa:?} vs episode {se:?}");
    }

    #[test]
    fn options_are_checked() {
        let mut o = CiOptions::default();
        assert!(o.validate().is_ok());
        o.resamples = 10;
        assert_eq!(o.validate(), Err(StatsError::Resamples(10)));
        o.resamples = 1000;
        o.level = 1.0;
        assert!(o.validate().is_err());
        o.level = f64::NAN;
        assert!(o.validate().is_err());
    }

    #[test]
    fn bad_rows_are_errors_not_panics() {
        assert!(Sample::new(vec!["sr"], &[("a", vec![1.0, 2.0])]).is_err());
        assert!(Sample::new(vec!["sr"], &[("a", vec![f64::NAN])]).is_err());
    }
}
