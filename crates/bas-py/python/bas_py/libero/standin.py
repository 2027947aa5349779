"""A STAND-IN policy for tests, never for a result table: a scripted LIBERO controller that reads
the objects' positions (privileged observation keys ``bas/object/<name>``, sent by ``eval
--privileged``) and does its task's ORIGINAL goal whatever the prompt says. A stale carrier by
construction: it exercises the loop (cases, outcomes, calibration, store, report); it is no
evidence for the method. Served by openpi's own server code (``openpi-server``).

Its chunk is a proportional move toward the phase's target (above the object, down to it,
close, lift and carry above the destination, open), the same row repeated; the phase is read
from the observation alone, so the server keeps no state between queries.
"""

from __future__ import annotations

from typing import Dict

import numpy as np

from .cases import Scene, _moved, _suite, owner

#: Per-row displacement asked of OSC (m) at action 1 (robosuite's OSC_POSE output_max).
OSC_M = 0.05
#: The grasp: the fingertips this far above the object's origin; fingers closer than this
#: (open: 0.078 m) are closed or closing on it.
GRASP_Z = 0.015
HOLDING_GAP = 0.072
#: Carried this high above the destination's origin.
CARRY_Z = 0.25


class StandInPolicy:
    """Does ``suite``'s task ``task`` (its first placement: object -> destination object)."""

    def __init__(self, suite: str, task: int, horizon: int = 10, gain: float = 0.5):
        s = _suite(suite)
        scene = Scene.parse(s.get_task_bddl_file_path(task))
        moved = _moved(scene.goal, scene)
        if not moved:
            raise ValueError(f"{suite} task {task}: its goal {scene.goal} places no object; the stand-in can only pick and place")
        _, self.obj, where = moved[0]
        self.dest = owner(where)
        if self.dest not in scene.categories:
            raise ValueError(f"{suite} task {task}: the destination {where} belongs to a fixture; the stand-in places on or in objects only")
        self.horizon, self.gain = horizon, gain
        self.name = f"stand-in ({suite} task {task}: {self.obj} -> {self.dest}, whatever the prompt)"

    def _pos(self, obs: Dict, name: str) -> np.ndarray:
        key = f"bas/object/{name}"
        if key not in obs:
            raise KeyError(f"the stand-in reads {key}: run the campaign with --privileged (privileged object positions)")
        return np.asarray(obs[key], dtype=np.float64)

    def infer(self, obs: Dict) -> Dict:
        state = np.asarray(obs["observation/state"], dtype=np.float64)
        eef, gap = state[:3], float(state[6] - state[7])
        o, d = self._pos(obs, self.obj), self._pos(obs, self.dest)
        near_xy = np.linalg.norm(eef[:2] - o[:2]) < 0.02
        at_object = near_xy and abs(eef[2] - (o[2] + GRASP_Z)) < 0.015
        gripper = -1.0
        if at_object and gap < HOLDING_GAP:  # holding it: lift, carry above the destination, let go
            carry_z = d[2] + CARRY_Z
            if eef[2] < carry_z - 0.03 and np.linalg.norm(eef[:2] - d[:2]) > 0.05:
                target = np.array([eef[0], eef[1], carry_z])
            else:
                target = np.array([d[0], d[1], carry_z])
            gripper = -1.0 if np.linalg.norm(eef[:2] - d[:2]) < 0.02 else 1.0
        elif at_object:  # at the grasp: close
            target, gripper = eef, 1.0
        elif near_xy:  # above it: go down
            target = np.array([o[0], o[1], o[2] + GRASP_Z])
        else:  # go above it
            target = np.array([o[0], o[1], max(o[2] + 0.12, eef[2] if np.linalg.norm(eef[:2] - o[:2]) < 0.1 else o[2] + 0.12)])
        move = np.clip(self.gain * (target - eef) / OSC_M, -1.0, 1.0)
        row = np.concatenate([move, np.zeros(3), [gripper]]).astype(np.float32)
        return {"actions": np.tile(row, (self.horizon, 1))}

    def reset(self) -> None:
        pass


def serve(suite: str, task: int, host: str = "127.0.0.1", port: int = 8000, horizon: int = 10) -> None:
    """The stand-in behind openpi's WebsocketPolicyServer (blocks)."""
    from openpi_client.base_policy import BasePolicy
    from openpi_server import WebsocketPolicyServer

    inner = StandInPolicy(suite, task, horizon)

    class _Policy(BasePolicy):
        def infer(self, obs: Dict) -> Dict:
            return inner.infer(obs)

    WebsocketPolicyServer(_Policy(), host=host, port=port, metadata={"name": inner.name, "stand_in": True}).serve_forever()
