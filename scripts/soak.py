"""Soak test of `bas serve` (not in CI; `scripts/soak.sh [SECONDS] [CLIENTS]`).

Several client processes send a mix of good and bad traffic for a stated time while the server is
reloaded (SIGHUP, every 20 s) and restarted (SIGKILL or SIGTERM, every 60 s, alternating). Every good
calibrate and probe is compared bit for bit against the in-process calibrator of the same checkpoint;
every bad request must be refused with ValueError. The report (JSON on stdout) gives requests by kind,
errors by kind, lost (a good request that failed) and mismatched responses (both must be 0) and the
server's RSS over time (per server process: first and last sample after warm-up, must stay within 10%).
"""

import json
import multiprocessing as mp
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

import bas_py

ROOT = Path(__file__).resolve().parents[1]
BAS = Path(os.environ.get("BAS_BIN", ROOT / "target" / "release" / "bas"))
INSTRUCTIONS = ["pick up the milk and place it in the basket", "put the ketchup in the basket", "grab the butter", "xyzzy", "   "]


def rss_kb(pid):
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except OSError:
        return None
    return None


def start(service, ckpt):
    p = subprocess.Popen([str(BAS), "serve", "--service", service, "--checkpoint", str(ckpt)], stderr=subprocess.DEVNULL)
    deadline = time.time() + 20
    while time.time() < deadline:
        try:
            bas_py.Client(service, timeout=0.2).info()
            return p
        except (ConnectionError, TimeoutError):
            time.sleep(0.05)
    raise RuntimeError("bas serve did not come up")


def client(k, service, ckpt, seconds, out):
    rng = np.random.default_rng(k)
    local = bas_py.Calibrator.load(ckpt)
    c = bas_py.Client(service, timeout=10.0)
    counts = {"good": 0, "probe": 0, "bad_refused": 0, "bad_accepted": 0, "lost": 0, "mismatch": 0}
    errors = {}
    until = time.time() + seconds
    while time.time() < until:
        r = rng.random()
        try:
            if r < 0.6:
                base = rng.uniform(-1, 1, (10, 7)).astype(np.float32)
                text = INSTRUCTIONS[rng.integers(len(INSTRUCTIONS))]
                mode = ["core", "frozen", "random"][rng.integers(3)]
                chunk = int(rng.integers(100))
                got = c.calibrate(base, text, mode=mode, chunk_index=chunk)
                counts["good"] += 1
                if not np.array_equal(got.action, local.calibrate(base, text, mode=mode, chunk_index=chunk).action):
                    counts["mismatch"] += 1
            elif r < 0.75:
                img = rng.integers(0, 256, (int(rng.integers(8, 64)), int(rng.integers(8, 64)), 3), dtype=np.uint8)
                ref = bool(rng.integers(2))
                if not np.array_equal(c.probe(img, reference=ref), local.probe(img, reference=ref)):
                    counts["mismatch"] += 1
                counts["probe"] += 1
            else:
                kind = rng.integers(3)
                try:
                    if kind == 0:
                        c.calibrate(rng.uniform(-1, 1, (10, 6)).astype(np.float32), INSTRUCTIONS[0])
                    elif kind == 1:
                        c.calibrate(np.full((10, 7), np.nan, np.float32), INSTRUCTIONS[0])
                    else:
                        c.calibrate(rng.uniform(-1, 1, (10, 7)).astype(np.float32), features=np.zeros(3, np.float32))
                    counts["bad_accepted"] += 1
                except ValueError as e:
                    counts["bad_refused"] += 1
                    errors[str(e).split(":")[0][:60]] = errors.get(str(e).split(":")[0][:60], 0) + 1
        except (ConnectionError, TimeoutError, RuntimeError) as e:
            counts["lost"] += 1
            errors[type(e).__name__] = errors.get(type(e).__name__, 0) + 1
    out.put({"client": k, "counts": counts, "errors": errors})


def main():
    seconds = float(sys.argv[1]) if len(sys.argv) > 1 else 1800
    clients = int(sys.argv[2]) if len(sys.argv) > 2 else 3
    service = f"soak/{os.getpid()}"
    tmp = Path(tempfile.mkdtemp(prefix="bas-soak-"))
    ckpt = tmp / "ckpt"
    ckpt.mkdir()
    for f in ["calibrator.json", "calibrator.safetensors"]:
        (ckpt / f).write_bytes((ROOT / "assets" / "default-checkpoint" / f).read_bytes())
    server = start(service, ckpt)
    q = mp.Queue()
    procs = [mp.Process(target=client, args=(k, service, str(ckpt), seconds, q)) for k in range(clients)]
    for p in procs:
        p.start()
    t0 = time.time()
    lifetimes = [{"pid": server.pid, "rss_kb": []}]
    events = []
    next_hup, next_restart, kill = t0 + 20, t0 + 60, True
    while time.time() - t0 < seconds:
        time.sleep(5)
        lifetimes[-1]["rss_kb"].append(rss_kb(server.pid))
        now = time.time()
        if now >= next_hup:
            server.send_signal(signal.SIGHUP)
            events.append((round(now - t0), "SIGHUP"))
            next_hup = now + 20
        if now >= next_restart:
            (server.kill if kill else server.terminate)()
            server.wait()
            events.append((round(now - t0), "SIGKILL" if kill else "SIGTERM"))
            server = start(service, ckpt)
            lifetimes.append({"pid": server.pid, "rss_kb": []})
            next_restart, kill = now + 60, not kill
    results = [q.get() for _ in procs]
    for p in procs:
        p.join()
    info = bas_py.Client(service, timeout=5).info()
    server.terminate()
    server.wait()
    total = {k: sum(r["counts"][k] for r in results) for k in results[0]["counts"]}
    errors = {}
    for r in results:
        for k, v in r["errors"].items():
            errors[k] = errors.get(k, 0) + v
    flat = []
    for life in lifetimes:
        s = [v for v in life["rss_kb"] if v]
        if len(s) >= 3:
            warm = s[1:]  # the first sample is taken before the first requests warm the caches
            flat.append({"pid": life["pid"], "first_kb": warm[0], "last_kb": warm[-1], "max_kb": max(warm), "growth": round(warm[-1] / warm[0] - 1, 4)})
    report = {
        "seconds": seconds, "clients": clients, "requests": total, "errors_by_kind": errors, "events": events,
        "server_rss": flat, "last_server_info": {k: info[k] for k in ["requests_served", "requests_refused", "requests_panicked"]},
        "ok": total["lost"] == 0 and total["mismatch"] == 0 and total["bad_accepted"] == 0 and all(abs(f["growth"]) <= 0.10 for f in flat),
    }
    print(json.dumps(report, indent=2))
    sys.exit(0 if report["ok"] else 1)


if __name__ == "__main__":
    main()
