"""bas's overhead per LIBERO episode: the same episodes (scenes, STAND-IN policy in process,
both cameras rendered at 256 and sent at 224 on query steps, 5 rows per query) run as a plain
loop (no bas) and with every chunk sent through bas's in-process Calibrator (mode frozen, so both
arms execute the same actions and take the same steps: the difference is bas's cost alone),
alternated, medians; and the calibration's own share of the bas episodes (its timed calls).

  LIBERO venv: python benches/libero_overhead.py [--episodes N] [--checkpoint DIR]
"""

import argparse
import os
import statistics
import time

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import bas_py  # noqa: E402
from bas_py.libero import campaign, cases, env as lenv, standin  # noqa: E402

ap = argparse.ArgumentParser()
ap.add_argument("--episodes", type=int, default=6)
ap.add_argument("--checkpoint", default="assets/default-checkpoint")
a = ap.parse_args()
case = cases.cases("libero_object", 0, "clean")[0]
env = lenv.LiberoEnv(case)
pol = standin.StandInPolicy("libero_object", 0)
cal = bas_py.Calibrator.load(a.checkpoint)
times = {"plain": [], "bas": []}
steps = {"plain": [], "bas": []}
share = []
for e in range(a.episodes):
    for name, c in (("plain", None), ("bas", cal)) if e % 2 == 0 else (("bas", cal), ("plain", None)):
        t0 = time.perf_counter()
        row = campaign.run_episode(env, case, pol, c, "frozen", 7, e, 5, 280, privileged=True)
        times[name].append(time.perf_counter() - t0)
        steps[name].append(row["steps"])
        if c is not None:
            share.append(sum(row["latency_us"]) * 1e-6 / times[name][-1])
env.close()
p, b = statistics.median(times["plain"]), statistics.median(times["bas"])
print(f"{a.episodes} episodes each, median wall per episode: plain {p:.3f} s, through bas {b:.3f} s ({100 * (b - p) / p:+.2f}%); calibration's share of a bas episode: median {100 * statistics.median(share):.3f}% (steps {steps['plain']} / {steps['bas']})")
