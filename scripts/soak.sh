#!/usr/bin/env bash
# Soak test of `bas serve` (not in CI): mixed good and bad traffic from several client processes,
# SIGHUP reloads every 20 s and restarts (SIGKILL / SIGTERM) every 60 s, for SECONDS (default 1800).
# Needs the release build and the bas_py wheel installed (scripts/test.sh does both).
# Usage: scripts/soak.sh [SECONDS] [CLIENTS]   -> JSON report on stdout; exit 1 unless it held.
#        scripts/soak.sh --proxy [SECONDS] [CLIENTS]: `bas proxy` instead (scripts/soak_proxy.py:
#        openpi-client processes, the upstream and the proxy SIGKILLed and restarted at random;
#        crossed and lost replies must be 0).
set -euo pipefail
cd "$(dirname "$0")/.."
export XDG_RUNTIME_DIR="${XDG_RUNTIME_DIR:-/tmp}"
[ -x target/release/bas ] || cargo build --release --bin bas
if [ "${1:-}" = "--proxy" ]; then
    exec python3 scripts/soak_proxy.py "${2:-1800}" "${3:-3}"
fi
exec python3 scripts/soak.py "${1:-1800}" "${2:-3}"
