#!/usr/bin/env bash
# Issue 16's latency table, every row, on this machine (~15 min on 2 cores; run it idle):
#   scripts/latency-table.sh [OUT_DIR]        (default target/latency-table; one log per row)
# Needs the release build (`cargo build --release`), bas_py installed (scripts/test.sh does it)
# and openpi-client for the openpi row. Figures are p50 / p95 in µs; see docs/performance.md.
set -euo pipefail
cd "$(dirname "$0")/.."
out=${1:-target/latency-table}
mkdir -p "$out"
bas=target/release/bas
export XDG_RUNTIME_DIR=${XDG_RUNTIME_DIR:-/tmp}
lscpu | grep -E 'Model name|CPU family' | tee "$out/cpu.txt"

echo "== core forward (cargo bench --bench core -- core_forward/bow)"
cargo bench --quiet --bench core -- core_forward/bow/ --time 2 | tee "$out/core_forward.txt"

echo "== back to back, Rust client: in process, shared memory, WebSocket"
$bas bench latency --transport inproc,ipc,websocket --chunks 200 --passes 3 2>/dev/null \
    | tee "$out/back_to_back.txt"

serve() { # WAIT -> starts bas serve on bench/table-WAIT, sets $pid
    $bas serve --service "bench/table-$1" --wait "$1" >/dev/null 2>&1 &
    pid=$!
    sleep 1.5
}

echo "== Python -> bas serve -> Python, and bas_py.Calibrator in process, back to back"
serve hybrid
python3 benches/python_latency.py --service bench/table-hybrid --chunks 2000 --passes 3 \
    --server-pid $pid | tee "$out/python_back_to_back.txt"
kill $pid; wait $pid 2>/dev/null || true

for period in 50 200; do
    for wait in hybrid event spin cadence; do
        echo "== Python client, one chunk every $((2 * period)) ms (ticks of $period ms), --wait $wait"
        serve $wait
        python3 benches/python_latency.py --service "bench/table-$wait" --arms client --chunks 40 \
            --passes 3 --warmup 5 --period-ms $period --server-pid $pid \
            | tee "$out/python_${period}ms_$wait.txt"
        kill $pid; wait $pid 2>/dev/null || true
    done
done

for period in 20 50 200; do
    for wait in hybrid event cadence; do
        transports=ipc
        [ "$period" = 50 ] && [ "$wait" = hybrid ] && transports=ipc,openpi
        echo "== Rust client computing 20 ms per chunk, ticks of $period ms, --wait $wait ($transports)"
        $bas bench latency --transport $transports --period-ms $period --chunks 40 --passes 3 \
            --warmup 3 --infer-ms 20 --wait $wait --idle-secs 2 2>/dev/null \
            | tee "$out/rust_${period}ms_$wait.txt"
    done
done

echo "== the simulated campaign's calibration round trip (core, through bas serve)"
rm -rf "$out/campaign"
$bas eval --task object_milk --conditions clean --arms core --seeds 7 --episodes 10 \
    --out "$out/campaign" >/dev/null 2>&1
$bas report --campaign "$out/campaign" | grep -A4 "Calibration latency" | tee "$out/campaign.txt"
