#!/usr/bin/env bash
# The test command (README "Run the tests"; .ci/run runs exactly this).
# Installs what the tests need, idempotently, then runs the one test binary.
set -euo pipefail
cd "$(dirname "$0")/.."

# The reference-scorer cross-check (tests/official.rs) runs networkx + numpy.
if ! python3 -c 'import networkx, numpy' 2>/dev/null; then
    python3 -m pip install --quiet --disable-pip-version-check networkx numpy
fi

# The shared rate limiter's test (tests/limiter_redis.rs) starts its own redis-server
# processes on free loopback ports; install Debian's package if it is missing.
if ! command -v redis-server >/dev/null 2>&1; then
    sudo=""
    if [ "$(id -u)" != 0 ]; then sudo="sudo"; fi
    $sudo apt-get install -y redis-server >/dev/null 2>&1 || { $sudo apt-get update >/dev/null && $sudo apt-get install -y redis-server >/dev/null; }
fi

# The text-embedding model and ONNX Runtime (tests/embedding.rs), under models/.
bash scripts/setup_models.sh
export ORT_DYLIB_PATH="${FLEXVLN_MODELS:-$PWD/models}/onnxruntime/libonnxruntime.so.1.31.1"

cargo test --locked
