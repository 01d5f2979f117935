#!/usr/bin/env bash
# The test command (README "Run the tests"; .ci/run runs exactly this).
# Installs what the tests need, idempotently, then runs the one test binary.
set -euo pipefail
cd "$(dirname "$0")/.."

# The reference-scorer cross-check (tests/official.rs) runs networkx + numpy.
if ! python3 -c 'import networkx, numpy' 2>/dev/null; then
    python3 -m pip install --quiet --disable-pip-version-check networkx numpy
fi

# The text-embedding model and ONNX Runtime (tests/embedding.rs), under models/.
bash scripts/setup_models.sh
export ORT_DYLIB_PATH="${FLEXVLN_MODELS:-$PWD/models}/onnxruntime/libonnxruntime.so.1.31.1"

# The local engine (llama-server, built once per machine) and SmolLM2 (tests/engine.rs).
bash scripts/setup_llm.sh >/dev/null

cargo test --locked
