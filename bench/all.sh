#!/usr/bin/env bash
# Every benchmark, one after the other (never in parallel: they would measure each other),
# each writing its JSON to docs/bench/, then docs/performance.md from them.
#   bench/all.sh            # about 40 minutes, with the 10-minute soak, a 2-minute baseline soak and a 10-minute pinned one
#   SOAK_MINUTES=1 bench/all.sh
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
OUT=docs/bench
mkdir -p "$OUT"
run() { local name=$1; shift; echo "bench: $name" >&2; "$PY" -m "bench.$name" "$@" > "$OUT/$name.json.tmp" && mv "$OUT/$name.json.tmp" "$OUT/$name.json"; }
run decision
run monitor
run twin_lockstep --flow 220
run env_steps
run case_runs
run training
run soak --minutes "${SOAK_MINUTES:-10}" --monitor-backend compile --policy-backend compile  # the car config's backends
echo "bench: soak_send_at_once" >&2  # the baseline: frames sent as soon as each tick is computed
"$PY" -m bench.soak --minutes 2 --send-offset 0 --monitor-backend compile --policy-backend compile > "$OUT/soak_send_at_once.json.tmp" && mv "$OUT/soak_send_at_once.json.tmp" "$OUT/soak_send_at_once.json"
echo "bench: soak_pinned" >&2  # where the gaps come from: the loop and the probe on one CPU, the rest on the other
"$PY" -m bench.soak --minutes "${SOAK_MINUTES:-10}" --loop-cpu 1 --monitor-backend compile --policy-backend compile > "$OUT/soak_pinned.json.tmp" && mv "$OUT/soak_pinned.json.tmp" "$OUT/soak_pinned.json"
echo "bench: soak_cyclictest" >&2  # the loop against cyclictest in the same run (needs rt-tests: apt-get install rt-tests)
"$PY" -m bench.soak --minutes 2 > "$OUT/soak_cyclictest.json.tmp" && mv "$OUT/soak_cyclictest.json.tmp" "$OUT/soak_cyclictest.json"
"$PY" -m bench.report
