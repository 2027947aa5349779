"""One LIBERO case's MuJoCo environment, and the observation openpi's LIBERO example sends.

Rendering is the cost on a CPU (llvmpipe: ~80 ms per 224 x 224 camera against ~14 ms of physics
per step), so the camera observables are switched off and the cameras a policy reads are rendered
by hand, only on the steps where the policy is asked, at the size it reads.
"""

from __future__ import annotations

import os
import tempfile
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

from .cases import Case, _suite
from .preserve import MJ_OBJ_GEOM, ROBOT_MARKER

#: The policy's cameras as openpi's LIBERO example names them -> MuJoCo camera.
CAMERAS = {"observation/image": "agentview", "observation/wrist_image": "robot0_eye_in_hand"}
#: openpi's LIBERO example: 10 steps of a still, open arm first while the objects settle.
WAIT_STEPS = 10
STILL = np.array([0.0] * 6 + [-1.0])
#: Step budgets per suite (vla-eval's and openpi's): an episode that reaches it timed out.
#: The appearance shifts (cases.SHIFTS): the lights' diffuse strength scaled into one of these
#: ranges, the background's materials recoloured, Gaussian pixel noise of this sigma (of 255).
LIGHT_DIM, LIGHT_BRIGHT = (0.25, 0.5), (1.5, 2.0)
BACKGROUND_MATERIALS = {"floorplane", "walls_mat", "floor", "table_mat", "table_texture"}
NOISE_SIGMA = 12.0
MAX_STEPS = {"libero_spatial": 220, "libero_object": 280, "libero_goal": 300, "libero_10": 520, "libero_90": 400}


def max_steps(suite: str) -> int:
    base = next((b for b in sorted(MAX_STEPS, key=len, reverse=True) if suite.startswith(b)), None)
    if base is None:
        raise ValueError(f"no step budget for suite {suite!r}; expected a suite of {', '.join(MAX_STEPS)} (or pass max_steps)")
    return MAX_STEPS[base]


def quat2axisangle(q: np.ndarray) -> np.ndarray:
    """robosuite's (x, y, z, w) quaternion as an axis-angle vector, as openpi's example computes it."""
    q = np.asarray(q, dtype=np.float64)
    w = float(np.clip(q[3], -1.0, 1.0))
    den = np.sqrt(1.0 - w * w)
    if np.isclose(den, 0.0):
        return np.zeros(3)
    return q[:3] * 2.0 * np.arccos(w) / den


def resize_with_pad(img: np.ndarray, size: int) -> np.ndarray:
    """openpi_client.image_tools.resize_with_pad to a square (imported lazily: its PIL)."""
    if img.shape[0] == size and img.shape[1] == size:
        return img
    from openpi_client import image_tools

    return image_tools.convert_to_uint8(image_tools.resize_with_pad(img, size, size))


class LiberoEnv:
    """A case's environment, built once and reset per episode (LIBERO's soft reset)."""

    def __init__(self, case: Case, cameras: Sequence[str] = tuple(CAMERAS), render_size: int = 256, image_size: int = 224, workdir: Optional[str] = None):
        from libero.libero.envs import OffScreenRenderEnv

        unknown = [c for c in cameras if c not in CAMERAS]
        if unknown:
            raise ValueError(f"unknown camera key {unknown[0]!r}, expected among {', '.join(CAMERAS)}")
        if not (16 <= render_size <= 1024 and 16 <= image_size <= 1024):
            raise ValueError(f"render_size {render_size} / image_size {image_size}: expected 16..1024 pixels")
        self.case, self.cameras, self.render_size, self.image_size = case, list(cameras), render_size, image_size
        workdir = workdir or tempfile.mkdtemp(prefix="bas_libero_")
        os.makedirs(workdir, exist_ok=True)
        self.bddl_path = os.path.join(workdir, f"{case.name}.{case.digest()[:16]}.bddl")
        with open(self.bddl_path, "w") as f:
            f.write(case.bddl)
        self.env = OffScreenRenderEnv(
            bddl_file_name=self.bddl_path,
            camera_names=[CAMERAS[c] for c in self.cameras] or ["agentview"],
            camera_heights=render_size,
            camera_widths=render_size,
            hard_reset=False,
        )
        inner = self.env.env
        for cam in inner.camera_names:
            inner.modify_observable(observable_name=f"{cam}_image", attribute="enabled", modifier=False)
        suite = _suite(case.init_suite)
        names = [suite.get_task(i).name for i in range(suite.n_tasks)]
        self.init_states = suite.get_task_init_states(names.index(case.name))
        self.obs: Dict = {}
        model = self.env.env.sim.model
        self._light = np.array(model.light_diffuse)
        self._rgba = np.array(model.mat_rgba)
        self._noise: Optional[np.random.Generator] = None
        self._instances: Optional[Tuple[np.ndarray, List[int], Optional[int]]] = None

    def close(self) -> None:
        self.env.close()

    def reset(self, env_seed: int, init_index: int) -> Dict:
        """The episode's start: LIBERO's fixtures are placed from the global numpy seed on every
        reset, so the seed and the init state together fix the scene (the same in every arm)."""
        if not 0 <= init_index < len(self.init_states):
            raise ValueError(f"init state {init_index} of {self.case.name}: expected 0..{len(self.init_states) - 1}")
        self.env.seed(int(env_seed) % 2**32)
        self.env.reset()
        self.obs = self.env.set_init_state(self.init_states[init_index])
        self._shift(np.random.default_rng([int(env_seed) % 2**63, init_index, 0xB45]))
        return self.obs

    def _shift(self, rng: np.random.Generator) -> None:
        """The case's appearance shift for this episode (the model restored first: a soft reset
        keeps the model, so an earlier episode's shift would stay)."""
        import mujoco

        model = self.env.env.sim.model
        model.light_diffuse[:] = self._light
        model.mat_rgba[:] = self._rgba
        self._noise = None
        shift = self.case.condition
        if shift == "shift:light":
            model.light_diffuse[:] = self._light * rng.choice([rng.uniform(*LIGHT_DIM), rng.uniform(*LIGHT_BRIGHT)])
        elif shift == "shift:background":
            raw = model._model
            for i in range(raw.nmat):
                if mujoco.mj_id2name(raw, mujoco.mjtObj.mjOBJ_MATERIAL, i) in BACKGROUND_MATERIALS:
                    model.mat_rgba[i, :3] = rng.uniform(0.15, 1.0, size=3)
        elif shift == "shift:camera_noise":
            self._noise = rng

    def step(self, action: np.ndarray) -> Dict:
        self.obs, _, _, _ = self.env.step(np.asarray(action, dtype=np.float64).tolist())
        return self.obs

    def goal_holds(self, goal) -> bool:
        """A goal (LIBERO's parsed predicates) on the current state, with LIBERO's own predicates."""
        return all(self.env.env._eval_predicate(list(p)) for p in goal)

    def state8(self) -> np.ndarray:
        o = self.obs
        return np.concatenate([o["robot0_eef_pos"], quat2axisangle(o["robot0_eef_quat"]), o["robot0_gripper_qpos"]]).astype(np.float32)

    def object_positions(self) -> Dict[str, np.ndarray]:
        """Every BDDL object's position (m): the stand-in policy's privileged input."""
        inner = self.env.env
        return {name: np.array(inner.sim.data.body_xpos[inner.obj_body_id[name]], dtype=np.float32) for name in inner.objects_dict}

    def _instance_table(self) -> Tuple[np.ndarray, List[int], Optional[int]]:
        """geom id -> instance index (-1: none), the task's instances (the robot and the case's
        ``:obj_of_interest``) and the target's (the first object its goal names)."""
        inner = self.env.env
        g2i = inner.model.geom_ids_to_instances
        names = sorted(set(g2i.values()))
        lut = np.full(inner.sim.model.ngeom, -1, dtype=np.int32)
        for g, n in g2i.items():
            lut[g] = names.index(n)
        interest = list(inner.obj_of_interest)
        missing = [o for o in interest if o not in names]
        if missing:
            raise ValueError(f"{self.case.id}: its :obj_of_interest {missing} has no geoms in the scene")
        task = [i for i, n in enumerate(names) if ROBOT_MARKER in n or n in interest]
        first = next((a for p in self.case.goal for a in p[1:] if a in names), None)
        return lut, task, None if first is None else names.index(first)

    def instances(self) -> Tuple[np.ndarray, List[int], Optional[int]]:
        """The third-person view's instance-index image at the size sent (aligned with
        ``observation/image``: same flip, nearest-neighbour resize), the task's instances and the
        target's. One segmentation render: only pres/full ask for it, on query steps."""
        if self._instances is None:
            self._instances = self._instance_table()
        lut, task, target = self._instances
        n = self.render_size
        seg = self.env.env.sim.render(camera_name=CAMERAS["observation/image"], width=n, height=n, segmentation=True)
        seg = seg[::-1, ::-1]
        ids = np.where((seg[..., 0] == MJ_OBJ_GEOM) & (seg[..., 1] >= 0) & (seg[..., 1] < lut.size), seg[..., 1], -1)
        inst = np.where(ids >= 0, lut[np.clip(ids, 0, lut.size - 1)], -1)
        pick = ((np.arange(self.image_size) + 0.5) * n / self.image_size).astype(int)
        return np.ascontiguousarray(inst[np.ix_(pick, pick)]), task, target

    def observation(self, prompt: str, privileged: bool = False) -> Dict:
        """openpi's LIBERO observation: both images upright (flipped on both axes) and padded to
        ``image_size``, the 8-d state, the prompt; rendered now."""
        sim = self.env.env.sim
        out: Dict = {}
        for key in self.cameras:
            img = sim.render(camera_name=CAMERAS[key], width=self.render_size, height=self.render_size)
            img = resize_with_pad(np.ascontiguousarray(img[::-1, ::-1]), self.image_size)
            if self._noise is not None:
                img = np.clip(img + self._noise.normal(0.0, NOISE_SIGMA, img.shape), 0, 255).astype(np.uint8)
            out[key] = img
        out["observation/state"] = self.state8()
        out["prompt"] = prompt
        if privileged:
            for name, pos in self.object_positions().items():
                out[f"bas/object/{name}"] = pos
        return out
