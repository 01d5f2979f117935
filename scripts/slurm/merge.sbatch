#!/bin/bash
# Merge the shards of scripts/slurm/eval_array.sbatch into one run directory
# (docs/sweeps-and-sharding.md, "Slurm and Kubernetes").
# Submitted by scripts/slurm/submit.sh with --dependency=afterok:<the array job>, so it starts
# once every task of that submission succeeded; by hand:
#
#   FLEXVLN_OUT=runs/rvu FLEXVLN_SHARDS=8 sbatch --dependency=afterok:1234 scripts/slurm/merge.sbatch
#
# It merges $FLEXVLN_OUT/shard-0 .. shard-(N-1) into $FLEXVLN_OUT/merged with `flexvln merge`
# (which refuses shards of different experiments and episodes present twice, and recomputes
# the metrics from the per-episode records) and fails -- writing no merged/ -- when a shard
# is missing, or an episode is in no shard (a shard stopped early: resubmit its index), or an
# episode ended with a fatal error (budget, bad key: resume that shard). An existing merged/
# is never overwritten.
#
# Environment:
#   FLEXVLN_OUT     the sweep's directory (required: the array job's $FLEXVLN_OUT)
#   FLEXVLN_SHARDS  N, the number of shards (required)
#   FLEXVLN_BIN     the flexvln binary (default: flexvln on PATH, else
#                   $SLURM_SUBMIT_DIR/target/release/flexvln)
#   FLEXVLN_DATA    the data root (flexvln's own variable)
#SBATCH --job-name=flexvln-merge
#SBATCH --cpus-per-task=1
#SBATCH --open-mode=append
set -euo pipefail

die() {
    echo "merge: $*" >&2
    exit 1
}

cd "${SLURM_SUBMIT_DIR:-.}"
out=${FLEXVLN_OUT:?set FLEXVLN_OUT to the directory of the array job}
count=${FLEXVLN_SHARDS:?set FLEXVLN_SHARDS to the number of shards}
bin=${FLEXVLN_BIN:-}
if [ -z "$bin" ]; then
    bin=$(command -v flexvln || true)
    bin=${bin:-$PWD/target/release/flexvln}
fi
[ -x "$bin" ] || die "FLEXVLN_BIN=$bin: not an executable"
merged="$out/merged"
[ ! -e "$merged" ] || die "$merged exists: move it away to merge again (a merge is never overwritten)"

shards=()
for ((i = 0; i < count; i++)); do
    [ -f "$out/shard-$i/manifest.json" ] || die "$out/shard-$i has no run (submit its index again: FLEXVLN_ARRAY=$i scripts/slurm/submit.sh)"
    shards+=("$out/shard-$i")
done

# Into a staging directory first, renamed into place only when the merge is whole.
staging="$out/.merging-${SLURM_JOB_ID:-$$}"
rm -rf "$staging"
started=$(date +%s)
"$bin" merge "${shards[@]}" --out "$staging" || {
    rm -rf "$staging"
    die "flexvln merge failed"
}
if ! grep -q '"missing_episodes": \[\]' "$staging/manifest.json"; then
    die "episodes are in no shard (listed in $staging/manifest.json, missing_episodes): resume or resubmit their shards, then merge again"
fi
if grep -q '"end_reason":"fatal"' "$staging/episodes.jsonl"; then
    die "episodes ended with a fatal error (budget, key, quota; see $staging/episodes.jsonl): fix it, resume those shards (flexvln eval --resume), then merge again"
fi
mv -T "$staging" "$merged"
echo "merge: $count shards -> $merged in $(($(date +%s) - started)) s"
cat "$merged/metrics.json"
echo
