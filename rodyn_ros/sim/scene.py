"""Meta-World scenes: seeded task environments, their scripted policies, and 2.5D rendering.

Rendering uses `mujoco.Renderer` with shadows, reflections and MSAA off (several times faster on Mesa
llvmpipe, and the model is trained at 64x64 where they are invisible). Masks come from segmentation ids:
robot = every geom in the subtree of the `base` body; movable object = geoms of non-robot bodies that have a
joint themselves or below an ancestor that has one (the puck, the hammer and nail, the drawer).
"""
from __future__ import annotations

import os
import warnings
from dataclasses import dataclass

import numpy as np

os.environ.setdefault('MUJOCO_GL', 'egl')   # offscreen on Mesa; osmesa also works (set it before import)

from .camera import CameraConfig, intrinsics, optical_pose  # noqa: E402

# The scripted policies shipped with metaworld that solve these tasks.
POLICIES = {
    'push': 'SawyerPushV3Policy',
    'pick-place': 'SawyerPickPlaceV3Policy',
    'hammer': 'SawyerHammerV3Policy',
    'drawer-open': 'SawyerDrawerOpenV3Policy',
    'push-wall': 'SawyerPushWallV3Policy',
    'push-back': 'SawyerPushBackV3Policy',
    'pick-place-wall': 'SawyerPickPlaceWallV3Policy',
    'coffee-push': 'SawyerCoffeePushV3Policy',
    'stick-push': 'SawyerStickPushV3Policy',
}
SIM_DT_S = 0.0125   # Meta-World control step: frame_skip 5 x 2.5 ms


class SimUnavailable(RuntimeError):
    """metaworld / mujoco are not installed, or no offscreen GL backend works here."""


def _import():
    """metaworld and mujoco, or SimUnavailable (not installed; MUJOCO_GL names no usable GL backend)."""
    try:
        import mujoco
    except ImportError as exc:
        raise SimUnavailable(f'the simulator needs the [sim] extra (pip install -e ".[sim]"): {exc}') from exc
    except (OSError, RuntimeError) as exc:   # mujoco loads the MUJOCO_GL backend (EGL / OSMesa) at import
        raise SimUnavailable(f'no offscreen GL backend (MUJOCO_GL={os.environ.get("MUJOCO_GL")}): {exc}') from exc
    try:
        import metaworld
        import metaworld.policies
    except ImportError as exc:
        raise SimUnavailable(f'the simulator needs the [sim] extra (pip install -e ".[sim]"): {exc}') from exc
    return metaworld, mujoco


def make_env(task: str, seed: int):
    """A goal-observable Meta-World env whose object and goal positions are drawn from `seed`."""
    metaworld, _ = _import()
    if task not in POLICIES:
        raise ValueError(f'unknown task {task!r}; tasks with a scripted policy: {", ".join(POLICIES)}')
    env = metaworld.ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE[f'{task}-v3-goal-observable'](seed=seed)
    env._freeze_rand_vec = False   # draw a new object/goal layout at reset ...
    env.seeded_rand_vec = True     # ... from env.np_random, so that resets are reproducible
    env.seed(seed)
    return env


def make_policy(task: str):
    metaworld, _ = _import()
    # The shipped policies warn on every large action; we clip actions to [-1, 1] ourselves.
    warnings.filterwarnings('ignore', message=r'Constant\(s\) may be too high', category=UserWarning)
    return getattr(metaworld.policies, POLICIES[task])()


def _body_sets(model) -> tuple[np.ndarray, np.ndarray]:
    """Per-geom booleans: belongs to the robot, belongs to a movable object."""
    names = [model.body(i).name for i in range(model.nbody)]
    parent = model.body_parentid
    base = names.index('base')
    mocap = names.index('mocap') if 'mocap' in names else -1

    def ancestors(b):
        while b != 0:
            yield b
            b = int(parent[b])

    robot_body = np.array([base in ancestors(b) for b in range(model.nbody)])
    movable_body = np.array([b != 0 and b != mocap and not robot_body[b]
                             and any(model.body_jntnum[a] > 0 for a in ancestors(b)) for b in range(model.nbody)])
    geom_body = model.geom_bodyid
    return robot_body[geom_body], movable_body[geom_body]


@dataclass
class Frame:
    rgb: np.ndarray          # (H, W, 3) uint8
    depth: np.ndarray        # (H, W) float32 metres, NaN invalid
    robot_mask: np.ndarray   # (H, W) uint8 {0, 1}
    object_mask: np.ndarray  # (H, W) uint8 {0, 1}


class SceneRenderer:
    """Renders RGB, depth and masks of one env from the fixed camera at one resolution."""

    def __init__(self, env, width: int, height: int, camera: CameraConfig, max_depth_m: float = 10.0):
        _, mujoco = _import()
        self.mujoco = mujoco
        self.env = env
        model = env.model
        model.vis.global_.offwidth = max(model.vis.global_.offwidth, width)
        model.vis.global_.offheight = max(model.vis.global_.offheight, height)
        model.vis.quality.offsamples = 0
        model.vis.global_.fovy = camera.fovy
        try:
            self.renderer = mujoco.Renderer(model, height, width)
        except Exception as exc:  # noqa: BLE001 - GL failures surface as many exception types
            raise SimUnavailable(
                f'no offscreen GL backend (MUJOCO_GL={os.environ.get("MUJOCO_GL")}): {exc}. On Debian install '
                'libegl1 libegl-mesa0 libgl1-mesa-dri (MUJOCO_GL=egl) or libosmesa6 (MUJOCO_GL=osmesa)') from exc
        self.cam = mujoco.MjvCamera()
        self.cam.type = mujoco.mjtCamera.mjCAMERA_FREE
        self.cam.lookat[:] = camera.lookat
        self.cam.distance, self.cam.azimuth, self.cam.elevation = camera.distance, camera.azimuth, camera.elevation
        self.width, self.height, self.max_depth_m = width, height, max_depth_m
        self.intrinsics = intrinsics(width, height, camera.fovy)
        self.is_robot, self.is_object = _body_sets(model)

    def _update(self) -> None:
        r = self.renderer
        r.update_scene(self.env.data, camera=self.cam)
        flags = r.scene.flags
        flags[self.mujoco.mjtRndFlag.mjRND_SHADOW] = 0
        flags[self.mujoco.mjtRndFlag.mjRND_REFLECTION] = 0

    def camera_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """Camera-to-world (position, rotation) in the optical convention."""
        self._update()
        cam = self.mujoco.mjv_averageCamera(self.renderer.scene.camera[0], self.renderer.scene.camera[1])
        return optical_pose(np.array(cam.pos), np.array(cam.forward), np.array(cam.up))

    def render(self) -> Frame:
        r = self.renderer
        self._update()
        rgb = r.render().copy()
        r.enable_depth_rendering()
        self._update()
        depth = r.render().astype(np.float32)
        r.disable_depth_rendering()
        r.enable_segmentation_rendering()
        self._update()
        seg = r.render()
        r.disable_segmentation_rendering()
        depth[~np.isfinite(depth) | (depth <= 0) | (depth > self.max_depth_m)] = np.nan
        geom = np.where(seg[..., 1] == int(self.mujoco.mjtObj.mjOBJ_GEOM), seg[..., 0], -1)
        valid = geom >= 0
        robot = np.zeros(geom.shape, np.uint8)
        obj = np.zeros(geom.shape, np.uint8)
        robot[valid] = self.is_robot[geom[valid]]
        obj[valid] = self.is_object[geom[valid]]
        return Frame(rgb, depth, robot, obj)

    def close(self) -> None:
        if self.renderer is not None:
            self.renderer.close()
            self.renderer = None
