#!/usr/bin/env bash
# The main job (README.md, "Two commands"; docs/getting-started.md), on a fresh machine with no API key. Idempotently sets up
# what it needs: the release build, ONNX Runtime and the MiniLM embedding model
# (scripts/setup_models.sh), llama.cpp's llama-server and SmolLM2-135M-Instruct
# (scripts/setup_llm.sh), and the REVERIE data (checked, fetched if missing). Then runs the
# whole FlexVLN pipeline (perception, planner, verifier, follower ensemble with arbitration,
# locator) on the first 5 episodes of REVERIE val_unseen's 100-episode ablation split with the
# local engine, and prints metrics, LLM calls, tokens, cost and time, and the report's path.
#
#   FLEXVLN_QUICKSTART_EPISODES=N   run N episodes instead of 5
#   FLEXVLN_QUICKSTART_CONFIG=FILE  another experiment file (e.g. configs/reverie_val_unseen_gpt4o.toml)
#   FLEXVLN_OUT=DIR                 the run directory, which must not exist (default
#                                   runs/quickstart-<time> in the repository); the report goes
#                                   beside it as DIR-report.html and DIR-report.md (a command
#                                   never writes into a run)
#   FLEXVLN_BIN=FILE                this flexvln binary instead of the release build
#
# Relative FILE and DIR are taken from the directory the script is called from (FILE, when it
# is not there, from the repository root, so `configs/...` works from anywhere).
set -euo pipefail
caller="$PWD"
cd "$(dirname "$0")/.."
LOG_NAME=quickstart
# shellcheck source=scripts/lib.sh
. scripts/lib.sh

episodes="${FLEXVLN_QUICKSTART_EPISODES:-5}"
config="${FLEXVLN_QUICKSTART_CONFIG:-configs/reverie_local_smollm2.toml}"
case "$config" in /*) ;; *) [ -e "$caller/$config" ] && config="$caller/$config" ;; esac
export RUST_LOG="${RUST_LOG:-warn}"

if [ -n "${FLEXVLN_BIN:-}" ]; then
    bin="$FLEXVLN_BIN"
    case "$bin" in /*) ;; *) bin="$caller/$bin" ;; esac
    [ -x "$bin" ] || die "FLEXVLN_BIN=$FLEXVLN_BIN: not an executable file"
    log "using $bin (FLEXVLN_BIN)"
else
    log "building flexvln (release)"
    cargo build --release --locked
    bin="${CARGO_TARGET_DIR:-target}/release/flexvln"
fi

# The embedding model of the Object Locator and ONNX Runtime; the local engine and its model.
log "setting up the models (scripts/setup_models.sh, scripts/setup_llm.sh)"
bash scripts/setup_models.sh >/dev/null
export ORT_DYLIB_PATH="${ORT_DYLIB_PATH:-${FLEXVLN_MODELS:-$PWD/models}/onnxruntime/libonnxruntime.so.1.31.1}"
bash scripts/setup_llm.sh >/dev/null

# The data root (`flexvln data check` says which); fetched only when something is missing.
log "checking the data (flexvln data check)"
"$bin" data check --only connectivity,reverie >/dev/null 2>&1 || "$bin" data fetch --only connectivity,reverie
"$bin" data check --only connectivity,reverie | tail -n 1

out="${FLEXVLN_OUT:-runs/quickstart-$(date +%Y%m%d-%H%M%S)}"
case "$out" in /*) ;; *) [ -n "${FLEXVLN_OUT:-}" ] && out="$caller/$out" ;; esac
# `DIR/` names the same run as `DIR`; without this the report would land inside it.
while [ "${#out}" -gt 1 ] && [ "${out%/}" != "$out" ]; do out="${out%/}"; done
echo "== FlexVLN on REVERIE val_unseen (ablation split, first $episodes episodes) with $config"
"$bin" eval --config "$config" --limit "$episodes" --out "$out"

# The HTML report (and its .md) of the run, beside it: `flexvln report` never writes into a
# run directory. Metric tables, cost, latency, trajectory plots.
"$bin" report "$out" --out "$out-report.html"
echo "report: $out-report.html"
