#!/usr/bin/env bash
# The test command (README "Run the tests"; .ci/run runs exactly this).
# Installs what the tests need, idempotently, then runs the one test binary.
set -euo pipefail
cd "$(dirname "$0")/.."

# The reference-scorer cross-check (tests/official.rs) runs networkx + numpy.
if ! python3 -c 'import networkx, numpy' 2>/dev/null; then
    python3 -m pip install --quiet --disable-pip-version-check networkx numpy
fi

cargo test --locked
