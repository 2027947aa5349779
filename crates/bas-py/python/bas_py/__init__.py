"""bas_py: plug a frozen VLA policy into bas from Python.

- ``Client``: calibrate through a running ``bas serve`` (shared memory, microseconds).
- ``Calibrator.load(dir)``: the same API in process, no service.
- ``train(records, out, **config)``: train a checkpoint from reference-format triplet records.
- ``triplet_record(...)``, ``save_records(...)``: build records from numpy arrays.
- ``bas_py.openpi.CalibratedPolicy``, ``bas_py.lerobot.CalibratedPolicy``: drop-in adapters.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass, field
from typing import Any, Iterable, Mapping, Optional, Sequence, Union

import numpy as np

from . import _native

__all__ = ["Client", "Calibrator", "Result", "train", "triplet_record", "save_records", "MODES", "HAS_MINILM"]
__version__ = _native.__version__
#: Whether this wheel was built with the MiniLM instruction encoder (`maturin build --features
#: minilm`); without it a `minilm` checkpoint or `train(encoder="minilm")` is refused by name.
HAS_MINILM: bool = _native.HAS_MINILM

MODES = ("frozen", "core", "random", "random_per_row", "pres", "full")


@dataclass
class Result:
    """A calibrated chunk: ``action`` (float32, the base's shape) and its ``trace``."""

    action: np.ndarray
    trace: dict = field(default_factory=dict)


def _f32(x: Any, what: str, ndims: Sequence[int] = (1, 2)) -> np.ndarray:
    if not isinstance(x, np.ndarray):
        raise TypeError(f"{what} must be a numpy.ndarray of float32, got {type(x).__name__}")
    if x.dtype != np.float32:
        raise TypeError(f"{what} must have dtype float32, got {x.dtype} (use .astype(np.float32))")
    if x.ndim not in ndims:
        raise ValueError(f"{what} must have {' or '.join(map(str, ndims))} dimensions, got shape {x.shape}")
    return np.ascontiguousarray(x)


def _mode(mode: str) -> str:
    if mode not in MODES:
        raise ValueError(f"unknown mode {mode!r}, expected one of {', '.join(MODES)}")
    return mode


def _visual(visual: Optional[Mapping[str, np.ndarray]]):
    if visual is None:
        return None
    keys = ("mid", "late", "probe_mid", "probe_late")
    if not isinstance(visual, Mapping) or any(k not in visual for k in keys):
        raise ValueError(f"visual must be a dict with keys {', '.join(keys)} (the carrier's features of both views)")
    return [_f32(np.asarray(visual[k]).reshape(-1) if isinstance(visual[k], np.ndarray) else visual[k], f"visual[{k!r}]", (1,)) for k in keys]


def _image(image: Any, mask: Any, ids: Any):
    if not isinstance(image, np.ndarray) or image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
        got = f"{image.dtype} {image.shape}" if isinstance(image, np.ndarray) else type(image).__name__
        raise TypeError(f"image must be a uint8 numpy array of shape (H, W, 3), got {got}")
    h, w = image.shape[:2]
    m = idimg = None
    if mask is not None:
        if not isinstance(mask, np.ndarray) or mask.shape[:2] != (h, w):
            raise ValueError(f"mask must be a numpy array of shape ({h}, {w})")
        if ids is None:
            if mask.dtype != np.uint8:
                raise TypeError(f"a mask without ids must be uint8 (non-zero = keep), got {mask.dtype}")
            m = np.ascontiguousarray(mask)
        else:
            idimg = np.ascontiguousarray(mask.astype(np.uint32, copy=False))
    elif ids is not None:
        raise ValueError("ids need an object-id image passed as mask")
    keep = None if ids is None else [int(i) for i in ids]
    return np.ascontiguousarray(image), w, h, m, idimg, keep


class _Calibrates:
    _native: Any

    def calibrate(
        self,
        base: np.ndarray,
        instruction: Optional[str] = None,
        features: Optional[np.ndarray] = None,
        step: int = 0,
        mode: str = "core",
        probe_action: Optional[np.ndarray] = None,
        visual: Optional[Mapping[str, np.ndarray]] = None,
        chunk_index: int = 0,
        episode_seed: int = 0,
    ) -> Result:
        """Calibrate one action chunk ``base`` ([H, D] or [D], float32).

        ``episode_seed`` (0..2**64) identifies the episode: the ``random`` control draws new
        residual directions per episode from it.

        Give the instruction as text or as the carrier's own ``features`` (float32, the
        checkpoint encoder's). ``pres``/``full`` also need ``probe_action`` (the carrier's action
        on the probe view) and ``visual`` = {"mid", "late", "probe_mid", "probe_late"}.
        """
        b = _f32(base, "base")
        if instruction is not None and not isinstance(instruction, str):
            raise TypeError(f"instruction must be a str, got {type(instruction).__name__}")
        z = None if features is None else _f32(features, "features", (1,))
        p = None
        if probe_action is not None:
            p = _f32(probe_action, "probe_action")
            if p.shape != b.shape:
                raise ValueError(f"probe_action must have the base's shape {b.shape}, got {p.shape}")
        if isinstance(episode_seed, bool) or not isinstance(episode_seed, int) or not 0 <= episode_seed < 2**64:
            raise ValueError(f"episode_seed must be an int in [0, 2**64), got {episode_seed!r}")
        out = np.empty(b.shape, np.float32)
        trace = self._native.calibrate(out, b, instruction, z, int(step), int(chunk_index), _mode(mode), p, _visual(visual), episode_seed)
        return Result(out, trace)

    def probe(self, image: np.ndarray, mask: Optional[np.ndarray] = None, ids: Optional[Iterable[int]] = None, reference: bool = False) -> np.ndarray:
        """The probe view of an RGB uint8 image (H, W, 3): pixels where ``mask`` is non-zero (or,
        with ``ids``, whose object id is listed) are kept exactly; the rest is canonicalised
        (``reference=True``: the reference's 20% colour x0.72 attenuation)."""
        img, w, h, m, idimg, keep = _image(image, mask, ids)
        raw = self._native.probe(img, w, h, m, idimg, keep, bool(reference))
        return np.frombuffer(raw, dtype=np.uint8).reshape(h, w, 3)


class Client(_Calibrates):
    """Client of a running ``bas serve``. Raises ConnectionError when no server answers within
    ``timeout`` seconds. The GIL is released while waiting."""

    def __init__(self, service: str = "bas/calibrate", timeout: float = 2.0):
        self._native = _native.Client(service, float(timeout))

    def prepare(self, within: float) -> None:
        """Hint that the next ``calibrate`` comes in about ``within`` seconds: call it when the
        carrier's inference starts (the openpi and LeRobot adapters do). A ``bas serve --wait
        cadence`` server then wakes shortly before the chunk instead of when it arrives."""
        if isinstance(within, bool) or not isinstance(within, (int, float)):
            raise TypeError(f"within must be a number of seconds, got {type(within).__name__}")
        self._native.prepare(float(within))

    def info(self) -> dict:
        """Server metadata: checkpoint, dims, layout, encoder, action space, modes, latency."""
        return json.loads(self._native.info())


class _InferenceHint:
    """Times the carrier's inference and, as each starts, tells a ``Client`` when the chunk will
    come (``Client.prepare``, from a running mean of the past ones). In-process calibrators have
    nothing to wake, so they get no hint."""

    def __init__(self, calibrator: Any):
        self._prepare = getattr(calibrator, "prepare", None)
        self._mean: Optional[float] = None

    def start(self) -> float:
        if self._prepare is not None and self._mean is not None:
            self._prepare(self._mean)
        return time.perf_counter()

    def done(self, started: float) -> None:
        d = time.perf_counter() - started
        self._mean = d if self._mean is None else self._mean + 0.2 * (d - self._mean)


class Calibrator(_Calibrates):
    """The calibrator in process (no service), from a ``bas train`` checkpoint directory."""

    def __init__(self, native: Any):
        self._native = native

    @classmethod
    def load(cls, path: Union[str, os.PathLike], minilm_dir: Optional[str] = None, residual_scale: float = 1.0, gate: Optional[Mapping[str, Any]] = None) -> "Calibrator":
        return cls(_native.Calibrator.load(os.fspath(path), minilm_dir, float(residual_scale), None if gate is None else json.dumps(dict(gate))))

    def metadata(self) -> dict:
        """The checkpoint's calibrator.json."""
        return json.loads(self._native.metadata())


def train(records: Union[str, os.PathLike, Sequence[Mapping[str, Any]]], out: Union[str, os.PathLike], **config: Any) -> dict:
    """Train a checkpoint into ``out`` from reference-format records (a path or a list of dicts).

    ``config`` takes ``bas train``'s options: preset, encoder, layout, seed, action_dim, lr,
    epochs, batch_size, hidden_dim, delta_scale, margin, squared_error_reduction, lambda_*,
    hash_dim, minilm_dir, action_space, action_normalization, carrier. Returns the summary.
    """
    if isinstance(records, (str, os.PathLike)):
        with open(records, "rb") as f:
            data = f.read()
    else:
        data = json.dumps([_jsonable(r) for r in records]).encode()
    return json.loads(_native.train(data, os.fspath(out), json.dumps(config)))


def _jsonable(r: Mapping[str, Any]) -> dict:
    return {k: (v.astype(np.float64).reshape(-1).tolist() if isinstance(v, np.ndarray) else v) for k, v in r.items()}


def triplet_record(
    *,
    case_id: str,
    family: str,
    split: str,
    clean_instruction: str,
    control_instruction: str,
    break_instruction: str,
    clean_base_action: np.ndarray,
    control_base_action: np.ndarray,
    break_base_action: np.ndarray,
    expert_action: np.ndarray,
    break_expert_action: Optional[np.ndarray] = None,
    record_id: Optional[str] = None,
    source_state_id: Optional[str] = None,
    action_space: Optional[str] = None,
    action_normalization: Optional[str] = None,
) -> dict:
    """One reference-format triplet record from numpy arrays (flattened to lists)."""
    if split not in ("train", "val", "test"):
        raise ValueError(f"split must be train, val or test, got {split!r}")
    arrays = {
        "clean_base_action": clean_base_action,
        "control_base_action": control_base_action,
        "break_base_action": break_base_action,
        "expert_action": expert_action,
    }
    if break_expert_action is not None:
        arrays["break_expert_action"] = break_expert_action
    n = None
    out: dict = {}
    for k, v in arrays.items():
        a = np.asarray(v, dtype=np.float64).reshape(-1)
        if not np.isfinite(a).all():
            raise ValueError(f"{k} contains NaN or Inf")
        if n is not None and a.size != n:
            raise ValueError(f"{k} has {a.size} values, expected {n} like clean_base_action")
        n = a.size
        out[k] = a.tolist()
    rec = {"case_id": case_id, "family": family, "split": split, "clean_instruction": clean_instruction, "control_instruction": control_instruction, "break_instruction": break_instruction, **out}
    for k, v in (("record_id", record_id), ("source_state_id", source_state_id), ("action_space", action_space), ("action_normalization", action_normalization)):
        if v is not None:
            rec[k] = v
    return rec


def save_records(records: Sequence[Mapping[str, Any]], path: Union[str, os.PathLike]) -> None:
    """Write records as the reference's JSON list."""
    with open(path, "w") as f:
        json.dump([_jsonable(r) for r in records], f, indent=1)
