"""The preserving modes on LIBERO (``pres``, ``full``): the probe view of the third-person image,
the policy's action on it (a second query on the same state) and the visual features the gate
reads (Eq. 6-7; the fusion itself, Eq. 8-9, is bas's).

- **Mask**: which pixels the probe view keeps exactly. The ground truth comes from MuJoCo's
  segmentation render of the same camera (geom ids -> LIBERO's object instances): the robot
  arm and gripper and the objects the case's BDDL lists in ``:obj_of_interest`` (the target and
  the receptacle), the reference's grounded queries "robot arm", "gripper", "target object",
  "receptacle". ``iou:X``, ``missed-target`` and ``random`` degrade it as `bas eval --mask` does
  (the mask-corruption study); ``none`` canonicalises the whole frame.
- **Probe view**: bas's own (``probe`` of the calibrator or the ``bas serve`` client), applied to
  the third-person view only; the wrist view is sent unchanged, as in the reference.
- **Visual features**: the gate compares the original and probe views' mid and late features.
  ``policy`` (the paper's definition: the policy's own frozen backbone) reads them from the
  policy's answers, as ``bas/visual_mid`` and ``bas/visual_late`` beside ``actions``; an answer
  without them is refused by name. ``pixels`` is bas's fallback for a policy that returns only
  actions (an unchanged openpi server): image statistics of the two third-person images, not
  the policy's features: mid = the RGB image average-pooled to 8 x 8 (appearance: colour,
  light), late = the luminance gradient magnitude pooled to 8 x 8 after dividing by the mean
  luminance (layout and edges, less moved by a global change of light). Its kappas are the
  gate's defaults until they are fitted to these features (the rows record every gap).
"""

from __future__ import annotations

from typing import Dict, Optional, Sequence, Tuple

import numpy as np

from .policy import PolicyError

VISUAL_FEATURES = ("policy", "pixels")
PROBE_VIEWS = ("canonical", "reference")
#: The answer keys a policy that exposes its features uses (flat float arrays).
MID_KEY, LATE_KEY = "bas/visual_mid", "bas/visual_late"
#: MuJoCo's mjOBJ_GEOM: the object type of a geom in the segmentation render's first channel.
MJ_OBJ_GEOM = 5
#: Instances of the robot in LIBERO's scenes (arm and gripper; the mount is not the arm).
ROBOT_MARKER = "Panda"
POOL = 8


def parse_mask(spec: str) -> str:
    """``ground-truth``, ``iou:X`` (0 < X <= 1), ``missed-target``, ``random`` or ``none``."""
    if spec in ("ground-truth", "missed-target", "random", "none"):
        return spec
    if spec.startswith("iou:"):
        try:
            x = float(spec[4:])
        except ValueError:
            x = float("nan")
        if 0.0 < x <= 1.0:
            return spec
    raise ValueError(f"mask {spec!r}: expected ground-truth, iou:X with 0 < X <= 1, missed-target, random or none")


def keep_mask(spec: str, instances: np.ndarray, task: Sequence[int], target: Optional[int], rng: np.random.Generator) -> Optional[np.ndarray]:
    """The uint8 keep-mask (1 = task pixel) of an instance-index image, or None (no mask).
    ``task``: the task's instance indices; ``target``: the target's (skipped by missed-target)."""
    if spec == "none":
        return None
    truth = np.isin(instances, list(task))
    if spec == "missed-target" and target is not None:
        truth &= instances != target
    elif spec.startswith("iou:"):
        # A subset S of the truth T has IoU |S| / |T|: keep each of its pixels with probability X.
        truth &= rng.random(instances.shape) < float(spec[4:])
    elif spec == "random":
        n = int(truth.sum())
        flat = np.zeros(instances.size, dtype=bool)
        flat[rng.choice(instances.size, size=n, replace=False)] = True
        truth = flat.reshape(instances.shape)
    return truth.astype(np.uint8)


def pixel_features(image: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """The ``pixels`` features of a uint8 (H, W, 3) image: (mid, late), float32 (module doc)."""
    img = image.astype(np.float32) / 255.0
    h, w = img.shape[:2]
    ph, pw = h // POOL, w // POOL
    if ph < 1 or pw < 1:
        raise ValueError(f"image {h} x {w}: the pixel features pool it to {POOL} x {POOL}, so it needs at least that many pixels")
    crop = img[: ph * POOL, : pw * POOL]
    mid = crop.reshape(POOL, ph, POOL, pw, 3).mean(axis=(1, 3)).reshape(-1)
    lum = crop @ np.array([0.299, 0.587, 0.114], dtype=np.float32)
    lum = lum / max(float(lum.mean()), 1e-3)
    gy, gx = np.gradient(lum)
    late = np.hypot(gx, gy).reshape(POOL, ph, POOL, pw).mean(axis=(1, 3)).reshape(-1)
    return mid.astype(np.float32), late.astype(np.float32)


def policy_features(answer: Dict, where: str) -> Tuple[np.ndarray, np.ndarray]:
    """The policy's own features in its answer, or a PolicyError saying what it lacks."""
    out = []
    for k in (MID_KEY, LATE_KEY):
        if k not in answer:
            raise PolicyError(
                f"{where}: the policy's answer has no {k!r} (got {sorted(answer)}); --visual-features policy needs the policy's "
                f"mid and late visual features as {MID_KEY!r} and {LATE_KEY!r} beside 'actions', or use --visual-features pixels"
            )
        v = np.asarray(answer[k])
        if not np.issubdtype(v.dtype, np.number) or v.size == 0 or not np.all(np.isfinite(v)):
            raise PolicyError(f"{where}: {k!r} must be a non-empty array of finite numbers, got dtype {v.dtype} shape {v.shape}")
        out.append(v.astype(np.float32).reshape(-1))
    return out[0], out[1]


class Preserve:
    """How a pres/full arm gets its probe action and features (recorded in the plan's settings)."""

    def __init__(self, mask: str = "ground-truth", visual_features: str = "pixels", probe_view: str = "canonical"):
        self.mask = parse_mask(mask)
        if visual_features not in VISUAL_FEATURES:
            raise ValueError(f"visual features {visual_features!r}: expected one of {', '.join(VISUAL_FEATURES)}")
        if probe_view not in PROBE_VIEWS:
            raise ValueError(f"probe view {probe_view!r}: expected canonical or reference (the paper's background attenuation)")
        self.visual_features, self.probe_view = visual_features, probe_view

    @classmethod
    def from_settings(cls, s: Optional[Dict]) -> "Preserve":
        return cls(**(s or {}))

    def settings(self) -> Dict:
        return {"mask": self.mask, "visual_features": self.visual_features, "probe_view": self.probe_view}

    def query(self, env, obs: Dict, answer: Dict, policy, calibrator, ep_seed: int, step: int, where: str):
        """The policy's chunk on the probe view of ``obs``'s third-person image, and the four
        feature vectors: (probe chunk, visual dict)."""
        from .policy import check_actions

        key = "observation/image"
        if key not in obs:
            raise ValueError(f"{where}: pres/full probe the third-person view, so --cameras must include {key}")
        mask = None
        if self.mask != "none":  # no segmentation render for a mask-free probe
            instances, task, target = env.instances()
            rng = np.random.default_rng([ep_seed % 2**63, step, 0x9B0E])
            mask = keep_mask(self.mask, instances, task, target, rng)
        probe_img = calibrator.probe(obs[key], mask=mask, reference=self.probe_view == "reference")
        probe_obs = dict(obs)
        probe_obs[key] = probe_img
        probe_answer = policy.infer(probe_obs)
        probe_chunk = check_actions(probe_answer, f"{where} (probe view)")
        if self.visual_features == "policy":
            mid, late = policy_features(answer, where)
            pmid, plate = policy_features(probe_answer, f"{where} (probe view)")
        else:
            (mid, late), (pmid, plate) = pixel_features(obs[key]), pixel_features(probe_img)
        return probe_chunk, {"mid": mid, "late": late, "probe_mid": pmid, "probe_late": plate}
