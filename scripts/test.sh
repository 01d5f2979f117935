#!/usr/bin/env bash
# The test command (docs/testing.md; .ci/run runs exactly this).
# Installs what the tests need, idempotently, then runs the one test binary.
set -euo pipefail
cd "$(dirname "$0")/.."
LOG_NAME="test"
# shellcheck source=scripts/lib.sh
. scripts/lib.sh

# --- Python (tests/official.rs: networkx + numpy; the statistics tests: scipy) ------------
# In a virtualenv (scripts/lib.sh python_venv), never system-wide: tests run FLEXVLN_PYTHON.
FLEXVLN_PYTHON=$(python_venv)
export FLEXVLN_PYTHON
# --- end Python ---------------------------------------------------------------------------

# The shared rate limiter's test (tests/limiter_redis.rs) starts its own redis-server
# processes on free loopback ports; install Debian's package if it is missing.
command -v redis-server >/dev/null 2>&1 || apt_install redis-server

# The text-embedding model and ONNX Runtime (tests/embedding.rs), under models/.
bash scripts/setup_models.sh
export ORT_DYLIB_PATH="${FLEXVLN_MODELS:-$PWD/models}/onnxruntime/libonnxruntime.so.1.31.1"

# The report test (tests/report.rs) loads a report page in a real headless Chromium
# (Debian's `chromium`, about 110 MB); FLEXVLN_CHROMIUM may name another one.
if [ -z "${FLEXVLN_CHROMIUM:-}" ] && ! command -v chromium >/dev/null 2>&1 \
    && ! command -v chromium-browser >/dev/null 2>&1 && ! command -v google-chrome >/dev/null 2>&1; then
    apt_install chromium
fi

# The local engine (llama-server, built once per machine) and SmolLM2 (tests/engine.rs).
bash scripts/setup_llm.sh >/dev/null

# --- Slurm (tests/slurm.rs, ignored by plain `cargo test`) --------------------------------
# The test starts its own single-node cluster on loopback (munged, slurmctld, slurmd; as
# root) from Debian's packages, and stops it; nothing here starts a daemon.
if ! command -v slurmctld >/dev/null 2>&1 || ! command -v slurmd >/dev/null 2>&1 \
    || ! command -v sbatch >/dev/null 2>&1 || ! command -v munged >/dev/null 2>&1; then
    apt_install slurm-wlm munge
fi
# --- end Slurm ----------------------------------------------------------------------------

# Formatting and lints first: a tree that does not pass them does not get tested.
cargo fmt --check
cargo clippy --locked --all-targets -- -D warnings

# Plain `cargo test` is hermetic; the tests that need the data, models and daemons installed
# above are #[ignore]d there and run here.
cargo test --locked -- --include-ignored
