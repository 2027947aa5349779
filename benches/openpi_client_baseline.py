"""The OpenPI client side of the latency baseline: openpi-client's own WebsocketClientPolicy
(msgpack-numpy over WebSocket, as OpenPI robots talk to their policy servers) calling bas's
WebSocket server. Run by `bas bench latency --transport openpi`; prints one JSON object with
the per-chunk round trips in microseconds (warm-up excluded)."""

import argparse
import json
import time

import numpy as np
from openpi_client import websocket_client_policy


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--url", required=True)
    p.add_argument("--chunks", type=int, default=200)
    p.add_argument("--passes", type=int, default=3)
    p.add_argument("--warmup", type=int, default=20)
    p.add_argument("--horizon", type=int, default=10)
    p.add_argument("--dim", type=int, default=7)
    p.add_argument("--mode", default="core")
    # One chunk every P ms (0: back to back); then, after each counted chunk and the same sleep,
    # a trivial numpy operation: what this process's own wake-up costs.
    p.add_argument("--period-ms", type=float, default=0.0)
    a = p.parse_args()
    policy = websocket_client_policy.WebsocketClientPolicy(host=a.url)
    n = a.horizon * a.dim
    base = (np.sin(np.arange(n, dtype=np.float32) * 0.37) * 0.5).reshape(a.horizon, a.dim)
    obs = {"actions": base, "prompt": "pick up the milk and place it in the basket", "mode": a.mode}
    e2e, server, trivial = [], [], []
    period = a.period_ms / 1e3
    next_tick = time.perf_counter()

    def tick() -> None:
        nonlocal next_tick
        if period > 0:
            next_tick += period
            wait = next_tick - time.perf_counter()
            if wait > 0:
                time.sleep(wait)
            else:
                next_tick = time.perf_counter()

    for _ in range(a.passes):
        for _ in range(a.warmup):
            tick()
            policy.infer(obs)
        for _ in range(a.chunks):
            tick()
            t0 = time.perf_counter_ns()
            out = policy.infer(obs)
            e2e.append((time.perf_counter_ns() - t0) / 1e3)
            server.append(float(out["bas_timing"]["server_us"]))
            assert out["actions"].shape == (a.horizon, a.dim)
            if period > 0:
                tick()
                t0 = time.perf_counter_ns()
                float(base.sum())
                trivial.append((time.perf_counter_ns() - t0) / 1e3)
    print(json.dumps({"end_to_end": e2e, "server": server, "trivial_after_sleep": trivial}))


if __name__ == "__main__":
    main()
