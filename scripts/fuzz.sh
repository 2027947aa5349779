#!/usr/bin/env bash
# libFuzzer runs of every fuzz target (crates/bas-fuzz, harness in fuzz/): `scripts/fuzz.sh
# [SECONDS] [TARGET...]`, SECONDS per target (default 600), all targets when none is named,
# FUZZ_PARALLEL of them at a time (default 1). Needs
# the nightly toolchain and cargo-fuzz (both installed here when missing). New inputs that reach new
# code go into fuzz/corpus/TARGET, which is then minimised (commit it); a crash leaves its input in
# fuzz/artifacts/TARGET and makes this script fail (once fixed, copy it into fuzz/regressions/TARGET,
# which every run also reads and the stable test replays). Prints each target's executions.
set -euo pipefail
cd "$(dirname "$0")/.."
seconds="${1:-600}"
shift || true
targets=("$@")
[ ${#targets[@]} -gt 0 ] || targets=(request probe_size can_frame records checkpoint proxy_msgpack proxy_conversation)

rustup toolchain list | grep -q '^nightly' || rustup toolchain install nightly --profile minimal
cargo +nightly fuzz --version >/dev/null 2>&1 || cargo install cargo-fuzz --locked
cargo +nightly fuzz build

mkdir -p fuzz/logs
run_target() {
    local t=$1
    mkdir -p "fuzz/corpus/$t" "fuzz/regressions/$t"
    # 4 GiB is far above what any target needs: an input that makes one allocate that much is a bug.
    # proxy_conversation runs without libFuzzer's per-input timeout: its SIGALRM would interrupt
    # the sockets' blocking reads (EINTR) in the proxy's own handshakes; the target's 5 s wait for
    # each reply is its hang check.
    # Its proxy's client threads are still running when the fuzzer exits, so LeakSanitizer would
    # report their thread-local scratch as leaked: no leak check for it either.
    local extra=(-timeout=10)
    [ "$t" = proxy_conversation ] && extra=(-timeout=0 -detect_leaks=0)
    cargo +nightly fuzz run "$t" "fuzz/corpus/$t" "fuzz/regressions/$t" -- -max_total_time="$seconds" \
        -rss_limit_mb=4096 "${extra[@]}" -print_final_stats=1 > "fuzz/logs/$t.log" 2>&1 || {
        echo "$t: FAILED (input in fuzz/artifacts/$t, log fuzz/logs/$t.log)" >&2
        tail -30 "fuzz/logs/$t.log" >&2
        return 1
    }
    cargo +nightly fuzz cmin "$t" "fuzz/corpus/$t" -- "${extra[@]:1}" > "fuzz/logs/$t.cmin.log" 2>&1
    local runs
    runs=$(grep -o 'stat::number_of_executed_units: *[0-9]*' "fuzz/logs/$t.log" | grep -o '[0-9]*$')
    echo "$t: ${seconds} s, ${runs} executions, no crash; corpus $(ls "fuzz/corpus/$t" | wc -l) files"
}
# FUZZ_PARALLEL targets at a time (default 1; each takes one core).
parallel="${FUZZ_PARALLEL:-1}"
failed=0
pids=()
for t in "${targets[@]}"; do
    run_target "$t" & pids+=($!)
    if [ ${#pids[@]} -ge "$parallel" ]; then
        wait "${pids[0]}" || failed=1
        pids=("${pids[@]:1}")
    fi
done
for p in "${pids[@]}"; do wait "$p" || failed=1; done
# cmin renames what it keeps; the named seeds go back in (tests/corpus.rs checks them).
BAS_WRITE_SEEDS=1 cargo test --release --quiet --workspace --test corpus the_corpus_holds_the_seeds \
    > fuzz/logs/seeds.log 2>&1
exit "$failed"
