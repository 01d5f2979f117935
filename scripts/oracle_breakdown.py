#!/usr/bin/env python3
"""Where an episode is lost: follower execution, stopping or grounding (docs/results.md).

For each REVERIE run directory, scores its submission per episode with `flexvln score
--per-episode` (the official metrics) and splits the episodes into

  never reached   no viewpoint of the walk is a goal viewpoint (1 - OSR): execution
  passed, not stopped   a goal was on the walk but the walk ended elsewhere (OSR - SR): stopping
  success, wrong object   SR - RGS: grounding
  success, right object   RGS

with the end reasons of the stopping losses, and, for oracle-planner runs (whose plan thoughts
say how many moves each guidance describes), how the followers executed the guidances: as many
moves as described, fewer (they stopped early) or more (they walked past the guidance's end).

  python3 scripts/oracle_breakdown.py --flexvln target/release/flexvln --data-dir ../shared/data RUN...
"""

import argparse
import collections
import json
import os
import re
import subprocess
import sys
import tempfile


def rows(flexvln, data_dir, run):
    with tempfile.TemporaryDirectory() as tmp:
        out = os.path.join(tmp, "rows.jsonl")
        cmd = [flexvln, "--data-dir", data_dir, "score", "--dataset", "reverie", "--split", "val_unseen",
               "--allow-missing", "--json", "--per-episode", out, os.path.join(run, "submission.json")]
        done = subprocess.run(cmd, capture_output=True, text=True)
        if done.returncode != 0:
            sys.exit(f"{run}: `{' '.join(cmd)}` failed: {done.stderr.strip()}")
        with open(out) as f:
            return {r["instr_id"]: r for r in map(json.loads, f)}


def records(run):
    path = os.path.join(run, "episodes.jsonl")
    with open(path) as f:
        return [json.loads(line) for line in f if line.strip()]


def pct(n, d):
    return 100.0 * n / d if d else 0.0


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--flexvln", default="flexvln", help="the flexvln binary")
    ap.add_argument("--data-dir", required=True)
    ap.add_argument("runs", nargs="+")
    a = ap.parse_args()
    for run in a.runs:
        per = rows(a.flexvln, a.data_dir, run)
        recs = records(run)
        n = len(recs)
        buckets = collections.Counter()
        stop_reasons = collections.Counter()
        for r in recs:
            m = per.get(r["instr_id"])
            if m is None:
                sys.exit(f"{run}: no score row for {r['instr_id']}")
            if m["osr"] < 0.5:
                buckets["never reached"] += 1
            elif m["sr"] < 0.5:
                buckets["passed, not stopped"] += 1
                stop_reasons[r["end_reason"]] += 1
            elif (m.get("rgs") or 0.0) < 0.5:
                buckets["success, wrong object"] += 1
            else:
                buckets["success, right object"] += 1
        sr = buckets["success, wrong object"] + buckets["success, right object"]
        print(f"{run}: {n} episodes")
        for k in ["never reached", "passed, not stopped", "success, wrong object", "success, right object"]:
            print(f"  {k:24} {buckets[k]:5}  {pct(buckets[k], n):6.2f} %")
        print(f"  SR {pct(sr, n):.2f}, OSR {pct(n - buckets['never reached'], n):.2f}, "
              f"RGS {pct(buckets['success, right object'], n):.2f}; grounding given success "
              f"{pct(buckets['success, right object'], sr):.2f} %")
        print(f"  end reasons of the passed-not-stopped: {dict(sorted(stop_reasons.items()))}")
        described = re.compile(r"^oracle: the next (\d+) moves")
        ex = collections.Counter()
        for r in recs:
            for p in r["plans"]:
                mt = described.match(p.get("thought") or "")
                if not mt:
                    continue
                want, got = int(mt.group(1)), len(p["moves"])
                ex["as described" if got == want else ("fewer" if got < want else "more")] += 1
        if ex:
            total = sum(ex.values())
            print(f"  oracle guidances: {total}, {sum(len(r['plans']) for r in recs) / n:.2f} per episode; moves "
                  + ", ".join(f"{k} {pct(v, total):.1f} %" for k, v in sorted(ex.items())))


if __name__ == "__main__":
    main()
