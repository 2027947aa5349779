"""Episodes and campaigns on LIBERO: the policy's chunks, calibrated by an arm, executed
``replan_steps`` rows per query, outcomes by LIBERO's own predicates.

The protocol is `bas eval`'s (`bas_eval::campaign`): clean success is the case's goal; under a
break every episode is New (the changed goal holds), Old (the original goal holds on the same
state) or Other; the first to hold ends the episode, New first when both hold on one step;
Other is a timeout (the step budget ran out) or, never here, an early end. Every arm meets the
same scenes: episode e of seed s starts from init state e mod 50 with numpy seed
``scene_seed(s, e)`` (LIBERO places fixtures from it), and a condition with several cases uses
case e mod len on every arm.
"""

from __future__ import annotations

import json
import os
import platform
import queue
import time
from collections import deque
from typing import Callable, Dict, Optional, Sequence

import numpy as np

from . import cases as cases_mod
from .env import STILL, WAIT_STEPS, LiberoEnv, max_steps
from .policy import PolicyError, check_actions
from .preserve import Preserve
from ..store import Store, arm, digest_dir, key_of, keys, scene_seed

#: The modes that blend in the policy's action on the probe view through the gate (Eq. 8-9).
GATED = ("pres", "full")
#: Executed rows kept per episode for the prefix diagnostic (`bas_eval::rollout::PREFIX_STEPS`).
PREFIX_STEPS = 16


def task_label(suite: str, task: int) -> str:
    return f"{suite}/{task}"


def parse_task_label(label: str):
    suite, _, t = label.rpartition("/")
    return suite, int(t)


class Calibration:
    """The arms' calibration: through a running `bas serve` (``service``; its own gate
    settings) or in process (one ``bas_py.Calibrator`` per checkpoint, with ``gate``)."""

    def __init__(self, service: Optional[str] = None, timeout: float = 2.0, gate: Optional[Dict] = None):
        self.service, self.timeout, self.gate = service, timeout, gate
        self._by_ckpt: Dict[str, object] = {}
        self._client = None

    def for_arm(self, a: Dict):
        import bas_py

        if self.service:
            if self._client is None:
                self._client = bas_py.Client(self.service, timeout=self.timeout)
            return self._client
        ck = a.get("checkpoint")
        if ck is None:
            return None
        if ck not in self._by_ckpt:
            self._by_ckpt[ck] = bas_py.Calibrator.load(ck, gate=self.gate)
        return self._by_ckpt[ck]


def run_episode(env: LiberoEnv, case: cases_mod.Case, policy, calibrator, mode: str, seed: int, episode: int, replan_steps: int, budget: int, privileged: bool = False, preserve: Optional[Preserve] = None) -> Dict:
    """One episode; the row `bas report` reads (`bas_eval::rollout::EpisodeResult` fields).
    pres/full also query the policy on the probe view of every query's observation (``preserve``)."""
    gated = mode in GATED
    if gated and (calibrator is None or preserve is None):
        raise ValueError(f"mode {mode}: needs a calibrator and the probe settings")
    ep_seed = scene_seed(seed, episode)
    init_index = episode % len(env.init_states)
    env.reset(ep_seed, init_index)
    for _ in range(WAIT_STEPS):
        env.step(STILL)
    if case.is_break and env.goal_holds(case.goal):
        raise cases_mod.CaseError(f"{case.id}: its goal already holds at init state {init_index}; the case cannot tell New from a still arm")
    row = {"outcome": "other_or_timeout", "episode_seed": ep_seed, "steps": 0, "timed_out": False, "chunks": 0, "first_chunk": [], "prefix": [], "tau": [], "residual_norm": [], "latency_us": [], "tcp_track": [], "case": case.id, "init_state": init_index, "policy_ms": []}
    if gated:
        row.update(gaps=[], probe_ms=[])
    plan: deque = deque()
    if hasattr(policy, "reset"):
        policy.reset()
    for t in range(budget):
        if not plan:
            row["tcp_track"].append([t, [round(float(x), 4) for x in env.obs["robot0_eef_pos"]]])
            obs = env.observation(case.language, privileged)
            t0 = time.perf_counter()
            answer = policy.infer(obs)
            base = check_actions(answer, f"{case.id} step {t}")
            row["policy_ms"].append(round((time.perf_counter() - t0) * 1e3, 3))
            chunk = base
            probe: Dict = {}
            if gated:
                t1 = time.perf_counter()
                probe_chunk, visual = preserve.query(env, obs, answer, policy, calibrator, ep_seed, t, f"{case.id} step {t}")
                if probe_chunk.shape != base.shape:
                    raise PolicyError(f"{case.id} step {t}: the chunk on the probe view has shape {probe_chunk.shape}, the one on the original view {base.shape}; expected one shape")
                row["probe_ms"].append(round((time.perf_counter() - t1) * 1e3, 3))
                probe = {"probe_action": probe_chunk, "visual": visual}
            if calibrator is not None:
                t1 = time.perf_counter()
                r = calibrator.calibrate(np.ascontiguousarray(base), instruction=case.language, step=t, mode=mode, chunk_index=row["chunks"], episode_seed=ep_seed, **probe)
                row["latency_us"].append(round((time.perf_counter() - t1) * 1e6, 1))
                chunk = r.action
                row["residual_norm"].append(float(r.trace.get("residual_norm", 0.0)))
                row["tau"].append(float(r.trace.get("tau", 0.0)))
                if gated:
                    g = r.trace["gaps"]
                    row["gaps"].append([float(g["visual"]), float(g["semantic"]), float(g["action"])])
            if row["chunks"] == 0:
                row["first_chunk"] = [float(x) for x in chunk.reshape(-1)]
            row["chunks"] += 1
            plan.extend(chunk[:replan_steps])
        action = plan.popleft()
        if len(row["prefix"]) < PREFIX_STEPS * 7:
            row["prefix"].extend(float(x) for x in action)
        env.step(action)
        row["steps"] = t + 1
        if env.goal_holds(case.goal):
            row["outcome"] = "new" if case.is_break else "success"
            break
        if case.is_break and env.goal_holds(case.original_goal):
            row["outcome"] = "old"
            break
    else:
        row["timed_out"] = True
    row["tcp_track"].append([row["steps"], [round(float(x), 4) for x in env.obs["robot0_eef_pos"]]])
    return row


def make_plan(suite: str, tasks: Sequence[int], conditions: Sequence[str], arms: Sequence[str], seeds: Sequence[int], episodes: int, checkpoint: Optional[str], settings: Dict, modes: Sequence[str]) -> Dict:
    for c in conditions:
        for label in tasks:
            cases_mod.cases(suite, label, c)  # every condition has a case on every task, or a CaseError names it
    if episodes < 1:
        raise ValueError(f"--episodes {episodes}: expected at least 1")
    planned = [arm(a, checkpoint, modes) for a in arms]
    names = [t["name"] for t in planned]
    if len(set(names)) != len(names):
        raise ValueError(f"arms {names}: each arm needs its own name (NAME=MODE@DIR)")
    files = {}
    for t in planned:
        ck = t.get("checkpoint")
        if ck:
            if not os.path.isdir(ck):
                raise FileNotFoundError(f"arm {t['name']}: checkpoint directory {ck} does not exist")
            files[ck] = digest_dir(ck)
    return {
        "tasks": [task_label(suite, t) for t in tasks],
        "conditions": list(conditions),
        "arms": planned,
        "seeds": list(seeds),
        "episodes": episodes,
        "settings": settings,
        "scene_seeds": "wide",
        "files": files,
    }


class EpisodeRunner:
    """Runs keys of a plan: one environment per case (built on first use), the policy, the
    arms' calibration, all as the plan's ``settings["libero"]`` say. A worker process holds one
    of its own."""

    def __init__(self, out: str, plan: Dict, policy_spec: str, connect_timeout: float, infer_timeout: float, service: Optional[str]):
        from .policy import connect

        self.out, self.plan = out, plan
        self.opts = plan["settings"]["libero"]
        self.preserve = Preserve.from_settings(self.opts.get("preserve"))
        self.policy = connect(policy_spec, connect_timeout, infer_timeout)
        self.calibration = Calibration(service, gate=self.opts.get("gate"))
        self.by_arm = {a["name"]: a for a in plan["arms"]}
        self.envs: Dict[str, LiberoEnv] = {}

    def run(self, key) -> Dict:
        task, condition, arm_name, seed, episode = key
        o = self.opts
        suite, t = parse_task_label(task)
        cs = cases_mod.cases(suite, t, condition)
        case = cs[episode % len(cs)]
        if case.id not in self.envs:
            self.envs[case.id] = LiberoEnv(case, o["cameras"], o["render_size"], o["image_size"], workdir=os.path.join(self.out, "bddl"))
        a = self.by_arm[arm_name]
        budget = o.get("max_steps") or max_steps(suite)
        row = run_episode(self.envs[case.id], case, self.policy, self.calibration.for_arm(a), a["mode"], seed, episode, o["replan_steps"], budget, o.get("privileged", False), self.preserve)
        return {"task": task, "condition": condition, "arm": arm_name, "seed": seed, "episode": episode, **row}

    def close(self) -> None:
        for e in self.envs.values():
            e.close()
        self.envs.clear()


class WorkerError(RuntimeError):
    """A worker process failed with something other than the policy or a case."""


#: What a worker's error is raised as in the driver.
_ERRORS = {"PolicyError": PolicyError, "CaseError": cases_mod.CaseError}


def _worker(index: int, kwargs: Dict, todo, results) -> None:
    runner = None
    try:
        runner = EpisodeRunner(**kwargs)
        while True:
            key = todo.get()
            if key is None:
                break
            results.put(("row", runner.run(tuple(key))))
    except Exception as e:  # reported to the driver, which stops the campaign with it
        results.put(("error", type(e).__name__, str(e)))
    finally:
        if runner is not None:
            runner.close()
        results.put(("done", index))


def run_campaign(out: str, plan: Dict, policy_spec: str, service: Optional[str], progress: Callable[[str], None] = print, limit: Optional[int] = None, workers: int = 1, connect_timeout: float = 60.0, infer_timeout: float = 300.0, executor: str = "local", address: Optional[str] = None) -> Store:
    """Runs every episode of ``plan`` not yet in ``out`` (``limit``: at most that many now), in
    ``workers`` processes, each with its own environments and policy connection (``executor``
    ``local``: processes here; ``ray``: Ray tasks, on the cluster at ``address`` or a local
    instance); the driver alone appends finished episodes to the store, so a failure in one
    worker loses none."""
    if workers < 1:
        raise ValueError(f"--workers {workers}: expected at least 1")
    if executor not in ("local", "ray"):
        raise ValueError(f"--executor {executor!r}: expected local or ray")
    if executor == "ray" and service:
        raise ValueError("--executor ray calibrates in process on every worker (the checkpoints travel with the tasks); drop --service")
    store = Store(out, plan)
    plan = store.plan
    todo = [k for k in keys(plan) if k not in store.done][: limit if limit is not None else None]
    progress(f"{len(store.done)} episodes already done in {out}; running {len(todo)} in {workers} worker(s)")
    kwargs = dict(out=out, plan=plan, policy_spec=policy_spec, connect_timeout=connect_timeout, infer_timeout=infer_timeout, service=service)
    t_start = time.perf_counter()
    ran = 0

    def done(row: Dict) -> None:
        nonlocal ran
        store.append(row)
        ran += 1
        progress(f"{row['task']} {row['condition']} {row['arm']} seed {row['seed']} episode {row['episode']}: {row['outcome']} in {row['steps']} steps")

    try:
        if executor == "ray":
            _run_ray(kwargs, todo, workers, address, done, store.done)
        elif workers == 1:
            runner = EpisodeRunner(**kwargs)
            try:
                for key in todo:
                    done(runner.run(key))
            finally:
                runner.close()
        else:
            _run_parallel(kwargs, todo, workers, done)
    finally:
        wall = time.perf_counter() - t_start
        meta = {"runner": "bas_py.libero", "executor": executor, "machine": platform.processor() or platform.machine(), "workers": workers, "wall_s": round(wall, 1), "episodes_run": ran}
        with open(os.path.join(out, "meta.json"), "w") as f:
            json.dump(meta, f, indent=2)
        store.close()
    return store


def _run_parallel(kwargs: Dict, todo, workers: int, done: Callable[[Dict], None]) -> None:
    import multiprocessing as mp

    ctx = mp.get_context("spawn")  # MuJoCo's GL context and the websocket do not survive a fork
    q_todo, q_res = ctx.Queue(), ctx.Queue()
    for k in todo:
        q_todo.put(list(k))
    for _ in range(workers):
        q_todo.put(None)
    procs = [ctx.Process(target=_worker, args=(i, kwargs, q_todo, q_res), daemon=True) for i in range(workers)]
    for p in procs:
        p.start()
    error = None
    running = set(range(workers))

    def stop() -> None:  # the others stop after their current episode
        while True:
            try:
                q_todo.get_nowait()
            except queue.Empty:
                break
        for _ in range(workers):
            q_todo.put(None)

    try:
        while running:
            try:
                msg = q_res.get(timeout=1.0)
            except queue.Empty:
                # A worker that died without a word (killed, crashed in MuJoCo) stops the campaign.
                for i in [i for i in running if not procs[i].is_alive() and procs[i].exitcode not in (0, None)]:
                    running.discard(i)
                    if error is None:
                        error = ("WorkerError", f"LIBERO worker {i} exited with code {procs[i].exitcode} in the middle of its episode")
                        stop()
                continue
            if msg[0] == "row":
                done(msg[1])
            elif msg[0] == "error":
                if error is None:
                    error = msg[1:]
                    stop()
            else:
                running.discard(msg[1])
    finally:
        for p in procs:
            p.join(timeout=30)
            if p.is_alive():
                p.terminate()
    if error is not None:
        raise _ERRORS.get(error[0], WorkerError)(error[1])


# ---- Ray ---------------------------------------------------------------------------------------

#: Attempts per episode when Ray loses its worker (an error the episode raises is not retried).
RAY_ATTEMPTS = 3
#: A Ray worker process keeps its runner (environments, policy connection) for the next task.
_RAY_RUNNERS: Dict[str, "EpisodeRunner"] = {}


def _ray_episode(kwargs: Dict, key, shipped: Dict) -> Dict:
    """One episode on a Ray worker: the arms' checkpoints unpacked here by their sha256 (once
    per node), the BDDL files in this node's temp directory."""
    import tempfile

    from .. import cluster

    tag = json.dumps([kwargs["plan"], kwargs["policy_spec"]], sort_keys=True)
    runner = _RAY_RUNNERS.get(tag)
    if runner is None:
        plan = json.loads(json.dumps(kwargs["plan"]))
        for a in plan["arms"]:
            if a.get("checkpoint"):
                digest, ref = shipped[a["checkpoint"]]
                a["checkpoint"] = str(cluster.unpack(digest, cluster._ray().get(ref)))
        local = dict(kwargs, plan=plan, out=os.path.join(tempfile.gettempdir(), "bas-libero-ray"))
        runner = _RAY_RUNNERS[tag] = EpisodeRunner(**local)
    return runner.run(tuple(key))


def _run_ray(kwargs: Dict, todo, workers: int, address: Optional[str], done: Callable[[Dict], None], held) -> None:
    from pathlib import Path

    from .. import cluster

    ray = cluster._ray()
    started_here = cluster._start(ray, address, workers)
    try:
        shipped = {}
        for ck in sorted({a["checkpoint"] for a in kwargs["plan"]["arms"] if a.get("checkpoint")}):
            digest, content = cluster.pack(Path(ck))
            shipped[ck] = (digest, ray.put(content))
        fn = ray.remote(num_cpus=1, max_retries=RAY_ATTEMPTS)(_ray_episode)
        pending, in_flight = list(todo), {}
        while pending or in_flight:
            while pending and len(in_flight) < 2 * workers:  # a queue per worker, not the whole campaign
                key = pending.pop(0)
                in_flight[fn.remote(kwargs, list(key), shipped)] = key
            ready, _ = ray.wait(list(in_flight), num_returns=1)
            for ref in ready:
                key = in_flight.pop(ref)
                try:
                    row = ray.get(ref)
                except ray.exceptions.RayTaskError as e:
                    cause = getattr(e, "cause", None) or e
                    for r in in_flight:
                        ray.cancel(r, force=True)
                    raise _ERRORS.get(type(cause).__name__, WorkerError)(str(cause)) from None
                except ray.exceptions.RayError as e:  # the worker was lost RAY_ATTEMPTS times
                    for r in in_flight:
                        ray.cancel(r, force=True)
                    raise WorkerError(f"Ray lost the worker of {key} {RAY_ATTEMPTS} times: {e}") from None
                if key_of(row) not in held:  # a task Ray reran after losing its worker counts once
                    done(row)
    finally:
        if started_here:
            ray.shutdown()


__all__ = ["Calibration", "EpisodeRunner", "WorkerError", "run_episode", "make_plan", "run_campaign", "PolicyError"]
