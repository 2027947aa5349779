"""LeRobot adapter: wrap a LeRobot policy so that its action chunks are calibrated.

LeRobot policies expose ``predict_action_chunk(batch) -> [B, chunk, dim]`` and
``select_action(batch) -> [B, dim]`` (popping an internal action queue). The wrapper calibrates
each predicted chunk with the batch's task string and serves ``select_action`` from its own
queue of calibrated actions.

    policy = bas_py.lerobot.CalibratedPolicy(lerobot_policy, bas_py.Client(), n_action_steps=10)
"""

from __future__ import annotations

from collections import deque
from typing import Any, Deque, Dict, Optional

import numpy as np

from . import _InferenceHint


def _to_numpy(x: Any) -> np.ndarray:
    if hasattr(x, "detach"):  # a torch tensor
        return x.detach().cpu().numpy()
    return np.asarray(x)


def _like(values: np.ndarray, template: Any) -> Any:
    if hasattr(template, "detach"):
        import torch  # only when the policy speaks torch

        return torch.from_numpy(np.ascontiguousarray(values)).to(device=template.device, dtype=template.dtype)
    return values.astype(np.asarray(template).dtype, copy=False)


class CalibratedPolicy:
    def __init__(self, policy: Any, calibrator: Any, mode: str = "core", task_key: str = "task", n_action_steps: Optional[int] = None):
        if not hasattr(policy, "predict_action_chunk"):
            raise TypeError(f"policy must have predict_action_chunk(batch), got {type(policy).__name__}")
        self.policy = policy
        self._cal = calibrator
        self._mode = mode
        self._task_key = task_key
        self._n = n_action_steps or getattr(getattr(policy, "config", None), "n_action_steps", None)
        self._queue: Deque[Any] = deque()
        self._chunk = 0
        self._hint = _InferenceHint(calibrator)

    def _tasks(self, batch: Dict, size: int) -> list:
        if self._task_key not in batch:
            raise KeyError(f"batch has no {self._task_key!r}: the instruction is needed to calibrate")
        t = batch[self._task_key]
        tasks = [t] * size if isinstance(t, str) else list(t)
        if len(tasks) != size:
            raise ValueError(f"{len(tasks)} task strings for a batch of {size}")
        return tasks

    def predict_action_chunk(self, batch: Dict) -> Any:
        t0 = self._hint.start()
        raw = self.policy.predict_action_chunk(batch)
        self._hint.done(t0)
        chunk = _to_numpy(raw)
        if chunk.ndim != 3:
            raise ValueError(f"predict_action_chunk must return [B, chunk, dim], got shape {chunk.shape}")
        out = np.empty_like(chunk, dtype=np.float32)
        for b, task in enumerate(self._tasks(batch, chunk.shape[0])):
            out[b] = self._cal.calibrate(chunk[b].astype(np.float32), instruction=str(task), mode=self._mode, chunk_index=self._chunk).action
        self._chunk += 1
        return _like(out, raw)

    def select_action(self, batch: Dict) -> Any:
        if not self._queue:
            chunk = self.predict_action_chunk(batch)
            steps = chunk.shape[1] if self._n is None else min(self._n, chunk.shape[1])
            for t in range(steps):
                self._queue.append(chunk[:, t])
        return self._queue.popleft()

    def reset(self) -> None:
        self._queue.clear()
        self._chunk = 0
        if hasattr(self.policy, "reset"):
            self.policy.reset()
