"""Soak test of `bas proxy` (not in CI; `scripts/soak.sh --proxy [SECONDS] [CLIENTS]`).

openpi-client processes send observations through `bas proxy` to a stand-in upstream
(crates/bas-py/tests/conftest.py's StandInOpenPIServer, in a process of its own) that tags each
answer with the observation's `observation/state[0]` and, on request, misbehaves: a second frame
right after the answer, a second frame 0.25 s later, a slow answer. Every 5-15 s, at random, the
upstream or the proxy is SIGKILLed and restarted. Every answer a client gets is compared with the
in-process calibrator on its own observation's chunk: one that matches another observation's (or
nothing) is *crossed*. An observation with neither an answer nor an error within 30 s is *lost*.
Errors (the upstream or the proxy gone, a refused connection) are expected while they restart; the
client reconnects and goes on. The report (JSON on stdout) gives observations, answers, errors by
kind, crossed and lost (both must be 0); exit 1 unless both are 0.
"""

import json
import multiprocessing as mp
import os
import random
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
BAS = Path(os.environ.get("BAS_BIN", ROOT / "target" / "release" / "bas"))
TESTS = ROOT / "crates" / "bas-py" / "tests"
CHECKPOINT = ROOT / "assets" / "default-checkpoint"
INSTRUCTION = "pick up the milk and place it in the basket"
#: How each observation asks the stand-in upstream to behave (None: answer once, at once).
HOW = [None] * 6 + ["twice", "late", "slow"]
ANSWER_WITHIN_S = 30.0


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_upstream(port):
    code = f"import sys, time; sys.path.insert(0, {str(TESTS)!r}); from conftest import StandInOpenPIServer; StandInOpenPIServer(port={port}, slow=0.5); time.sleep(10**9)"
    return subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def start_proxy(port, upstream_port):
    return subprocess.Popen([str(BAS), "proxy", "--upstream", f"ws://127.0.0.1:{upstream_port}", "--listen", f"127.0.0.1:{port}", "--checkpoint", str(CHECKPOINT), "--upstream-timeout", "5"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def call(policy, obs):
    """openpi-client's infer on a thread (its recv has no timeout): (answer, error) or None if
    neither came within ANSWER_WITHIN_S."""
    out = []

    def run():
        try:
            out.append((policy.infer(obs), None))
        except Exception as e:  # noqa: BLE001 (counted by kind)
            out.append((None, e))

    t = threading.Thread(target=run, daemon=True)
    t.start()
    t.join(ANSWER_WITHIN_S)
    return out[0] if out else None


def client(k, port, seconds, results):
    sys.path.insert(0, str(TESTS))
    from conftest import chunk
    from openpi_client.websocket_client_policy import WebsocketClientPolicy

    import bas_py

    local = bas_py.Calibrator.load(str(CHECKPOINT))
    base = chunk(5).astype(np.float64)
    rng = random.Random(k)
    counts = {"observations": 0, "answers": 0, "crossed": 0, "lost": 0}
    errors = {}
    policy = None
    seq = 0
    until = time.time() + seconds
    while time.time() < until:
        if policy is None:
            try:
                policy = WebsocketClientPolicy("127.0.0.1", port)
            except Exception as e:  # noqa: BLE001
                errors[f"connect: {type(e).__name__}"] = errors.get(f"connect: {type(e).__name__}", 0) + 1
                time.sleep(0.2)
                continue
        seq += 1
        tag = float(k * 1_000_000 + seq)
        state = np.zeros(8)
        state[0] = tag
        obs = {"observation/image": np.zeros((224, 224, 3), np.uint8), "observation/wrist_image": np.zeros((224, 224, 3), np.uint8), "observation/state": state, "prompt": INSTRUCTION}
        how = rng.choice(HOW)
        if how:
            obs["stand_in"] = how
        counts["observations"] += 1
        got = call(policy, obs)
        if got is None:
            counts["lost"] += 1
            policy = None
            continue
        answer, err = got
        if err is not None:
            name = type(err).__name__
            errors[name] = errors.get(name, 0) + 1
            policy = None  # reconnect: the proxy or the upstream went away
            continue
        counts["answers"] += 1
        want = local.calibrate((base + tag).astype(np.float32), INSTRUCTION).action
        if not np.allclose(answer["actions"], want, atol=1e-4):
            counts["crossed"] += 1
    results.put({"client": k, **counts, "errors": errors})


def main():
    seconds = float(sys.argv[1]) if len(sys.argv) > 1 else 1800.0
    clients = int(sys.argv[2]) if len(sys.argv) > 2 else 3
    up_port, px_port = free_port(), free_port()
    upstream, proxy = start_upstream(up_port), start_proxy(px_port, up_port)
    time.sleep(2.0)
    ctx = mp.get_context("spawn")
    results = ctx.Queue()
    procs = [ctx.Process(target=client, args=(k, px_port, seconds, results)) for k in range(clients)]
    for p in procs:
        p.start()
    rng = random.Random(0)
    kills = {"upstream": 0, "proxy": 0}
    t_end = time.time() + seconds
    try:
        while time.time() < t_end:
            time.sleep(min(rng.uniform(5, 15), max(0.0, t_end - time.time())))
            if time.time() >= t_end:
                break
            which = rng.choice(["upstream", "proxy"])
            victim = upstream if which == "upstream" else proxy
            victim.send_signal(signal.SIGKILL)
            victim.wait()
            kills[which] += 1
            time.sleep(rng.uniform(0.1, 1.0))
            if which == "upstream":
                upstream = start_upstream(up_port)
            else:
                proxy = start_proxy(px_port, up_port)
        rows = [results.get(timeout=ANSWER_WITHIN_S + 60) for _ in procs]
    finally:
        for p in procs:
            p.join(timeout=10)
        for p in (upstream, proxy):
            p.kill()
    total = {k: sum(r[k] for r in rows) for k in ("observations", "answers", "crossed", "lost")}
    errors = {}
    for r in rows:
        for k, v in r["errors"].items():
            errors[k] = errors.get(k, 0) + v
    report = {"seconds": seconds, "clients": clients, "kills": kills, **total, "errors": errors, "per_client": rows}
    print(json.dumps(report, indent=1))
    return 0 if total["crossed"] == 0 and total["lost"] == 0 and total["answers"] > 0 else 1


if __name__ == "__main__":
    sys.exit(main())
