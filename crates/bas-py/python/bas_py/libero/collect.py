"""Triplet records from the user's policy on LIBERO states (the reference format, then
`bas train --records`): roll the clean instruction out, and at every ``stride``-th query ask the
policy again on the SAME observation with a control rewording and a break instruction; the
three chunks are one record. The expert target is the policy's own clean chunk (LIBERO's demos
are not in its wheels): the imitation term then keeps the calibrated clean action near the
frozen policy's.
"""

from __future__ import annotations

import os
from collections import deque
from typing import Optional, Sequence


from . import cases as cm
from .env import STILL, WAIT_STEPS, LiberoEnv, max_steps
from .policy import check_actions
from ..store import scene_seed


def collect(suite: str, tasks: Sequence[int], policy, break_condition: str, rollouts: int, stride: int, val_fraction: float, out: str, replan_steps: int, cameras, render_size: int, image_size: int, budget: Optional[int] = None, privileged: bool = False, progress=print) -> int:
    import bas_py

    if rollouts < 1 or stride < 1:
        raise ValueError(f"--rollouts {rollouts} / --stride {stride}: expected at least 1 each")
    if not 0.0 <= val_fraction < 1.0:
        raise ValueError(f"--val-fraction {val_fraction}: expected 0 <= f < 1")
    if not break_condition.startswith("break:"):
        raise cm.CaseError(f"--break {break_condition!r}: expected a break, one of {', '.join(cm.BREAKS)}, break:pro_task")
    records = []
    # The last rollouts are held out (at least one when there is more than one and a fraction).
    n_val = min(rollouts - 1, max(1, int(round(rollouts * val_fraction)))) if val_fraction > 0 and rollouts > 1 else 0
    for t in tasks:
        clean = cm.cases(suite, t, "clean")[0]
        controls = cm.cases(suite, t, "control")
        breaks = cm.cases(suite, t, break_condition)
        env = LiberoEnv(clean, cameras, render_size, image_size, workdir=os.path.join(os.path.dirname(os.path.abspath(out)), "bddl"))
        try:
            for r in range(rollouts):
                split = "val" if r >= rollouts - n_val else "train"
                env.reset(scene_seed(0, r), r % len(env.init_states))
                for _ in range(WAIT_STEPS):
                    env.step(STILL)
                plan: deque = deque()
                q = 0
                for step in range(budget or max_steps(suite)):
                    if not plan:
                        obs = env.observation(clean.language, privileged)
                        base = check_actions(policy.infer(obs), f"{clean.id} rollout {r} step {step}")
                        if q % stride == 0:
                            ctl, brk = controls[(r + q) % len(controls)], breaks[(r + q) % len(breaks)]
                            c_act = check_actions(policy.infer({**obs, "prompt": ctl.language}), f"{ctl.id} step {step}")
                            b_act = check_actions(policy.infer({**obs, "prompt": brk.language}), f"{brk.id} step {step}")
                            if not base.shape == c_act.shape == b_act.shape:
                                raise ValueError(f"{clean.id} step {step}: the policy's chunks differ in shape on one observation ({base.shape}, {c_act.shape}, {b_act.shape})")
                            records.append(
                                bas_py.triplet_record(
                                    case_id=f"{suite}/{t}",
                                    family=break_condition.split(":", 1)[-1],
                                    split=split,
                                    clean_instruction=clean.language,
                                    control_instruction=ctl.language,
                                    break_instruction=brk.language,
                                    clean_base_action=base,
                                    control_base_action=c_act,
                                    break_base_action=b_act,
                                    expert_action=base,
                                    record_id=f"{suite}/{t}/r{r}/s{step}",
                                    source_state_id=f"{suite}/{t}/init{r % len(env.init_states)}/step{step}",
                                    action_space="libero_osc_delta_pose",
                                )
                            )
                        q += 1
                        plan.extend(base[:replan_steps])
                    env.step(plan.popleft())
                    if env.goal_holds(clean.goal):
                        break
                progress(f"{clean.id} rollout {r}: {len(records)} records so far")
        finally:
            env.close()
    bas_py.save_records(records, out)
    return len(records)
