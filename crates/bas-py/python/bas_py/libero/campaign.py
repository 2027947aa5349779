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
from .store import Store, arm, digest_dir, keys, scene_seed

#: Executed rows kept per episode for the prefix diagnostic (`bas_eval::rollout::PREFIX_STEPS`).
PREFIX_STEPS = 16


def task_label(suite: str, task: int) -> str:
    return f"{suite}/{task}"


def parse_task_label(label: str):
    suite, _, t = label.rpartition("/")
    return suite, int(t)


class Calibration:
    """The arms' calibration: through a running `bas serve` (``service``) or in process (one
    ``bas_py.Calibrator`` per checkpoint)."""

    def __init__(self, service: Optional[str] = None, timeout: float = 2.0):
        self.service, self.timeout = service, timeout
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
            self._by_ckpt[ck] = bas_py.Calibrator.load(ck)
        return self._by_ckpt[ck]


def run_episode(env: LiberoEnv, case: cases_mod.Case, policy, calibrator, mode: str, seed: int, episode: int, replan_steps: int, budget: int, privileged: bool = False) -> Dict:
    """One episode; the row `bas report` reads (`bas_eval::rollout::EpisodeResult` fields)."""
    ep_seed = scene_seed(seed, episode)
    init_index = episode % len(env.init_states)
    env.reset(ep_seed, init_index)
    for _ in range(WAIT_STEPS):
        env.step(STILL)
    if case.is_break and env.goal_holds(case.goal):
        raise cases_mod.CaseError(f"{case.id}: its goal already holds at init state {init_index}; the case cannot tell New from a still arm")
    row = {"outcome": "other_or_timeout", "episode_seed": ep_seed, "steps": 0, "timed_out": False, "chunks": 0, "first_chunk": [], "prefix": [], "tau": [], "residual_norm": [], "latency_us": [], "tcp_track": [], "case": case.id, "init_state": init_index, "policy_ms": []}
    plan: deque = deque()
    if hasattr(policy, "reset"):
        policy.reset()
    for t in range(budget):
        if not plan:
            row["tcp_track"].append([t, [round(float(x), 4) for x in env.obs["robot0_eef_pos"]]])
            obs = env.observation(case.language, privileged)
            t0 = time.perf_counter()
            base = check_actions(policy.infer(obs), f"{case.id} step {t}")
            row["policy_ms"].append(round((time.perf_counter() - t0) * 1e3, 3))
            chunk = base
            if calibrator is not None:
                t1 = time.perf_counter()
                r = calibrator.calibrate(np.ascontiguousarray(base), instruction=case.language, step=t, mode=mode, chunk_index=row["chunks"], episode_seed=ep_seed)
                row["latency_us"].append(round((time.perf_counter() - t1) * 1e6, 1))
                chunk = r.action
                row["residual_norm"].append(float(r.trace.get("residual_norm", 0.0)))
                row["tau"].append(float(r.trace.get("tau", 0.0)))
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
    treatments = [arm(a, checkpoint, modes) for a in arms]
    names = [t["name"] for t in treatments]
    if len(set(names)) != len(names):
        raise ValueError(f"arms {names}: each arm needs its own name (NAME=MODE@DIR)")
    files = {}
    for t in treatments:
        ck = t.get("checkpoint")
        if ck:
            if not os.path.isdir(ck):
                raise FileNotFoundError(f"arm {t['name']}: checkpoint directory {ck} does not exist")
            files[ck] = digest_dir(ck)
    return {
        "tasks": [task_label(suite, t) for t in tasks],
        "conditions": list(conditions),
        "arms": treatments,
        "seeds": list(seeds),
        "episodes": episodes,
        "settings": settings,
        "scene_seeds": "wide",
        "files": files,
    }


class EpisodeRunner:
    """Runs keys of a plan: one environment per case (built on first use), the policy, the
    arms' calibration. A worker process holds one of its own."""

    def __init__(self, out: str, plan: Dict, policy_spec: str, connect_timeout: float, infer_timeout: float, service: Optional[str], replan_steps: int, cameras: Sequence[str], render_size: int, image_size: int, budget: Optional[int], privileged: bool):
        from .policy import connect

        self.out, self.plan = out, plan
        self.policy = connect(policy_spec, connect_timeout, infer_timeout)
        self.calibration = Calibration(service)
        self.by_arm = {a["name"]: a for a in plan["arms"]}
        self.envs: Dict[str, LiberoEnv] = {}
        self.opts = (replan_steps, cameras, render_size, image_size, budget, privileged)

    def run(self, key) -> Dict:
        task, condition, arm_name, seed, episode = key
        replan_steps, cameras, render_size, image_size, budget, privileged = self.opts
        suite, t = parse_task_label(task)
        cs = cases_mod.cases(suite, t, condition)
        case = cs[episode % len(cs)]
        if case.id not in self.envs:
            self.envs[case.id] = LiberoEnv(case, cameras, render_size, image_size, workdir=os.path.join(self.out, "bddl"))
        a = self.by_arm[arm_name]
        row = run_episode(self.envs[case.id], case, self.policy, self.calibration.for_arm(a), a["mode"], seed, episode, replan_steps, budget or max_steps(suite), privileged)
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


def run_campaign(out: str, plan: Dict, policy_spec: str, service: Optional[str], replan_steps: int, cameras: Sequence[str], render_size: int, image_size: int, budget: Optional[int] = None, privileged: bool = False, progress: Callable[[str], None] = print, limit: Optional[int] = None, workers: int = 1, connect_timeout: float = 60.0, infer_timeout: float = 300.0) -> Store:
    """Runs every episode of ``plan`` not yet in ``out`` (``limit``: at most that many now), in
    ``workers`` processes, each with its own environments and policy connection; the driver
    alone appends finished episodes to the store, so a failure in one worker loses none."""
    if workers < 1:
        raise ValueError(f"--workers {workers}: expected at least 1")
    store = Store(out, plan)
    plan = store.plan
    todo = [k for k in keys(plan) if k not in store.done][: limit if limit is not None else None]
    progress(f"{len(store.done)} episodes already done in {out}; running {len(todo)} in {workers} worker(s)")
    kwargs = dict(out=out, plan=plan, policy_spec=policy_spec, connect_timeout=connect_timeout, infer_timeout=infer_timeout, service=service, replan_steps=replan_steps, cameras=list(cameras), render_size=render_size, image_size=image_size, budget=budget, privileged=privileged)
    t_start = time.perf_counter()
    ran = 0

    def done(row: Dict) -> None:
        nonlocal ran
        store.append(row)
        ran += 1
        progress(f"{row['task']} {row['condition']} {row['arm']} seed {row['seed']} episode {row['episode']}: {row['outcome']} in {row['steps']} steps")

    try:
        if workers == 1:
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
        meta = {"runner": "bas_py.libero", "machine": platform.processor() or platform.machine(), "workers": workers, "wall_s": round(wall, 1), "episodes_run": ran}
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


__all__ = ["Calibration", "EpisodeRunner", "WorkerError", "run_episode", "make_plan", "run_campaign", "PolicyError"]
