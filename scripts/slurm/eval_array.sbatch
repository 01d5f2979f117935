#!/bin/bash
# One shard of a FlexVLN evaluation per Slurm array task
# (docs/sweeps-and-sharding.md, "Slurm and Kubernetes").
#
#   FLEXVLN_SHARDS=8 sbatch --array=0-7 scripts/slurm/eval_array.sbatch
#   scripts/slurm/submit.sh          # the same, plus the dependent merge job (merge.sbatch)
#
# Task I runs shard I of N of the selected episodes into $FLEXVLN_OUT/shard-I. A task that is
# run again -- requeued by Slurm (node failure, preemption: --requeue is on), or cancelled
# and resubmitted (`FLEXVLN_SHARDS=8 sbatch --array=3 ...`) -- finds the shard's manifest and
# continues it with `flexvln eval --resume`: finished episodes are kept, the rest run.
#
# Environment (sbatch passes the submitting shell's environment to the job):
#   FLEXVLN_CONFIG     experiment file            (default configs/reverie_val_unseen_gpt4o_mini_openai.toml)
#   FLEXVLN_OUT        the sweep's directory       (default runs/slurm-$SLURM_ARRAY_JOB_ID); shard I is
#                      $FLEXVLN_OUT/shard-I, the merge $FLEXVLN_OUT/merged
#   FLEXVLN_SHARDS     N, the number of shards     (default: the array's size when it is 0..N-1;
#                      required when a subset of the indices is submitted, as on a resubmission)
#   FLEXVLN_BIN        the flexvln binary          (default: flexvln on PATH, else
#                      $SLURM_SUBMIT_DIR/target/release/flexvln)
#   FLEXVLN_SELECT     episode selection, used when a shard starts (not on resume: the manifest
#                      keeps it), e.g. "--limit 40" or "--episodes 4634_2,4634_3"  (default: all)
#   FLEXVLN_EVAL_ARGS  more `flexvln eval` flags, used on start and resume, e.g.
#                      "--concurrency 16 --max-usd 5"                               (default: none)
#   FLEXVLN_DATA       the data root (flexvln's own variable; default ../shared/data or the cache)
#   FLEXVLN_KEY_FILE   a file holding the provider key, read into OPENAI_API_KEY by the task, so
#                      that the key is not in the submission environment Slurm stores
#
# Relative paths are taken from the directory sbatch was run in ($SLURM_SUBMIT_DIR), and the
# config is recorded as an absolute path, so a resumed task finds it whatever its directory.
#SBATCH --job-name=flexvln-eval
#SBATCH --cpus-per-task=2
#SBATCH --requeue
#SBATCH --open-mode=append
set -euo pipefail

die() {
    echo "eval_array: $*" >&2
    exit 1
}

[ -n "${SLURM_ARRAY_TASK_ID:-}" ] || die "not an array task (submit with sbatch --array=0-N-1)"
cd "${SLURM_SUBMIT_DIR:-.}"

index=$SLURM_ARRAY_TASK_ID
count=${FLEXVLN_SHARDS:-}
if [ -z "$count" ]; then
    # Only a whole array 0..N-1 says N: a resubmitted subset (--array=3) has a count of 1.
    if [ "${SLURM_ARRAY_TASK_MIN:-}" = 0 ] && [ "$((SLURM_ARRAY_TASK_MAX + 1))" = "${SLURM_ARRAY_TASK_COUNT:-}" ]; then
        count=$SLURM_ARRAY_TASK_COUNT
    else
        die "set FLEXVLN_SHARDS (the array is ${SLURM_ARRAY_TASK_MIN:-?}-${SLURM_ARRAY_TASK_MAX:-?}, not 0..N-1)"
    fi
fi
case "$count" in '' | *[!0-9]*) die "FLEXVLN_SHARDS=$count: not a number" ;; esac
[ "$index" -lt "$count" ] || die "array index $index is not below FLEXVLN_SHARDS=$count"

config=${FLEXVLN_CONFIG:-configs/reverie_val_unseen_gpt4o_mini_openai.toml}
[ -f "$config" ] || die "FLEXVLN_CONFIG=$config: no such file (from $PWD)"
config=$(realpath "$config")
out=${FLEXVLN_OUT:-runs/slurm-${SLURM_ARRAY_JOB_ID:-$SLURM_JOB_ID}}
bin=${FLEXVLN_BIN:-}
if [ -z "$bin" ]; then
    bin=$(command -v flexvln || true)
    bin=${bin:-$PWD/target/release/flexvln}
fi
[ -x "$bin" ] || die "FLEXVLN_BIN=$bin: not an executable (build it with cargo build --release, or set FLEXVLN_BIN)"
if [ -n "${FLEXVLN_KEY_FILE:-}" ]; then
    OPENAI_API_KEY=$(cat "$FLEXVLN_KEY_FILE") || die "FLEXVLN_KEY_FILE=$FLEXVLN_KEY_FILE: cannot read it"
    export OPENAI_API_KEY
fi
read -r -a select <<<"${FLEXVLN_SELECT:-}"
read -r -a extra <<<"${FLEXVLN_EVAL_ARGS:-}"

shard="$out/shard-$index"
mkdir -p "$out"
echo "eval_array: job ${SLURM_ARRAY_JOB_ID:-?}_$index (Slurm job $SLURM_JOB_ID, restart ${SLURM_RESTART_COUNT:-0}) on $(hostname): shard $index/$count -> $shard at $(date -u +%FT%TZ)"
started=$(date +%s)
if [ -f "$shard/manifest.json" ]; then
    # An earlier attempt of this task started the shard: continue it (the manifest must match).
    echo "eval_array: $shard has a manifest: resuming it"
    "$bin" eval --resume "$shard" "${extra[@]}"
else
    "$bin" eval --config "$config" --shard "$index/$count" --out "$shard" "${select[@]}" "${extra[@]}"
fi
echo "eval_array: shard $index/$count done in $(($(date +%s) - started)) s at $(date -u +%FT%TZ)"
