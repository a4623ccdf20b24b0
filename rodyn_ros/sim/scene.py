"""Meta-World scenes: seeded task environments, their scripted policies, and 2.5D rendering.

Tasks are every Meta-World v3 environment that `metaworld.policies` ships a scripted policy for (all 50 of
MT50 with metaworld 3.1), named without the `-v3` suffix ('push', 'peg-insert-side'); `TASK_FAMILIES` groups
them for held-out evaluation. Rendering uses `mujoco.Renderer` with shadows, reflections and MSAA off (several
times faster on Mesa llvmpipe, and the model is trained at 64x64 where they are invisible). Masks come from
segmentation ids: robot = every geom in the subtree of the `base` body; movable object = geoms of non-robot
bodies that have a joint themselves or below an ancestor that has one (the puck, the hammer and nail, the
drawer, the door, the dial); see `object_bodies`.
"""
from __future__ import annotations

import functools
import os
import warnings
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

os.environ.setdefault('MUJOCO_GL', 'egl')   # offscreen on Mesa; osmesa also works (set it before import)

from .camera import CameraConfig, intrinsics, optical_pose  # noqa: E402

SIM_DT_S = 0.0125   # Meta-World control step: frame_skip 5 x 2.5 ms
_ENV_SUFFIX = '-v3-goal-observable'

# Task families for `--tasks family:NAME` (config/sim.yaml `families` holds the same; a family is a list of
# task selectors, see `resolve_tasks`). `heldout` is the evaluation family: the models train on `train` and
# never see these four. They are new variants of skills and objects the training tasks have (a wall in the
# way, pushing away from the robot, a mug instead of a puck); `ml45-test` is Meta-World's own ML45 test split,
# five tasks whose objects no ML45 training task has (a harder held-out family).
TASK_FAMILIES: dict[str, list[str]] = {
    'default': ['push', 'pick-place', 'hammer', 'drawer-open'],
    'heldout': ['push-wall', 'push-back', 'pick-place-wall', 'coffee-push'],
    'train': ['all', '-family:heldout'],
    'ml45-test': ['bin-picking', 'box-close', 'hand-insert', 'door-lock', 'door-unlock'],
}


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


def canonical_task(name: str) -> str:
    """'push-v3' / 'push-v3-goal-observable' / 'push' -> 'push'."""
    name = name.strip()
    for suffix in (_ENV_SUFFIX, '-v3'):
        name = name.removesuffix(suffix)
    return name


def _policy_class_name(task: str) -> str:
    """The class a policy for `task` is named by metaworld's convention: 'push' -> 'SawyerPushV3Policy'."""
    return 'Sawyer' + ''.join(w.capitalize() for w in task.split('-')) + 'V3Policy'


@functools.cache
def scripted_tasks() -> dict[str, str]:
    """Every Meta-World task with a scripted policy: short name -> policy class name, sorted by name.

    Pairs come from `metaworld.policies.ENV_POLICY_MAP` ('peg-insert-side-v3' -> SawyerPegInsertionSideV3Policy)
    where the installed metaworld has it, else by the class naming convention; only tasks whose goal-observable
    environment exists are kept."""
    metaworld, _ = _import()
    envs = {canonical_task(n) for n in metaworld.ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE if n.endswith(_ENV_SUFFIX)}
    policy_map = getattr(metaworld.policies, 'ENV_POLICY_MAP', None)
    if policy_map:
        pairs = {canonical_task(env): cls.__name__ for env, cls in policy_map.items()}
    else:
        pairs = {t: _policy_class_name(t) for t in envs if hasattr(metaworld.policies, _policy_class_name(t))}
    tasks = {t: pairs[t] for t in sorted(envs & set(pairs))}
    if not tasks:
        raise SimUnavailable(f'metaworld {getattr(metaworld, "__version__", "?")} has no v3 task with a scripted '
                             'policy (expected metaworld.policies.ENV_POLICY_MAP or Sawyer*V3Policy classes)')
    return tasks


def __getattr__(name: str) -> Any:
    if name == 'POLICIES':   # the old hand-written table's name: task -> policy class name, now derived
        return scripted_tasks()
    raise AttributeError(f'module {__name__!r} has no attribute {name!r}')


def resolve_tasks(selectors: Iterable[str], available: Iterable[str],
                  families: Mapping[str, Iterable[str]] | None = None) -> list[str]:
    """Task selectors -> task names, in order of first mention, without repeats.

    A selector is a task ('push', 'push-v3'), `all` (every available task, sorted), `family:NAME` (the
    selectors of `families[NAME]`), or any of these prefixed with `-` to remove what it selects from the tasks
    named before it. Raises ValueError naming what is unknown."""
    available = list(available)
    known = set(available)
    families = TASK_FAMILIES if families is None else families

    def expand(sel: str, stack: tuple[str, ...]) -> list[str]:
        if sel == 'all':
            return sorted(available)
        if sel.startswith('family:'):
            fam = sel[len('family:'):]
            if fam not in families:
                raise ValueError(f'unknown task family {fam!r}; families: {", ".join(families) or "none"}')
            if fam in stack:
                raise ValueError(f'task family {fam!r} includes itself ({" -> ".join((*stack, fam))})')
            return resolve(families[fam], (*stack, fam))
        task = canonical_task(sel)
        if task not in known:
            close = [t for t in available if task and (task in t or t in task)][:5]
            hint = f' (did you mean {", ".join(close)}?)' if close else ''
            raise ValueError(f'unknown task {sel!r}{hint}; tasks with a scripted policy: {", ".join(available)} '
                             '(rodyn sim --list-tasks)')
        return [task]

    def resolve(sels: Iterable[str], stack: tuple[str, ...]) -> list[str]:
        out: list[str] = []
        for raw in sels:
            sel = str(raw).strip()
            if not sel:
                continue
            if sel.startswith('-'):
                drop = set(expand(sel[1:], stack))
                out = [t for t in out if t not in drop]
            else:
                out += [t for t in expand(sel, stack) if t not in out]
        return out

    tasks = resolve(selectors, ())
    if not tasks:
        raise ValueError(f'the task selection {list(selectors)} selects no task')
    return tasks


def make_env(task: str, seed: int):
    """A goal-observable Meta-World env whose object and goal positions are drawn from `seed`."""
    metaworld, _ = _import()
    task = canonical_task(task)
    if task not in scripted_tasks():
        raise ValueError(f'unknown task {task!r}; tasks with a scripted policy: {", ".join(scripted_tasks())}')
    env = metaworld.ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE[f'{task}{_ENV_SUFFIX}'](seed=seed)
    env._freeze_rand_vec = False   # draw a new object/goal layout at reset ...
    env.seeded_rand_vec = True     # ... from env.np_random, so that resets are reproducible
    env.seed(seed)
    return env


def sync_kinematics(env) -> None:
    """Recompute body and geom poses from the current state (mj_kinematics + mj_camlight), leaving the dynamics
    untouched (the episode stays bit-identical). Meta-World's reset moves some bodies after its last forward
    pass (the drawer cabinet and drawer, windows, lever, dial, faucet, coffee machine, peg box: 10 of the 50
    tasks, docs/sim_tasks.md), so until the first step their poses, and a frame rendered from them, are stale
    by up to ~0.2 m."""
    _, mujoco = _import()
    mujoco.mj_kinematics(env.model, env.data)
    mujoco.mj_camlight(env.model, env.data)


def make_policy(task: str):
    """A fresh instance of metaworld's scripted policy for `task`."""
    metaworld, _ = _import()
    task = canonical_task(task)
    if task not in scripted_tasks():
        raise ValueError(f'unknown task {task!r}; tasks with a scripted policy: {", ".join(scripted_tasks())}')
    # The shipped policies warn on every large action; we clip actions to [-1, 1] ourselves.
    warnings.filterwarnings('ignore', message=r'Constant\(s\) may be too high', category=UserWarning)
    return getattr(metaworld.policies, scripted_tasks()[task])()


def _body_sets(model) -> tuple[np.ndarray, np.ndarray]:
    """Per-geom booleans: belongs to the robot, belongs to a movable object.

    Robot: the kinematic subtree of the `base` body. Movable object: a body outside it (and not the world or
    the `mocap` body that drives the hand) that has a joint (free, slide, hinge, ball), or hangs below an
    ancestor that has one: the puck (free), the drawer (slide), the door, dial and faucet (hinge), and the
    parts attached to them (a drawer's handle). Fixtures (table, walls, shelves, the drawer's cabinet) have no
    joint. Every position a task's `_get_pos_objects` reports lies on such a body (tested for every task)."""
    names = [model.body(i).name for i in range(model.nbody)]
    parent = model.body_parentid
    if 'base' not in names:
        raise ValueError(f'the MuJoCo model has no "base" body (the Sawyer robot\'s root); bodies: {names[:12]}')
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


_VISIBLE_GROUPS = 3   # mujoco.Renderer draws geom groups 0-2 by default; groups 3+ are collision-only


def object_bodies(model) -> list[str]:
    """Names of the bodies whose visible geoms make the movable-object mask (unnamed bodies as '#<id>')."""
    _, is_object = _body_sets(model)
    visible = is_object & (model.geom_group < _VISIBLE_GROUPS)
    ids = sorted({int(b) for b in model.geom_bodyid[visible]})
    return [model.body(b).name or f'#{b}' for b in ids]


def object_point_gaps(env) -> np.ndarray:
    """For each position the task's `_get_pos_objects` reports, how far (m) it lies outside the nearest
    visible movable-object geom's bounding sphere: 0 where a masked body holds it."""
    _, is_object = _body_sets(env.model)
    candidates = is_object & (env.model.geom_group < _VISIBLE_GROUPS)
    if not candidates.any():
        raise ValueError('the scene has no visible movable-object geom')
    points = np.asarray(env._get_pos_objects(), dtype=np.float64).reshape(-1, 3)
    centres, radii = env.data.geom_xpos[candidates], env.model.geom_rbound[candidates]
    gaps = [np.maximum(np.linalg.norm(centres - p, axis=1) - radii, 0.0).min() for p in points]
    return np.asarray(gaps)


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
