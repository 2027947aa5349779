#!/usr/bin/env bash
# Issue 37's check: the added latency of `bas serve` at a robot's cadence against the pipe floor
# measured in the same run, RUNS consecutive runs per tick and wait (alternated), one line each.
#   scripts/latency-floor.sh [RUNS=5] [TICKS_MS="200 100 50"] [WAITS="hybrid warm"] [OUT=target/latency-floor]
# With PY=1 the same for the Python client (benches/python_latency.py --arms client,floor against a
# `bas serve --wait W`). Needs the release build (and for PY=1 the bas_py wheel installed). Run it on an idle machine; name the CPU (printed first) beside the figures.
set -euo pipefail
cd "$(dirname "$0")/.."
runs=${1:-5}
ticks=${2:-200 100 50}
waits=${3:-hybrid warm}
out=${4:-target/latency-floor}
mkdir -p "$out"
export XDG_RUNTIME_DIR=${XDG_RUNTIME_DIR:-/tmp}
lscpu | grep -E 'Model name' | tee "$out/cpu.txt"
echo "tick_ms wait run | added p50 / p95 us | floor p50 / p95 us | added/floor p50, p95 | forward p50 us | server cpu %"
for tick in $ticks; do
    for run in $(seq "$runs"); do
        for wait in $waits; do
            f="$out/${tick}ms-$wait-$run.json"
            target/release/bas bench latency --transport floor,ipc --mode core --shape 10x7 \
                --period-ms "$tick" --chunks 30 --warmup 5 --passes 1 --wait "$wait" --json "$f" > /dev/null 2>&1
            python3 - "$f" "$tick" "$wait" "$run" <<'PY'
import json, sys
r = json.load(open(sys.argv[1]))
t, fl, q = r["transports"]["ipc"], r["transports"]["floor"]["end_to_end"], r["ratios"]
fwd = t.get("calibration", {}).get("p50_us", float("nan"))
cpu = t.get("run_cpu_percent", float("nan"))
print(f"{sys.argv[2]:>4} {sys.argv[3]:>7} {sys.argv[4]} | {t['added_over_trivial_p50_us']:7.1f} / {t['added_over_trivial_p95_us']:7.1f} | "
      f"{fl['p50_us']:6.1f} / {fl['p95_us']:6.1f} | {q['ipc_added_p50_over_floor_p50']:.2f}x, {q['ipc_added_p95_over_floor_p95']:.2f}x | {fwd:6.1f} | {cpu:.2f}")
PY
        done
    done
done

[ "${PY:-0}" = 1 ] || exit 0
echo "Python client: tick_ms wait run | added p50 / p95 over the floor"
for tick in $ticks; do
    for run in $(seq "$runs"); do
        for wait in $waits; do
            target/release/bas serve --service "bench/floor-$wait" --wait "$wait" >/dev/null 2>&1 &
            pid=$!
            sleep 1.5
            python3 benches/python_latency.py --service "bench/floor-$wait" --arms client,floor \
                --chunks 30 --passes 1 --warmup 5 --period-ms "$tick" --server-pid $pid \
                --json "$out/py-${tick}ms-$wait-$run.json" > "$out/py-${tick}ms-$wait-$run.txt"
            kill $pid; wait $pid 2>/dev/null || true
            echo "$tick $wait $run | $(grep -E '^client: added' "$out/py-${tick}ms-$wait-$run.txt" | tr '\n' ' ')"
        done
    done
done
