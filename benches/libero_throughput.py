"""LIBERO episodes per second through the CLI (`python -m bas_py.libero eval`): the STAND-IN policy
behind openpi's websocket server, both cameras rendered at 256 and sent at 224 on query steps, 5 rows
per query, one clean task; one process against `--workers 2` and `--executor ray --workers 2`, each
campaign a fresh directory (its environment builds included), alternated, medians.

  LIBERO venv: python benches/libero_throughput.py [--episodes N] [--repeats R]
"""

import argparse
import json
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import time

ENV = {**os.environ, "MUJOCO_GL": "egl", "PYOPENGL_PLATFORM": "egl"}

ap = argparse.ArgumentParser()
ap.add_argument("--episodes", type=int, default=6)
ap.add_argument("--repeats", type=int, default=2)
a = ap.parse_args()

with socket.socket() as s:
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
server = subprocess.Popen([sys.executable, "-m", "bas_py.libero", "standin", "--port", str(port)], env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
from bas_py.libero.policy import WebsocketPolicy  # noqa: E402

WebsocketPolicy(f"ws://127.0.0.1:{port}", connect_timeout=120)
ways = {"1 process": [], "--workers 2": ["--workers", "2"], "ray, 2 workers": ["--executor", "ray", "--workers", "2"]}
rates = {w: [] for w in ways}
try:
    for r in range(a.repeats):
        for w, extra in ways.items() if r % 2 == 0 else reversed(ways.items()):
            out = tempfile.mkdtemp(prefix="bas-libero-tp-")
            t0 = time.perf_counter()
            subprocess.run([sys.executable, "-m", "bas_py.libero", "eval", "--policy", f"ws://127.0.0.1:{port}", "--arms", "frozen", "--conditions", "clean", "--episodes", str(a.episodes), "--privileged", "--out", out, *extra], env=ENV, check=True, capture_output=True)
            wall = time.perf_counter() - t0
            n = sum(1 for _ in open(os.path.join(out, "episodes.jsonl")))
            rates[w].append(n / wall)
            print(f"{w}: {n} episodes in {wall:.1f} s ({json.load(open(os.path.join(out, 'meta.json')))['wall_s']} s in the campaign)", flush=True)
finally:
    server.terminate()
base = statistics.median(rates["1 process"])
for w, v in rates.items():
    m = statistics.median(v)
    print(f"{w}: median {m:.3f} episodes/s (x{m / base:.2f} of one process) over {len(v)} campaigns")
