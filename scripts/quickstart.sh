#!/usr/bin/env bash
# The main job (README "Run it"): build, check the data, and score the sanity baselines
# on the validation-unseen splits of REVERIE, R2R and CVDN-target. Idempotent.
set -euo pipefail
cd "$(dirname "$0")/.."

cargo build --release --locked
bin=target/release/flexvln
export RUST_LOG="${RUST_LOG:-warn}"
out=${FLEXVLN_OUT:-runs/quickstart}
mkdir -p "$out"

# Fetch whatever is missing (a no-op when the data root already verifies).
"$bin" data check >/dev/null 2>&1 || "$bin" data fetch --only connectivity,reverie,r2r,cvdn
"$bin" data check --only connectivity,reverie,r2r,cvdn | tail -n 1

for dataset in reverie r2r cvdn; do
    for agent in shortest random; do
        "$bin" baseline --agent "$agent" --dataset "$dataset" --split val_unseen --seed 0 \
            --out "$out/${agent}_${dataset}_val_unseen.json"
        echo "== $agent baseline"
        "$bin" score --dataset "$dataset" --split val_unseen "$out/${agent}_${dataset}_val_unseen.json"
    done
done
echo "submissions written to $out/"
