"""python -m bas_py.libero {cases,eval,collect,standin}: bas on real LIBERO (docs/libero.md)."""

from __future__ import annotations

import argparse
import json
import os
import sys
from typing import List, Optional

#: MuJoCo renders headless through EGL (Mesa's llvmpipe on a machine without a GPU).
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")


def _ints(s: str) -> List[int]:
    try:
        return [int(x) for x in s.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{s!r}: expected comma-separated integers") from None


def _json(s: str) -> dict:
    try:
        v = json.loads(s)
    except ValueError as err:
        raise argparse.ArgumentTypeError(f"{s!r}: not JSON ({err})") from None
    if not isinstance(v, dict):
        raise argparse.ArgumentTypeError(f"{s!r}: expected a JSON object of gate settings")
    return v


def _list(s: str) -> List[str]:
    return [x.strip() for x in s.split(",") if x.strip()]


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--suite", default="libero_object", help="LIBERO suite (default libero_object)")
    p.add_argument("--task", type=_ints, default=[0], help="task indices, comma-separated (default 0)")


def _run(p: argparse.ArgumentParser) -> None:
    p.add_argument("--policy", required=True, help="ws://HOST:PORT (an openpi-protocol server) or MODULE:ATTR (an object with infer(obs))")
    p.add_argument("--replan-steps", type=int, default=5, help="rows of each chunk executed per query (openpi's LIBERO default 5; OFT 8)")
    p.add_argument("--max-steps", type=int, default=None, help="step budget per episode (default the suite's: object 280, spatial 220, goal 300, 10 520)")
    p.add_argument("--cameras", type=_list, default=["observation/image", "observation/wrist_image"], help="the images the policy reads (default both)")
    p.add_argument("--render-size", type=int, default=256, help="MuJoCo render size (openpi's LIBERO example: 256)")
    p.add_argument("--image-size", type=int, default=224, help="the size sent, padded resize (openpi: 224)")
    p.add_argument("--privileged", action="store_true", help="also send every object's position as bas/object/<name> (the stand-in policy reads them)")
    p.add_argument("--connect-timeout", type=float, default=60.0, help="seconds to wait for the policy server's /healthz (default 60)")
    p.add_argument("--infer-timeout", type=float, default=300.0, help="seconds one inference may take before the run stops (default 300: a JAX policy compiles on its first call)")


def main(argv: Optional[List[str]] = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bas_py.libero", description=__doc__)
    sub = ap.add_subparsers(dest="cmd", required=True)

    c = sub.add_parser("cases", help="list every generated case with its BDDL diff")
    _common(c)
    c.add_argument("--conditions", type=_list, default=None, help="default: every condition")
    c.add_argument("--no-diff", action="store_true")

    e = sub.add_parser("eval", help="a campaign: arms x conditions x seeds x episodes, resumable")
    _common(e)
    _run(e)
    e.add_argument("--arms", type=_list, default=["frozen", "core"])
    e.add_argument("--conditions", type=_list, default=["clean", "control", "break:target_object"])
    e.add_argument("--seeds", type=_ints, default=[7])
    e.add_argument("--episodes", type=int, default=10, help="per task, condition, arm and seed (init state = episode mod 50)")
    e.add_argument("--service", default=None, help="calibrate through this running `bas serve` (e.g. bas/calibrate); default in process")
    e.add_argument("--checkpoint", default=None, help="the core's checkpoint for arms without @DIR (in process)")
    e.add_argument("--out", required=True)
    e.add_argument("--limit", type=int, default=None, help="run at most this many episodes now (the rest on the next run)")
    e.add_argument("--workers", type=int, default=1, help="episodes in parallel processes, each with its own environments and policy connection (default 1)")
    e.add_argument("--executor", default="local", choices=["local", "ray"], help="local: --workers processes here; ray: --workers Ray tasks at once, on --address or a local Ray instance (default local)")
    e.add_argument("--address", default=None, help="--executor ray: a running Ray cluster (default: a local instance for the run)")
    e.add_argument("--mask", default="ground-truth", help="pres/full: the probe's task mask: ground-truth (MuJoCo's segmentation: the robot and the case's objects of interest), iou:X, missed-target, random or none (default ground-truth)")
    e.add_argument("--visual-features", default="pixels", choices=["policy", "pixels"], help="pres/full: the gate's mid/late features: policy (its answers carry bas/visual_mid and bas/visual_late) or pixels (bas's image statistics, for a policy that returns only actions; default)")
    e.add_argument("--probe-view", default="canonical", choices=["canonical", "reference"], help="pres/full: bas's canonical probe view or the reference's background attenuation (default canonical)")
    e.add_argument("--gate", type=_json, default=None, help="in process only: the gate's settings as JSON (bas_gate::GateConfig keys, e.g. '{\"phase_unit\": \"chunks\"}'); a `bas serve` uses its own [gate]")

    k = sub.add_parser("collect", help="triplet records from the policy on LIBERO states")
    _common(k)
    _run(k)
    k.add_argument("--break", dest="break_", default="break:target_object", help="the break family queried")
    k.add_argument("--rollouts", type=int, default=10, help="clean rollouts per task (init states 0..)")
    k.add_argument("--stride", type=int, default=2, help="query the three instructions every STRIDE-th query of a rollout")
    k.add_argument("--val-fraction", type=float, default=0.2)
    k.add_argument("--out", required=True, help="records JSON (the reference format; then bas train --records)")

    s = sub.add_parser("standin", help="serve the STAND-IN scripted policy (tests only) with openpi's server")
    s.add_argument("--suite", default="libero_object")
    s.add_argument("--task", type=int, default=0)
    s.add_argument("--host", default="127.0.0.1")
    s.add_argument("--port", type=int, default=8000)
    s.add_argument("--horizon", type=int, default=10)

    a = ap.parse_args(argv)
    from .campaign import WorkerError
    from .cases import CaseError
    from .policy import PolicyError
    from ..store import StoreError

    try:
        return _dispatch(a)
    except (CaseError, PolicyError, StoreError, WorkerError, ValueError, FileNotFoundError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2


def _dispatch(a) -> int:
    from . import cases as cm

    if a.cmd == "cases":
        for t in a.task:
            original = open(cm.bddl_path(a.suite, t)).read()
            for cond in a.conditions or cm.CONDITIONS:
                try:
                    found = cm.cases(a.suite, t, cond)
                except cm.CaseError as err:
                    print(f"# {a.suite}/{t} {cond}: none ({err})")
                    continue
                for case in found:
                    print(f"{case.id}\t{case.what}\t{case.language!r}")
                    if not a.no_diff and case.bddl != original:
                        print(case.diff(original))
        return 0
    if a.cmd == "standin":
        from .standin import serve

        serve(a.suite, a.task, a.host, a.port, a.horizon)
        return 0
    if a.replan_steps < 1:
        raise ValueError(f"--replan-steps {a.replan_steps}: expected at least 1")
    from .policy import connect

    if a.cmd == "eval":
        import bas_py

        from .campaign import GATED, make_plan, run_campaign
        from .preserve import Preserve
        from ..store import Store

        if a.gate is not None and a.service:
            raise ValueError("--gate sets an in-process calibrator's gate; a running `bas serve` uses its own (bas serve --config FILE, its [gate] table)")
        settings = {"libero": {"suite": a.suite, "replan_steps": a.replan_steps, "max_steps": a.max_steps, "cameras": a.cameras, "render_size": a.render_size, "image_size": a.image_size, "privileged": a.privileged}}
        plan = make_plan(a.suite, a.task, a.conditions, a.arms, a.seeds, a.episodes, a.checkpoint, settings, bas_py.MODES)
        if any(arm["mode"] in GATED for arm in plan["arms"]):
            if "observation/image" not in a.cameras:
                raise ValueError("pres/full probe the third-person view: --cameras must include observation/image")
            plan["settings"]["libero"]["preserve"] = Preserve(a.mask, a.visual_features, a.probe_view).settings()
        if a.gate is not None:
            plan["settings"]["libero"]["gate"] = a.gate
            for ck in plan["files"]:  # a gate setting bas does not know is refused now, by name
                bas_py.Calibrator.load(ck, gate=a.gate)
        Store(a.out, plan).close()  # another plan in --out is refused before the policy is asked
        connect(a.policy, a.connect_timeout, a.infer_timeout)  # a policy that is not there is named before any worker starts
        store = run_campaign(a.out, plan, a.policy, a.service, limit=a.limit, workers=a.workers, connect_timeout=a.connect_timeout, infer_timeout=a.infer_timeout, executor=a.executor, address=a.address)
        print(f"{len(store.rows)} episodes in {a.out}; `bas report --campaign {a.out}` prints the tables")
        return 0
    from .collect import collect

    policy = connect(a.policy, a.connect_timeout, a.infer_timeout)
    n = collect(a.suite, a.task, policy, a.break_, a.rollouts, a.stride, a.val_fraction, a.out, a.replan_steps, a.cameras, a.render_size, a.image_size, a.max_steps, a.privileged)
    print(f"{n} triplet records in {a.out}; then: bas train --records {a.out} --out CKPT --action-dim 7")
    return 0


if __name__ == "__main__":
    sys.exit(main())
