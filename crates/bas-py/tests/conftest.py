"""Shared fixtures: the built `bas` binary, the repository's default checkpoint, a running
`bas serve`, and a stand-in upstream OpenPI policy server (named as such)."""

import os
import subprocess
import threading
import time
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[3]
BAS = Path(os.environ.get("BAS_BIN", ROOT / "target" / "release" / "bas"))
CHECKPOINT = ROOT / "assets" / "default-checkpoint"
INSTRUCTION = "pick up the milk and place it in the basket"


def chunk(seed: int = 0, h: int = 10, d: int = 7) -> np.ndarray:
    return (np.sin((np.arange(h * d, dtype=np.float32) + 1) * (seed + 3) * 0.137) * 0.8).astype(np.float32).reshape(h, d)


class BasProcess:
    """A `bas` subcommand running in the background: started, waited for until its log says
    `ready`, its log kept in `lines`, terminated by `stop`."""

    def __init__(self, args, ready: str, env=None):
        assert BAS.exists(), f"{BAS} not built (cargo build --release)"
        self.proc = subprocess.Popen([str(BAS), *args], stderr=subprocess.PIPE, text=True, env=env)
        self.lines = []
        deadline = time.time() + 20
        while time.time() < deadline:
            line = self.proc.stderr.readline()
            self.lines.append(line)
            if ready in line:
                threading.Thread(target=self._drain, daemon=True).start()
                return
        raise RuntimeError(f"bas {args[0]} did not start:\n" + "".join(self.lines))

    def _drain(self):
        for line in self.proc.stderr:
            self.lines.append(line)

    def stop(self):
        self.proc.terminate()
        self.proc.wait(timeout=10)


class Serve(BasProcess):
    def __init__(self, service: str, *extra: str):
        self.service = service
        super().__init__(["serve", "--service", service, *extra], "serving")


@pytest.fixture
def serve(request):
    s = Serve(f"pytest/{os.getpid()}/{request.node.name}")
    yield s
    s.stop()


class StandInOpenPIServer:
    """A stand-in upstream OpenPI policy server (not openpi's code): the same protocol as
    openpi's WebsocketPolicyServer (metadata frame on connect, msgpack-numpy frames, errors as text
    frames, keepalive pings), answering each observation with a fixed float64 [10, 7] chunk plus
    the observation's `observation/state[0]` (so a reply shows which observation it answers), an
    error text frame when the prompt is "fail", and closing the connection when it is "close".
    `ping_interval` / `ping_timeout` are websockets' keepalive (openpi's server: 20 s / 20 s);
    `delay` holds each answer back, so pings arrive while a request is pending.

    Misbehaviour on request, by the observation's `stand_in` key: "twice" sends the answer and
    then a second frame (the chunk + 1000); "late" sends the answer, then the second frame after
    `late` s; "slow" answers after `slow` s; "hang" never answers (`hanging` counts them); "garbage"
    answers with bytes that are not msgpack. `log` records which connection carried each
    observation."""

    def __init__(self, ping_interval=None, ping_timeout=None, delay=0.0, late=0.25, slow=1.0, port=0):
        from openpi_client import msgpack_numpy
        from websockets.exceptions import ConnectionClosed
        from websockets.sync.server import serve as ws_serve

        self.actions = chunk(5).astype(np.float64)
        self.connections = 0
        self.hanging = 0
        self.log = []  # per observation: (connection number, when it opened, observation/state[0])
        self._stopped = threading.Event()
        packer = msgpack_numpy.Packer()

        def handler(ws):
            self.connections += 1
            conn, opened = self.connections, time.monotonic()
            ws.send(packer.pack({"policy": "stand-in", "action_horizon": 10}))
            try:
                for msg in ws:
                    obs = msgpack_numpy.unpackb(msg)
                    self.log.append((conn, opened, float(obs["observation/state"][0]) if "observation/state" in obs else None))
                    if obs.get("prompt") == "fail":
                        ws.send("stand-in upstream error: told to fail")
                        continue
                    if obs.get("prompt") == "close":
                        ws.close()
                        return
                    how = obs.get("stand_in")
                    if how == "hang":
                        self.hanging += 1
                        self._stopped.wait(60)
                        return
                    if how == "garbage":
                        ws.send(b"hello, I am not msgpack")
                        continue
                    time.sleep(delay + (slow if how == "slow" else 0.0))
                    tag = float(obs["observation/state"][0]) if "observation/state" in obs else 0.0
                    ws.send(packer.pack({"actions": self.actions + tag, "server_timing": {"infer_ms": 0.0}}))
                    if how in ("twice", "late"):
                        if how == "late":
                            time.sleep(late)
                        ws.send(packer.pack({"actions": self.actions + tag + 1000, "server_timing": {"infer_ms": 0.0}}))
            except ConnectionClosed:
                return

        self.server = ws_serve(handler, "127.0.0.1", port, compression=None, max_size=None, ping_interval=ping_interval, ping_timeout=ping_timeout)
        self.port = self.server.socket.getsockname()[1]
        threading.Thread(target=self.server.serve_forever, daemon=True).start()

    def observations_per_connection(self):
        from collections import Counter

        return Counter(c for c, _, _ in self.log)

    def stop(self):
        self._stopped.set()
        self.server.shutdown()


@pytest.fixture
def upstream():
    s = StandInOpenPIServer()
    yield s
    s.stop()
