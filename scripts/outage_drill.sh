#!/bin/bash
# The outage drill of docs/results.md ("An outage in the middle of a run"): a run against
# `flexvln llm mock-server --flexvln` whose endpoint goes away for 60 s in the middle is
# halted by the circuit breaker with a non-zero exit, resumed once the endpoint is back, and
# its metrics compared with an uninterrupted run's.
#
#   scripts/outage_drill.sh BIN WORK [EVAL ARGS...]
#
# BIN: the flexvln binary; WORK: a new directory for the runs, the config and the logs;
# EVAL ARGS: passed to both evals (e.g. `--limit 500 --concurrency 64`; default: the whole
# REVERIE val_unseen split at the config's concurrency). FLEXVLN_DATA: the data root.
# Prints one line per phase and ends with `identical` or exits non-zero.
set -euo pipefail

bin=${1:?usage: outage_drill.sh BIN WORK [EVAL ARGS...]}
work=${2:?usage: outage_drill.sh BIN WORK [EVAL ARGS...]}
shift 2
mkdir "$work"
port=$(python3 -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')
url="http://127.0.0.1:$port/v1"

mock=""
start_mock() {
    "$bin" llm mock-server --flexvln --port "$port" >>"$work/mock.log" 2>&1 &
    mock=$!
    for _ in $(seq 100); do
        if (echo >"/dev/tcp/127.0.0.1/$port") 2>/dev/null; then return 0; fi
        sleep 0.1
    done
    echo "the mock did not start on port $port" >&2
    exit 1
}
stop_mock() {
    kill -9 "$mock" 2>/dev/null || true
    wait "$mock" 2>/dev/null || true
}
trap stop_mock EXIT

# The shipped experiment against the mock, with its cache off (every call reaches it) and
# no client-side rate limit (the mock has none).
sed -e '/^rpm = /d' -e '/^tpm = /d' -e "s|^model = \"gpt-4o-mini\"|model = \"gpt-4o-mini\"\nbase_url = \"$url\"|" \
    -e 's|^mode = "read-write"|mode = "off"|' \
    "$(dirname "$0")/../configs/reverie_val_unseen_gpt4o_mini_openai.toml" >"$work/exp.toml"
# (The `_openai` file: every role on GPT-4o-mini, one file with no `extends`. The paper
# config extends it by a relative path and names vLLM servers for two roles.)
grep -q '^extends' "$work/exp.toml" && { echo "the drill's config must not extend another file" >&2; exit 1; }
export OPENAI_API_KEY=mock

start_mock
t0=$(date +%s)
"$bin" eval --config "$work/exp.toml" --out "$work/reference" "$@" >"$work/reference.out" 2>"$work/reference.err" \
    || { echo "reference run failed: $(tail -n 3 "$work/reference.err")" >&2; exit 1; }
echo "reference: exit 0 in $(($(date +%s) - t0)) s"

# The same run; the endpoint goes away once a third of the episodes are recorded, and comes
# back on the same port 60 s later.
"$bin" eval --config "$work/exp.toml" --out "$work/run" "$@" >"$work/run.out" 2>"$work/run.err" &
run=$!
total=$(python3 -c "import json; print(len(json.load(open('$work/reference/manifest.json'))['episodes']))")
while [ "$(cat "$work/run/episodes.jsonl" 2>/dev/null | wc -l)" -lt $((total / 3)) ]; do sleep 0.2; done
stop_mock
down=$(date +%s)
echo "endpoint gone at $(wc -l <"$work/run/episodes.jsonl") of $total episodes"
rc=0
wait "$run" || rc=$?
echo "interrupted run: exit $rc after $(($(date +%s) - down)) s without the endpoint; $(wc -l <"$work/run/episodes.jsonl") recorded, $(wc -l <"$work/run/failures.jsonl") in failures.jsonl; $(grep -o 'circuit breaker[^;]*' "$work/run.err" | head -1)"
[ "$rc" -eq 4 ] || { echo "expected exit 4 (the breaker)" >&2; exit 1; }
left=$((60 - ($(date +%s) - down)))
[ "$left" -le 0 ] || sleep "$left"
start_mock
echo "endpoint back after $(($(date +%s) - down)) s"
t0=$(date +%s)
"$bin" eval --resume "$work/run" >"$work/resume.out" 2>"$work/resume.err"
echo "resume: exit 0 in $(($(date +%s) - t0)) s; $(wc -l <"$work/run/episodes.jsonl") recorded"
if cmp -s "$work/reference/metrics.json" "$work/run/metrics.json"; then
    echo "metrics.json: identical"
else
    diff "$work/reference/metrics.json" "$work/run/metrics.json" >&2
    exit 1
fi
