//! Paired comparison of two runs over the episodes both scored: per metric, the difference
//! B − A with its bootstrap interval, and a test of "no difference".
//!
//! - The interval resamples the common episodes' paired differences `b_i − a_i`, over
//!   episodes or over scans as [`super::stats::resolve`] decides (scans by default where
//!   episodes share scans), with the seed's own stream.
//! - Success-type metrics (SR, OSR, RGS: 0 or 1 per episode) get the exact McNemar test: of
//!   the `n` discordant episodes (one run succeeds, the other fails), B wins `k`; under the
//!   null hypothesis `k ~ Binomial(n, ½)`, and the two-sided p-value is
//!   `min(1, 2 · P(X ≤ min(k, n − k)))` (scipy's `binomtest(k, n).pvalue`).
//! - The other metrics get a paired sign-flip permutation test on the differences: under the
//!   null hypothesis each difference is as likely to have the other sign, and the p-value
//!   is the share of sign patterns whose `|Σ ± d_i|` reaches the observed one (exact, all
//!   `2^m` patterns, when at most 16 differences are non-zero; else `resamples` random
//!   patterns, `(1 + hits) / (1 + resamples)`). For 0/1 metrics this test *is* McNemar's.
//! - Both treat episodes as independent. Where the interval resamples scans, `p_scans` is
//!   the same sign-flip test on the scans' summed differences (the scan-level analogue; with
//!   10 scans exact over 1,024 patterns, and never below 2/1,024).
//!
//! `significant` is true when the interval excludes 0 *and* the test rejects at the same
//! level (`p_scans` where the interval resamples scans, else `p`): the percentile bootstrap
//! alone is unreliable on a handful of episodes or scans (three successes out of three
//! resample to +100 every time, while McNemar's p is 0.25).

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;
use std::collections::HashMap;

use super::metrics::EpisodeMetrics;
use super::stats::{
    percentile_interval, resolve, scale, CiMethod, CiOptions, Interval, Resampling, Sample, StatsError,
};

/// Success-type metrics: one 0/1 value per episode.
pub const BINARY: [&str; 3] = ["sr", "osr", "rgs"];

/// Sign patterns are enumerated exactly up to this many non-zero differences (65,536).
pub const EXACT_UP_TO: usize = 16;

/// One run's scored episodes: `scans[i]` is the scan of `rows[i]`.
#[derive(Debug, Clone, Copy)]
pub struct ScoredRun<'a> {
    pub name: &'a str,
    pub rows: &'a [EpisodeMetrics],
    pub scans: &'a [String],
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CompareError {
    #[error("`{a}` and `{b}` share no scored episodes ({only_a} only in `{a}`, {only_b} only in `{b}`): there is nothing to compare")]
    NoCommonEpisodes {
        a: String,
        b: String,
        only_a: usize,
        only_b: usize,
    },
    #[error("`{a}` is {a_split} and `{b}` is {b_split}: a paired comparison needs runs of one dataset and split")]
    DifferentSplits {
        a: String,
        b: String,
        a_split: String,
        b_split: String,
    },
    #[error(transparent)]
    Options(#[from] StatsError),
}

/// Which test a metric got.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum TestKind {
    /// Exact McNemar (binomial on the discordant episodes).
    McnemarExact,
    /// Paired sign-flip permutation test.
    SignFlip,
}

impl TestKind {
    pub fn label(self) -> &'static str {
        match self {
            TestKind::McnemarExact => "McNemar (exact)",
            TestKind::SignFlip => "sign-flip",
        }
    }
}

/// Discordant episodes of a 0/1 metric.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct Discordant {
    /// A succeeds, B fails.
    pub a_only: usize,
    /// B succeeds, A fails.
    pub b_only: usize,
}

/// One metric's paired comparison (values in the summary's units: ×100 for rates).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct MetricComparison {
    pub key: &'static str,
    /// Means over the common episodes.
    pub a: f64,
    pub b: f64,
    /// `b − a`.
    pub diff: f64,
    /// The interval of `diff`.
    #[serde(flatten)]
    pub ci: Interval,
    pub test: TestKind,
    pub p: f64,
    /// Whether `p` is exact (McNemar, or every sign pattern enumerated).
    pub p_exact: bool,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub discordant: Option<Discordant>,
    /// The scan-level sign-flip test's p-value (where the interval resamples scans).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub p_scans: Option<f64>,
    /// The interval excludes 0 and the test (`p_scans`, else `p`) rejects at its level.
    pub significant: bool,
}

/// A paired comparison of run B against run A.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Comparison {
    pub a: String,
    pub b: String,
    /// Episodes scored in both.
    pub common: usize,
    pub only_a: usize,
    pub only_b: usize,
    /// Scans among the common episodes.
    pub clusters: usize,
    pub method: Resampling,
    pub requested: CiMethod,
    pub level: f64,
    pub resamples: usize,
    pub seed: u64,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub note: Option<String>,
    pub metrics: Vec<MetricComparison>,
}

impl Comparison {
    pub fn get(&self, key: &str) -> Option<&MetricComparison> {
        self.metrics.iter().find(|m| m.key == key)
    }

    /// How the intervals were made, in words.
    pub fn describe(&self) -> String {
        let over = match self.method {
            Resampling::Scans => format!("over {} scans", self.clusters),
            Resampling::Episodes => format!("over {} episodes", self.common),
        };
        format!(
            "{} % paired bootstrap {over}, {} resamples, seed {}",
            super::stats::fmt_level(self.level),
            self.resamples,
            self.seed
        )
    }

    /// The text table of `flexvln compare`.
    pub fn table(&self) -> String {
        let mut s = format!(
            "A = {}, B = {}: {} common episodes from {} scans ({} only in A, {} only in B)\n",
            self.a, self.b, self.common, self.clusters, self.only_a, self.only_b
        );
        s.push_str(&format!(
            "B − A with its {}; * = the interval excludes 0 and p{} < {}\n",
            self.describe(),
            if self.method == Resampling::Scans {
                " (scans)"
            } else {
                ""
            },
            ((1.0 - self.level) * 1e6).round() / 1e6,
        ));
        if let Some(n) = &self.note {
            s.push_str(&format!("note: {n}\n"));
        }
        s.push_str(&format!(
            "{:<6} {:>8} {:>8} {:>9}  {:<18} {:<22} {:>8} {:>9}\n",
            "metric", "A", "B", "B−A", "interval", "test", "p", "p (scans)"
        ));
        for m in &self.metrics {
            let test = match m.discordant {
                Some(d) => format!("{} {}:{}", m.test.label(), d.b_only, d.a_only),
                None if m.p_exact => format!("{} (exact)", m.test.label()),
                None => m.test.label().to_string(),
            };
            s.push_str(&format!(
                "{:<6} {:>8.2} {:>8.2} {:>8}{} {:<18} {:<22} {:>8} {:>9}\n",
                m.key.to_uppercase().replace("NDTW", "nDTW").replace("SDTW", "sDTW"),
                m.a,
                m.b,
                format!("{:+.2}", m.diff),
                if m.significant { "*" } else { " " },
                format!("[{:+.2}, {:+.2}]", m.ci.lo, m.ci.hi),
                test,
                fmt_p(m.p),
                m.p_scans.map(fmt_p).unwrap_or_else(|| "–".into())
            ));
        }
        if self.metrics.iter().any(|m| m.discordant.is_some()) {
            s.push_str("(McNemar k:l = episodes only B succeeds in : episodes only A succeeds in)\n");
        }
        s
    }
}

/// A p-value for people: 3 significant digits, `<0.0001` below.
pub fn fmt_p(p: f64) -> String {
    if p < 1e-4 {
        "<0.0001".into()
    } else if p >= 0.1 {
        format!("{p:.2}")
    } else if p >= 0.01 {
        format!("{p:.3}")
    } else {
        format!("{p:.4}")
    }
}

/// Compare run B with run A over the episodes both scored.
pub fn compare(a: ScoredRun<'_>, b: ScoredRun<'_>, opts: &CiOptions) -> Result<Comparison, CompareError> {
    opts.validate()?;
    let in_b: HashMap<&str, usize> = b
        .rows
        .iter()
        .enumerate()
        .map(|(i, r)| (r.instr_id.as_str(), i))
        .collect();
    // Common episodes in A's order (split order for scored runs); an id is paired once
    // (scored runs have no repeated id, but this is a library function).
    let mut used = vec![false; b.rows.len()];
    let pairs: Vec<(usize, usize)> = a
        .rows
        .iter()
        .enumerate()
        .filter_map(|(i, r)| {
            let j = *in_b.get(r.instr_id.as_str())?;
            (!std::mem::replace(&mut used[j], true)).then_some((i, j))
        })
        .collect();
    let common = pairs.len();
    let (only_a, only_b) = (a.rows.len() - common, b.rows.len() - common);
    if common == 0 {
        return Err(CompareError::NoCommonEpisodes {
            a: a.name.to_string(),
            b: b.name.to_string(),
            only_a,
            only_b,
        });
    }
    let pick = |run: &ScoredRun<'_>, side: fn(&(usize, usize)) -> usize| -> (Vec<EpisodeMetrics>, Vec<String>) {
        pairs
            .iter()
            .map(|p| {
                let i = side(p);
                (run.rows[i].clone(), run.scans.get(i).cloned().unwrap_or_default())
            })
            .unzip()
    };
    let (rows_a, scans) = pick(&a, |p| p.0);
    let (rows_b, _) = pick(&b, |p| p.1);
    let sa = Sample::from_rows(&rows_a, &scans);
    let sb = Sample::from_rows(&rows_b, &scans);
    let keys: Vec<&'static str> = sa.keys.iter().copied().filter(|k| sb.keys.contains(k)).collect();
    let col = |s: &Sample, k: &str| s.keys.iter().position(|x| *x == k).unwrap_or(0);
    let diff_rows: Vec<(&str, Vec<f64>)> = (0..common)
        .map(|i| {
            let d = keys
                .iter()
                .map(|k| sb.value(i, col(&sb, k)) - sa.value(i, col(&sa, k)))
                .collect();
            (scans[i].as_str(), d)
        })
        .collect();
    // Differences of finite values are finite.
    let diffs = Sample::new(keys.clone(), &diff_rows).unwrap_or_default();
    let (method, note) = resolve(opts.method, common, diffs.scans.len());
    let reps = diffs.replicates(method, opts.resamples, opts.seed);
    let (scan_sums, _) = diffs.scan_totals();
    let mean_a = sa.means();
    let mean_b = sb.means();
    let mut metrics = Vec::with_capacity(keys.len());
    for (k, key) in keys.iter().enumerate() {
        let f = scale(key);
        let (a_mean, b_mean) = (mean_a[col(&sa, key)] * f, mean_b[col(&sb, key)] * f);
        let ci = percentile_interval(&reps[k], opts.level, f);
        let binary = BINARY.contains(key)
            && (0..common).all(|i| {
                let (x, y) = (sa.value(i, col(&sa, key)), sb.value(i, col(&sb, key)));
                (x == 0.0 || x == 1.0) && (y == 0.0 || y == 1.0)
            });
        let (test, p, p_exact, discordant) = if binary {
            let b_only = (0..common).filter(|&i| diffs.value(i, k) > 0.0).count();
            let a_only = (0..common).filter(|&i| diffs.value(i, k) < 0.0).count();
            (
                TestKind::McnemarExact,
                mcnemar_exact(b_only, a_only),
                true,
                Some(Discordant { a_only, b_only }),
            )
        } else {
            let units: Vec<f64> = (0..common).map(|i| diffs.value(i, k)).collect();
            let (p, exact) = sign_flip(&units, opts.resamples, opts.seed, 1 + 2 * k as u64);
            (TestKind::SignFlip, p, exact, None)
        };
        let p_scans = (method == Resampling::Scans).then(|| {
            let units: Vec<f64> = scan_sums.iter().map(|s| s[k]).collect();
            sign_flip(&units, opts.resamples, opts.seed, 2 + 2 * k as u64).0
        });
        let significant = ci.excludes(0.0) && p_scans.unwrap_or(p) < 1.0 - opts.level;
        metrics.push(MetricComparison {
            key,
            a: a_mean,
            b: b_mean,
            diff: b_mean - a_mean,
            significant,
            ci,
            test,
            p,
            p_exact,
            discordant,
            p_scans,
        });
    }
    Ok(Comparison {
        a: a.name.to_string(),
        b: b.name.to_string(),
        common,
        only_a,
        only_b,
        clusters: diffs.scans.len(),
        method,
        requested: opts.method,
        level: opts.level,
        resamples: opts.resamples,
        seed: opts.seed,
        note,
        metrics,
    })
}

/// `ln k!` for `k = 0..=n`.
fn ln_factorials(n: usize) -> Vec<f64> {
    let mut out = Vec::with_capacity(n + 1);
    let mut acc = 0.0;
    out.push(0.0);
    for k in 1..=n {
        acc += (k as f64).ln();
        out.push(acc);
    }
    out
}

/// The exact McNemar test's two-sided p-value with `b` and `c` discordant episodes of each
/// kind: the binomial test of `b` successes in `b + c` trials at ½.
pub fn mcnemar_exact(b: usize, c: usize) -> f64 {
    let n = b + c;
    let m = b.min(c);
    if n == 0 || 2 * m == n {
        return 1.0;
    }
    let lf = ln_factorials(n);
    let ln_half_n = n as f64 * std::f64::consts::LN_2;
    // P(X ≤ m), the largest term last (m < n/2): sum in log space from the top.
    let terms: Vec<f64> = (0..=m).map(|k| lf[n] - lf[k] - lf[n - k] - ln_half_n).collect();
    let top = terms[m];
    let cdf = top.exp() * terms.iter().map(|t| (t - top).exp()).sum::<f64>();
    (2.0 * cdf).min(1.0)
}

/// The two-sided sign-flip p-value of `units` (zeros drop out) and whether it is exact;
/// `stream` separates the random patterns of different tests of one seed.
pub fn sign_flip(units: &[f64], resamples: usize, seed: u64, stream: u64) -> (f64, bool) {
    let u: Vec<f64> = units.iter().copied().filter(|x| *x != 0.0 && x.is_finite()).collect();
    let m = u.len();
    if m == 0 {
        return (1.0, true);
    }
    let observed: f64 = u.iter().sum::<f64>().abs();
    // Sums that are equal in exact arithmetic may differ in the last bits.
    let tol = 1e-10 * u.iter().map(|x| x.abs()).sum::<f64>();
    if m <= EXACT_UP_TO {
        let mut hits = 0u64;
        for mask in 0u64..(1u64 << m) {
            let t: f64 = u
                .iter()
                .enumerate()
                .map(|(i, x)| if mask >> i & 1 == 1 { -x } else { *x })
                .sum();
            if t.abs() >= observed - tol {
                hits += 1;
            }
        }
        return (hits as f64 / (1u64 << m) as f64, true);
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    rng.set_stream(stream);
    let mut hits = 0u64;
    for _ in 0..resamples {
        let mut t = 0.0;
        let mut bits = 0u64;
        for (i, x) in u.iter().enumerate() {
            if i % 64 == 0 {
                bits = rng.gen();
            }
            t += if bits >> (i % 64) & 1 == 1 { -x } else { *x };
        }
        if t.abs() >= observed - tol {
            hits += 1;
        }
    }
    ((1 + hits) as f64 / (1 + resamples) as f64, false)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rows(prefix: &str, srs: &[f64]) -> Vec<EpisodeMetrics> {
        srs.iter()
            .enumerate()
            .map(|(i, &v)| EpisodeMetrics {
                instr_id: format!("{prefix}{i}"),
                tl: 10.0 + i as f64,
                sr: Some(v),
                spl: Some(v * 0.5),
                ..Default::default()
            })
            .collect()
    }

    #[test]
    fn mcnemar_matches_hand_computed_binomial_tails() {
        assert_eq!(mcnemar_exact(0, 0), 1.0);
        assert_eq!(mcnemar_exact(3, 3), 1.0);
        // 6:0 → 2 · (1/64)
        assert!((mcnemar_exact(6, 0) - 2.0 / 64.0).abs() < 1e-15);
        assert!((mcnemar_exact(0, 6) - 2.0 / 64.0).abs() < 1e-15);
        // 9:1 → 2 · 11/1024
        assert!((mcnemar_exact(9, 1) - 22.0 / 1024.0).abs() < 1e-14);
        // 1:2 → 2 · (1 + 3)/8 = 1
        assert_eq!(mcnemar_exact(1, 2), 1.0);
        // Large n stays finite and in (0, 1].
        let p = mcnemar_exact(1500, 1700);
        assert!(p > 0.0 && p < 0.001, "{p}");
        assert!(mcnemar_exact(100_000, 0) >= 0.0);
    }

    #[test]
    fn sign_flip_is_exact_for_few_differences_and_reduces_to_mcnemar_on_0_1() {
        // Five +1 and one −1: patterns with |Σ| ≥ 4 are 2·(1 + 6) of 64.
        let u = [1.0, 1.0, 1.0, 1.0, 1.0, -1.0, 0.0, 0.0];
        let (p, exact) = sign_flip(&u, 1000, 0, 1);
        assert!(exact);
        assert!((p - 14.0 / 64.0).abs() < 1e-15);
        assert!((p - mcnemar_exact(5, 1)).abs() < 1e-15);
        assert_eq!(sign_flip(&[0.0, 0.0], 1000, 0, 1), (1.0, true));
        // Monte Carlo above 16: deterministic for a seed, near the exact McNemar value.
        let mut u = vec![1.0; 20];
        u.extend(vec![-1.0; 10]);
        let a = sign_flip(&u, 20_000, 7, 1);
        assert_eq!(a, sign_flip(&u, 20_000, 7, 1));
        assert!(!a.1);
        assert!(
            (a.0 - mcnemar_exact(20, 10)).abs() < 0.01,
            "{a:?} vs {}",
            mcnemar_exact(20, 10)
        );
    }

    #[test]
    fn identical_runs_differ_by_nothing() {
        let r = rows("e", &[1.0, 0.0, 1.0, 1.0, 0.0, 0.0]);
        let scans: Vec<String> = ["a", "a", "b", "b", "c", "c"].iter().map(|s| s.to_string()).collect();
        let run = ScoredRun {
            name: "x",
            rows: &r,
            scans: &scans,
        };
        let c = compare(run, run, &CiOptions::default()).unwrap();
        assert_eq!((c.common, c.only_a, c.only_b), (6, 0, 0));
        assert_eq!(c.method, Resampling::Scans);
        for m in &c.metrics {
            assert_eq!(m.diff, 0.0, "{}", m.key);
            assert_eq!((m.ci.lo, m.ci.hi), (0.0, 0.0));
            assert_eq!(m.p, 1.0);
            assert_eq!(m.p_scans, Some(1.0));
            assert!(!m.significant);
        }
        assert_eq!(
            c.get("sr").unwrap().discordant,
            Some(Discordant { a_only: 0, b_only: 0 })
        );
        assert_eq!(c.get("spl").unwrap().test, TestKind::SignFlip);
    }

    #[test]
    fn runs_without_common_episodes_are_refused_with_counts() {
        let (ra, rb) = (rows("a", &[1.0, 0.0]), rows("b", &[1.0]));
        let s = vec!["s".to_string(); 2];
        let e = compare(
            ScoredRun {
                name: "A",
                rows: &ra,
                scans: &s,
            },
            ScoredRun {
                name: "B",
                rows: &rb,
                scans: &s[..1],
            },
            &CiOptions::default(),
        )
        .unwrap_err();
        assert_eq!(
            e,
            CompareError::NoCommonEpisodes {
                a: "A".into(),
                b: "B".into(),
                only_a: 2,
                only_b: 1
            }
        );
        assert!(e.to_string().contains("2 only in `A`, 1 only in `B`"), "{e}");
    }

    #[test]
    fn partial_overlap_compares_the_common_episodes_only() {
        let ra = rows("e", &[0.0, 0.0, 0.0, 0.0, 1.0]);
        let mut rb = rows("e", &[1.0, 1.0, 1.0]);
        rb.push(EpisodeMetrics {
            instr_id: "other".into(),
            sr: Some(1.0),
            spl: Some(1.0),
            ..Default::default()
        });
        let sa = vec!["s".to_string(); 5];
        let sb = vec!["s".to_string(); 4];
        let c = compare(
            ScoredRun {
                name: "A",
                rows: &ra,
                scans: &sa,
            },
            ScoredRun {
                name: "B",
                rows: &rb,
                scans: &sb,
            },
            &CiOptions::default(),
        )
        .unwrap();
        assert_eq!((c.common, c.only_a, c.only_b), (3, 2, 1));
        let sr = c.get("sr").unwrap();
        assert_eq!((sr.a, sr.b, sr.diff), (0.0, 100.0, 100.0));
        assert_eq!(sr.discordant, Some(Discordant { a_only: 0, b_only: 3 }));
        assert!((sr.p - 0.25).abs() < 1e-15);
        assert_eq!(c.method, Resampling::Episodes, "one scan");
        assert!(c.note.as_deref().unwrap().contains("one scan"));
        assert!(sr.ci.excludes(0.0), "every resample of three +1s is +1");
        assert!(!sr.significant, "but McNemar's p is 0.25");
        assert!(c.table().contains("McNemar (exact) 3:0"), "{}", c.table());
    }

    #[test]
    fn repeated_ids_are_paired_once() {
        let ra = rows("e", &[1.0, 0.0]);
        let mut twice = ra.clone();
        twice.push(ra[0].clone());
        let s = vec!["s".to_string(); 3];
        let c = compare(
            ScoredRun {
                name: "A",
                rows: &twice,
                scans: &s,
            },
            ScoredRun {
                name: "B",
                rows: &ra,
                scans: &s[..2],
            },
            &CiOptions::default(),
        )
        .unwrap();
        assert_eq!((c.common, c.only_a, c.only_b), (2, 1, 0));
    }

    #[test]
    fn p_values_print_readably() {
        assert_eq!(fmt_p(1.0), "1.00");
        assert_eq!(fmt_p(0.0312), "0.031");
        assert_eq!(fmt_p(0.00196), "0.0020");
        assert_eq!(fmt_p(1e-7), "<0.0001");
    }
}
