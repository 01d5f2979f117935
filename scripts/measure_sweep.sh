#!/usr/bin/env bash
# The ablation sweep's timing against the rule-based mock (docs/results.md "The ablation
# sweep"): configs/sweep_ablations.toml's 14 runs as one `flexvln sweep`, then the same 14
# experiments as separate `flexvln eval`s one after the other (each with its own cache),
# then `flexvln sweep --resume` on the finished sweep. The mock answers after 100 ms; the
# configs' GPT-4o(-mini) rate limits are raised so that the harness, not the limit, is timed.
#
#   scripts/measure_sweep.sh BIN WORK      # BIN: a release flexvln; WORK: a new directory
set -euo pipefail
BIN=$(realpath "$1"); WORK=$2
ROOT=$(cd "$(dirname "$0")/.." && pwd)
[ -e "$WORK" ] && { echo "$WORK exists: give a new directory" >&2; exit 2; }
mkdir -p "$WORK/configs"
WORK=$(realpath "$WORK")
"$BIN" llm mock-server --flexvln --latency-ms 100 > "$WORK/mock.url" &
MOCK=$!
trap 'kill $MOCK 2>/dev/null || true' EXIT
for _ in $(seq 50); do [ -s "$WORK/mock.url" ] && break; sleep 0.1; done
export OPENAI_BASE_URL=$(head -1 "$WORK/mock.url") OPENAI_API_KEY=mock RUST_LOG=warn
# One experiment file per run, extending the shipped one with the limits raised.
python3 - "$ROOT/configs/sweep_ablations.toml" "$WORK/configs" <<'PY'
import sys, tomllib, pathlib
sweep, out = pathlib.Path(sys.argv[1]), pathlib.Path(sys.argv[2])
s = tomllib.loads(sweep.read_text())
runs = []
for r in s["runs"]:
    src = (sweep.parent / r["config"]).resolve()
    # Every run has gpt4o-mini (the other roles); Table X's planner run adds gpt4o.
    models = ["gpt4o-mini"] + (["gpt4o"] if "gpt4o.toml" in r["config"] else [])
    raised = "".join(f"[llm.models.{m}]\nrpm = 1000000\ntpm = 1000000000\n" for m in models)
    (out / f"{r['name']}.toml").write_text(f'extends = "{src}"\n{raised}')
    runs.append(f'[[runs]]\nname = "{r["name"]}"\nconfig = "{r["name"]}.toml"\n')
(out / "sweep.toml").write_text(
    '[sweep]\nname = "ablations"\nconcurrency = 64\n[set]\n"run.subset" = "ablation100"\n' + "".join(runs))
PY
# t LABEL CMD...: run CMD, append "LABEL <seconds> s" to times.txt.
t() { local l=$1; shift; local s=$(date +%s.%N); "$@"; echo "$l $(python3 -c "print(round($(date +%s.%N) - $s, 1))") s" >> "$WORK/times.txt"; }
cd "$WORK"
t sweep /usr/bin/time -f "%M KiB peak" -o "$WORK/sweep.rss" "$BIN" sweep configs/sweep.toml --out "$WORK/sweep"
for f in configs/t*.toml; do
  n=$(basename "$f" .toml); mkdir -p "evals/$n"
  (cd "evals/$n" && t "eval-$n" "$BIN" eval --config "$WORK/$f" --out run)
done
t sweep-resume "$BIN" sweep --resume "$WORK/sweep"
cat "$WORK/times.txt" "$WORK/sweep.rss"
