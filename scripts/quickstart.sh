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
#   FLEXVLN_OUT=DIR                 the run directory (default runs/quickstart-<time>)
set -euo pipefail
cd "$(dirname "$0")/.."
LOG_NAME=quickstart
# shellcheck source=scripts/lib.sh
. scripts/lib.sh

episodes="${FLEXVLN_QUICKSTART_EPISODES:-5}"
config="${FLEXVLN_QUICKSTART_CONFIG:-configs/reverie_local_smollm2.toml}"
export RUST_LOG="${RUST_LOG:-warn}"

log "building flexvln (release)"
cargo build --release --locked
bin="${CARGO_TARGET_DIR:-target}/release/flexvln"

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
echo "== FlexVLN on REVERIE val_unseen (ablation split, first $episodes episodes) with $config"
"$bin" eval --config "$config" --limit "$episodes" --out "$out"

# The HTML report (and report.md) of the run: metric tables, cost, latency, trajectory plots.
"$bin" report "$out" --out "$out/report.html"
echo "report: $out/report.html"
