#!/usr/bin/env python3
"""Latency of bas from Python, as a carrier's process sees it.

    bas serve --service bench/py &
    python3 benches/python_latency.py --service bench/py [--chunks 2000 --passes 3] [--period-ms 50]
        [--arms client,in_process,floor] [--server-pid PID]

Times `bas_py.Client.calibrate` against the running server and `bas_py.Calibrator.calibrate` in
process (the same checkpoint: the embedded default is `assets/default-checkpoint`), 10 x 7 core
requests with a text instruction. With `--period-ms P` one call is made every P ms, and on the
ticks between the same process times a trivial numpy operation after the same sleep (the
machine's own cold path), so that what bas adds is the difference. Prints p50 / p95 in µs per
pass and their medians over the passes, and with `--server-pid` the server's CPU (% of one core)
while the client ran; `--json FILE` writes them. The `floor` arm is the machine's own cross-process
wake-up at the same cadence: 8 bytes to a child process blocked in read() on a pipe and 8 bytes back;
with it, each arm's added latency (over its trivial operation) is printed in floors.
"""

import argparse
import json
import os
import statistics
import subprocess
import sys
import time

import numpy as np

import bas_py


def percentiles(xs):
    xs = sorted(xs)

    def at(q):
        return xs[min(len(xs) - 1, int(round(q * (len(xs) - 1))))]

    return at(0.50), at(0.95)


class PipeFloor:
    """A child process that echoes 8 bytes; `calibrate` is one round trip to it."""

    ECHO = "import os\nwhile True:\n    b = os.read(0, 8)\n    if not b:\n        break\n    os.write(1, b)\n"

    def __init__(self):
        self.child = subprocess.Popen([sys.executable, "-c", self.ECHO], stdin=subprocess.PIPE, stdout=subprocess.PIPE, bufsize=0)
        self.w, self.r = self.child.stdin.fileno(), self.child.stdout.fileno()

    def calibrate(self, base, instruction=None):
        os.write(self.w, b"12345678")
        got = b""
        while len(got) < 8:
            got += os.read(self.r, 8 - len(got))


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--service", default="bas/calibrate")
    ap.add_argument("--checkpoint", default="assets/default-checkpoint")
    ap.add_argument("--chunks", type=int, default=2000)
    ap.add_argument("--passes", type=int, default=3)
    ap.add_argument("--warmup", type=int, default=50)
    ap.add_argument("--period-ms", type=float, default=0.0)
    ap.add_argument("--arms", default="client,in_process")
    ap.add_argument("--server-pid", type=int)
    ap.add_argument("--json")
    a = ap.parse_args()
    if a.chunks < 1 or a.passes < 1 or a.warmup < 0 or a.period_ms < 0:
        ap.error("--chunks and --passes must be >= 1, --warmup and --period-ms >= 0")
    arms = [x for x in a.arms.split(",") if x]
    if not arms or any(x not in ("client", "in_process", "floor") for x in arms):
        ap.error(f"--arms takes client, in_process and/or floor, got {a.arms!r}")

    rng = np.random.default_rng(0)
    base = rng.uniform(-0.5, 0.5, (10, 7)).astype(np.float32)
    text = "pick up the milk and place it in the basket"
    make = {
        "client": lambda: bas_py.Client(a.service, timeout=5.0),
        "in_process": lambda: bas_py.Calibrator.load(a.checkpoint),
        "floor": PipeFloor,
    }
    arms = {x: make[x]() for x in arms}

    def trivial():
        return base + 1.0

    period = a.period_ms / 1e3
    rows = {}
    cpu = {}
    for name, cal in arms.items():
        def call(cal=cal):
            return cal.calibrate(base, instruction=text)

        for _ in range(a.warmup):
            call()
        started = (time.perf_counter(), server_cpu_s(a.server_pid))
        per_pass = {"call": [], "trivial": []}
        for _ in range(a.passes):
            times = {"call": [], "trivial": []}
            tick = time.perf_counter()
            for _ in range(a.chunks):
                for what, f in (("call", call), ("trivial", trivial)):
                    if period:
                        tick += period
                        time.sleep(max(0.0, tick - time.perf_counter()))
                    elif what == "trivial":
                        continue
                    t0 = time.perf_counter_ns()
                    f()
                    times[what].append((time.perf_counter_ns() - t0) / 1e3)
            for what, xs in times.items():
                if xs:
                    per_pass[what].append(percentiles(xs))
        if a.server_pid and name == "client":
            wall = time.perf_counter() - started[0]
            cpu[name] = round(100 * (server_cpu_s(a.server_pid) - started[1]) / wall, 1)
        rows[name] = {
            what: {
                "p50_us": [round(p[0], 2) for p in ps],
                "p95_us": [round(p[1], 2) for p in ps],
                "median_p50_us": round(statistics.median(p[0] for p in ps), 2),
                "median_p95_us": round(statistics.median(p[1] for p in ps), 2),
            }
            for what, ps in per_pass.items()
            if ps
        }
    where = f"one call every {2 * a.period_ms:g} ms" if period else "back to back"
    print(f"bas_py, 10 x 7 core, {where}; {a.passes} passes x {a.chunks} chunks; µs")
    print("| what | p50 per pass | p95 per pass | median p50 | median p95 |")
    print("|---|---|---|---|---|")
    for name, r in rows.items():
        for what, s in r.items():
            label = name if what == "call" else f"{name}: trivial numpy op after the same sleep"
            print(f"| {label} | {s['p50_us']} | {s['p95_us']} | {s['median_p50_us']} | {s['median_p95_us']} |")
    for name, c in cpu.items():
        print(f"server CPU while the {name} ran: {c}% of one core")
    floor = rows.get("floor", {}).get("call")
    if floor and period:
        for name, r in rows.items():
            if name != "floor" and "trivial" in r:
                for q in ("p50", "p95"):
                    added = r["call"][f"median_{q}_us"] - r["trivial"][f"median_{q}_us"]
                    rows[name][f"added_{q}_over_floor_{q}"] = round(added / floor[f"median_{q}_us"], 2)
                    print(f"{name}: added {q} {added:.1f} µs = {added / floor[f'median_{q}_us']:.2f}x the floor's {floor[f'median_{q}_us']:.1f}")
    if a.json:
        with open(a.json, "w") as f:
            json.dump({"period_ms": a.period_ms, "chunks": a.chunks, "passes": a.passes, "rows": rows, "server_cpu_percent": cpu}, f, indent=1)


def server_cpu_s(pid):
    """User + system CPU seconds of a process (0 without a pid)."""
    if not pid:
        return 0.0
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


if __name__ == "__main__":
    main()
