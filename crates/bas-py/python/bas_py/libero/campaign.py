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
import time
from collections import deque
from typing import Callable, Dict, List, Optional, Sequence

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
    policy.reset() if hasattr(policy, "reset") else None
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


def run_campaign(out: str, plan: Dict, policy, calibration: Calibration, replan_steps: int, cameras: Sequence[str], render_size: int, image_size: int, budget: Optional[int] = None, privileged: bool = False, progress: Callable[[str], None] = print, limit: Optional[int] = None) -> Store:
    """Runs every episode of ``plan`` not yet in ``out`` (``limit``: at most that many now)."""
    store = Store(out, plan)
    plan = store.plan
    envs: Dict[str, LiberoEnv] = {}
    by_arm = {a["name"]: a for a in plan["arms"]}
    todo = [k for k in keys(plan) if k not in store.done]
    progress(f"{len(store.done)} of {len(store.done) + len(todo)} episodes already done in {out}")
    t_start = time.perf_counter()
    ran = 0
    try:
        for task, condition, arm_name, seed, episode in todo:
            if limit is not None and ran >= limit:
                break
            suite, t = parse_task_label(task)
            cs = cases_mod.cases(suite, t, condition)
            case = cs[episode % len(cs)]
            if case.id not in envs:
                envs[case.id] = LiberoEnv(case, cameras, render_size, image_size, workdir=os.path.join(out, "bddl"))
            a = by_arm[arm_name]
            cal = calibration.for_arm(a)
            row = run_episode(envs[case.id], case, policy, cal, a["mode"], seed, episode, replan_steps, budget or max_steps(suite), privileged)
            store.append({"task": task, "condition": condition, "arm": arm_name, "seed": seed, "episode": episode, **row})
            ran += 1
            progress(f"{task} {condition} {arm_name} seed {seed} episode {episode}: {row['outcome']} in {row['steps']} steps")
    finally:
        for e in envs.values():
            e.close()
        wall = time.perf_counter() - t_start
        meta = {"runner": "bas_py.libero", "machine": platform.processor() or platform.machine(), "wall_s": round(wall, 1), "episodes_run": ran}
        with open(os.path.join(out, "meta.json"), "w") as f:
            json.dump(meta, f, indent=2)
        store.close()
    return store


__all__ = ["Calibration", "run_episode", "make_plan", "run_campaign", "PolicyError"]
