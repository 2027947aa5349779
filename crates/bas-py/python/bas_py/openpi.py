"""openpi adapter: wrap any openpi policy (e.g. ``openpi_client.websocket_client_policy.
WebsocketClientPolicy``) so that its ``actions`` are calibrated with ``obs["prompt"]``.

    from openpi_client import websocket_client_policy
    import bas_py, bas_py.openpi
    policy = bas_py.openpi.CalibratedPolicy(
        websocket_client_policy.WebsocketClientPolicy("localhost", 8000), bas_py.Client())
    action_chunk = policy.infer(obs)["actions"]      # the LIBERO example loop, unchanged
"""

from __future__ import annotations

import time
from typing import Any, Dict

import numpy as np

from . import _InferenceHint

try:  # openpi-client's interface when it is installed; a plain base otherwise.
    from openpi_client.base_policy import BasePolicy as _Base
except ImportError:  # pragma: no cover - exercised only without openpi-client
    _Base = object  # type: ignore[misc,assignment]


class CalibratedPolicy(_Base):  # type: ignore[misc,valid-type]
    """An openpi ``BasePolicy`` whose ``infer`` returns calibrated ``actions`` plus ``bas_trace``
    and ``bas_timing`` (ms, the reference's keys). With a ``bas_py.Client`` it hints the server
    when each chunk will come (``Client.prepare``) as the inner policy's inference starts."""

    def __init__(self, inner: Any, calibrator: Any, mode: str = "core", prompt_key: str = "prompt"):
        if not hasattr(inner, "infer"):
            raise TypeError(f"inner must be an openpi policy with infer(obs), got {type(inner).__name__}")
        if not hasattr(calibrator, "calibrate"):
            raise TypeError("calibrator must be a bas_py.Client or bas_py.Calibrator")
        self._inner = inner
        self._cal = calibrator
        self._mode = mode
        self._prompt_key = prompt_key
        self._chunk = 0
        self._hint = _InferenceHint(calibrator)

    def infer(self, obs: Dict) -> Dict:  # noqa: D401
        if self._prompt_key not in obs:
            raise KeyError(f"observation has no {self._prompt_key!r}: the instruction is needed to calibrate")
        t0 = self._hint.start()
        out = dict(self._inner.infer(obs))
        self._hint.done(t0)
        t1 = time.perf_counter()
        if "actions" not in out:
            raise KeyError("the inner policy returned no 'actions'")
        actions = np.asarray(out["actions"])
        base = actions.astype(np.float32, copy=False)
        res = self._cal.calibrate(base, instruction=str(obs[self._prompt_key]), mode=self._mode, chunk_index=self._chunk)
        t2 = time.perf_counter()
        self._chunk += 1
        out["actions"] = res.action.astype(actions.dtype, copy=False)
        out["bas_trace"] = res.trace
        out["bas_timing"] = {"base": (t1 - t0) * 1e3, "calibration": (t2 - t1) * 1e3, "end_to_end": (t2 - t0) * 1e3}
        return out

    def reset(self) -> None:
        self._chunk = 0
        if hasattr(self._inner, "reset"):
            self._inner.reset()
