#!/usr/bin/env python3
"""What the paper's ablation differences (Tables IV, VI-VIII and X: 100 REVERIE val_unseen episodes from
10 scans, 10 each) would need to be significant: the figures of docs/statistics.md.

    python3 scripts/power_table.py [--sims 1000] [--resamples 1000] [--seed 0]

Needs numpy and scipy. Everything is exact (binomial sums) except section 4, a seeded
simulation. Independent of flexvln's own code on purpose: it checks the claims the docs make.
"""
import argparse
import math

import numpy as np
from scipy import stats

N = 100  # episodes of the ablation split
ALPHA = 0.05


def mcnemar_p(b, c):
    n = b + c
    return 1.0 if n == 0 else stats.binomtest(b, n, 0.5).pvalue


def max_discordant(delta):
    """The most discordant episodes at which a difference of `delta` successes is still
    significant (exact McNemar, two-sided, alpha 0.05); None if it never is."""
    best = None
    for nd in range(delta, N + 1, 2):
        b, c = (nd + delta) // 2, (nd - delta) // 2
        if mcnemar_p(b, c) < ALPHA:
            best = nd
    return best


def reject_table(n_max):
    """reject[nd] = the set of b (B-only successes) with p < alpha among nd discordant."""
    out = []
    for nd in range(n_max + 1):
        out.append(np.array([mcnemar_p(b, nd - b) < ALPHA for b in range(nd + 1)]))
    return out


def power(psi, delta, reject):
    """Exact power of the exact McNemar test on N pairs whose discordance is psi and whose
    true difference is delta (both as fractions): nd ~ Bin(N, psi), b | nd ~ Bin(nd, q)."""
    if delta >= psi:
        return float("nan")
    q = (psi + delta) / (2 * psi)
    total = 0.0
    for nd in range(N + 1):
        w = stats.binom.pmf(nd, N, psi)
        if w < 1e-15:
            continue
        b = np.arange(nd + 1)
        total += w * float((stats.binom.pmf(b, nd, q) * reject[nd]).sum())
    return total


def mdd(psi, reject, target=0.8):
    """The smallest true difference (whole points) with power >= target."""
    for d in range(1, 101):
        delta = d / 100
        if delta >= psi:
            return None
        if power(psi, delta, reject) >= target:
            return d
    return None


def n_needed(psi, delta, target=0.8):
    """Pairs needed (normal approximation of McNemar, Connor 1987) for independent episodes."""
    za, zb = stats.norm.ppf(1 - ALPHA / 2), stats.norm.ppf(target)
    return math.ceil(((za * math.sqrt(psi) + zb * math.sqrt(psi - delta**2)) / delta) ** 2)


def cluster_sim(p, rho, sims, resamples, rng, g=10, m=10):
    """Percentile-bootstrap intervals of SR over g scans x m episodes whose scans differ
    (beta-binomial, intra-scan correlation rho): median width (points) and coverage of p,
    for the scan bootstrap and for the episode bootstrap."""
    widths = {"scans": [], "episodes": []}
    cover = {"scans": 0, "episodes": 0}
    for _ in range(sims):
        if rho > 0:
            s = 1 / rho - 1
            pg = rng.beta(p * s, (1 - p) * s, size=g)
        else:
            pg = np.full(g, p)
        y = (rng.random((g, m)) < pg[:, None]).astype(float)
        sums = y.sum(axis=1)
        d = rng.integers(0, g, size=(resamples, g))
        reps = sums[d].sum(axis=1) / (g * m)
        lo, hi = np.percentile(reps, [2.5, 97.5])
        widths["scans"].append(hi - lo)
        cover["scans"] += lo <= p <= hi
        flat = y.ravel()
        d = rng.integers(0, g * m, size=(resamples, g * m))
        reps = flat[d].mean(axis=1)
        lo, hi = np.percentile(reps, [2.5, 97.5])
        widths["episodes"].append(hi - lo)
        cover["episodes"] += lo <= p <= hi
    return {k: (100 * float(np.median(widths[k])), cover[k] / sims) for k in widths}


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sims", type=int, default=1000)
    ap.add_argument("--resamples", type=int, default=1000)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    rng = np.random.default_rng(args.seed)

    print("## 1. Exact McNemar on 100 paired episodes: when is a difference significant?\n")
    print("| paper comparison (SR, 100 episodes) | Δ | most discordant episodes with p < 0.05 |")
    print("|---|---:|---:|")
    rows = [
        ("Table IV: FlexVLN 37 vs w/o verification 34", 3),
        ("Table IV: FlexVLN 37 vs w/o action space 30", 7),
        ("Table IV: FlexVLN 37 vs NavGPT 11", 26),
        ("Table VI: 4 views InternVL 37 vs w/o position 34", 3),
        ("Table VI: 37 vs 8 views BLIP-2 28", 9),
        ("Table VII: map + multi 37 vs map + single 30", 7),
        ("Table VII: map + multi 37 vs no map + single 20", 17),
        ("Table VIII: trajectory #2 37 vs no history 28", 9),
        ("Table VIII: trajectory #2 37 vs #1 33", 4),
        ("Table X: GPT-4o 39 vs GPT-4o-mini 37", 2),
    ]
    for name, delta in rows:
        nd = max_discordant(delta)
        print(f"| {name} | {delta} | {'never (even with no other disagreement)' if nd is None else nd} |")
    smallest = min(d for d in range(1, N + 1) if max_discordant(d) is not None)
    print(f"\nThe smallest difference that can reach p < 0.05 at all: {smallest} points "
          f"({smallest}:0 discordant, p = {mcnemar_p(smallest, 0):.4f}).\n")
    print("| discordant episodes | smallest significant split | its difference (points) | p |")
    print("|---:|---:|---:|---:|")
    for nd in [6, 10, 15, 20, 25, 30, 40, 50]:
        b = next(b for b in range(nd, -1, -1) if mcnemar_p(b, nd - b) >= ALPHA) + 1
        print(f"| {nd} | {b}:{nd - b} | {2 * b - nd} | {mcnemar_p(b, nd - b):.3f} |")

    print("\n## 2. Minimum detectable difference (power 0.8, two-sided α = 0.05, exact McNemar, 100 episodes)\n")
    reject = reject_table(N)
    print("| discordance ψ (share of episodes the two runs disagree on) | MDD (points) | power at Δ = 3 | power at Δ = 7 | pairs needed for Δ = 3 (independent episodes) |")
    print("|---:|---:|---:|---:|---:|")
    for psi in [0.10, 0.15, 0.20, 0.25, 0.30, 0.40]:
        m = mdd(psi, reject)
        print(f"| {psi:.2f} | {m if m is not None else '> ψ'} | {power(psi, 0.03, reject):.2f} | "
              f"{power(psi, 0.07, reject):.2f} | {n_needed(psi, 0.03):,} |")

    print("\n## 3. Paired SR difference: half-width of its 95 % interval on 100 independent episodes\n")
    print("| discordance ψ | ±1.96·sqrt(ψ − Δ²)/sqrt(100), Δ = 0.03 (points) |")
    print("|---:|---:|")
    for psi in [0.10, 0.20, 0.30, 0.40]:
        print(f"| {psi:.2f} | {196 * math.sqrt(psi - 0.03**2) / 10:.1f} |")

    print(f"\n## 4. SR ≈ 35 % on 10 scans × 10 episodes: percentile-bootstrap intervals "
          f"({args.sims} simulated splits, {args.resamples} resamples each, seed {args.seed})\n")
    print("| intra-scan correlation ρ | analytic 95 % width (points) | scan bootstrap: median width | coverage | episode bootstrap: median width | coverage |")
    print("|---:|---:|---:|---:|---:|---:|")
    for rho in [0.0, 0.05, 0.10, 0.20, 0.30]:
        res = cluster_sim(0.35, rho, args.sims, args.resamples, rng)
        analytic = 2 * 196 * math.sqrt(0.35 * 0.65 * (1 + 9 * rho) / N)
        print(f"| {rho:.2f} | {analytic:.1f} | {res['scans'][0]:.1f} | {res['scans'][1]:.3f} | "
              f"{res['episodes'][0]:.1f} | {res['episodes'][1]:.3f} |")


if __name__ == "__main__":
    main()
