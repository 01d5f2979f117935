#!/usr/bin/env bash
# Submit a sharded FlexVLN evaluation to Slurm (docs/sweeps-and-sharding.md, "Slurm and
# Kubernetes"): the array job (eval_array.sbatch, one shard per task) and the merge
# (merge.sbatch) as a job that depends on it with afterok -- it runs once every task
# succeeded, and is cancelled by Slurm (--kill-on-invalid-dep=yes) when a task fails or is
# cancelled, instead of waiting forever.
# Prints `array <job id>` and `merge <job id>`. Run it from the directory the jobs should run
# in (relative paths are taken from there).
#
#   FLEXVLN_SHARDS=8 FLEXVLN_OUT=runs/rvu scripts/slurm/submit.sh
#   FLEXVLN_SHARDS=8 FLEXVLN_OUT=runs/rvu FLEXVLN_ARRAY=3 scripts/slurm/submit.sh   # task 3 again
#
# Environment (passed on to the jobs; each file documents the ones it reads):
#   FLEXVLN_CONFIG       experiment file          (default configs/reverie_val_unseen_gpt4o_mini_openai.toml)
#   FLEXVLN_OUT          the sweep's directory     (default runs/slurm-<date>-<time>; required
#                        with FLEXVLN_ARRAY); logs go to $FLEXVLN_OUT/logs
#   FLEXVLN_SHARDS       N, the number of shards   (default 4)
#   FLEXVLN_ARRAY        the indices to submit     (default 0-(N-1); "3" or "1,3" resubmits those,
#                        which resume their shards; a "%K" suffix runs at most K at once)
#   FLEXVLN_BIN          the flexvln binary        (default: flexvln on PATH, else ./target/release/flexvln)
#   FLEXVLN_SELECT       episode selection when a shard starts, e.g. "--limit 40"  (default: all)
#   FLEXVLN_EVAL_ARGS    more `flexvln eval` flags, e.g. "--concurrency 16"        (default: none)
#   FLEXVLN_SBATCH_ARGS  more sbatch flags for both jobs, e.g. "--partition=cpu --time=2:00:00"
#   FLEXVLN_MERGE_AFTER  more job ids the merge waits for (afterany), e.g. the first submission's
#                        when a resubmitted index runs while that one's other tasks still run
#   FLEXVLN_DATA, FLEXVLN_KEY_FILE, OPENAI_API_KEY, ...  read by the tasks themselves
set -euo pipefail
here=$(cd "$(dirname "$0")" && pwd)

die() {
    echo "submit: $*" >&2
    exit 1
}
command -v sbatch >/dev/null 2>&1 || die "sbatch not found: run this on a Slurm login node"

export FLEXVLN_SHARDS=${FLEXVLN_SHARDS:-4}
case "$FLEXVLN_SHARDS" in '' | *[!0-9]* | 0) die "FLEXVLN_SHARDS=$FLEXVLN_SHARDS: not a positive number" ;; esac
if [ -n "${FLEXVLN_ARRAY:-}" ] && [ -z "${FLEXVLN_OUT:-}" ]; then
    die "FLEXVLN_ARRAY resubmits tasks of an earlier submission: set FLEXVLN_OUT to its directory"
fi
export FLEXVLN_OUT=${FLEXVLN_OUT:-runs/slurm-$(date +%Y%m%d-%H%M%S)}
export FLEXVLN_CONFIG=${FLEXVLN_CONFIG:-configs/reverie_val_unseen_gpt4o_mini_openai.toml}
array=${FLEXVLN_ARRAY:-0-$((FLEXVLN_SHARDS - 1))}
read -r -a sbatch_args <<<"${FLEXVLN_SBATCH_ARGS:-}"
[ -f "$FLEXVLN_CONFIG" ] || die "FLEXVLN_CONFIG=$FLEXVLN_CONFIG: no such file (from $PWD)"

mkdir -p "$FLEXVLN_OUT/logs"
eval_job=$(sbatch --parsable "${sbatch_args[@]}" --array="$array" \
    --output="$FLEXVLN_OUT/logs/eval-%A_%a.out" "$here/eval_array.sbatch")
eval_job=${eval_job%%;*}
dependency="afterok:$eval_job"
for j in ${FLEXVLN_MERGE_AFTER:-}; do
    dependency="$dependency,afterany:$j"
done
merge_job=$(sbatch --parsable "${sbatch_args[@]}" --dependency="$dependency" --kill-on-invalid-dep=yes \
    --output="$FLEXVLN_OUT/logs/merge-%j.out" "$here/merge.sbatch")
merge_job=${merge_job%%;*}
echo "array $eval_job"
echo "merge $merge_job"
