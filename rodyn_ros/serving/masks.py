"""Robot-mask extraction for the predictor, behind one interface.

- `topic`: masks from an external segmentation node, synchronized with the colour frames like any input;
- `learned`: the small MaskNet trained by `rodyn train-mask` (shipped with the default checkpoint);
- `kinematic`: the arm's own model posed by its joint states and seen from the camera's extrinsics and
  intrinsics (`robot.mask.KinematicMask`; needs mujoco): exact, no learning, any arm with a URDF / MJCF;
- `none`: the documented fallback when neither is available: masks are marked absent (mask_valid = false),
  exactly as for bags without a mask topic; the tokenizer then sees no mask and P_mask an empty one.
"""
from __future__ import annotations

import threading
import time
from collections import deque
from pathlib import Path
from typing import Any

import numpy as np

from .history import Observation
from .stats import Latency

SOURCES = ('topic', 'learned', 'kinematic', 'none')


class MaskSource:
    name = 'none'

    def __init__(self):
        self.latency = Latency()

    def masks(self, obs: list[Observation]) -> tuple[np.ndarray, np.ndarray]:
        """(T, h, w) uint8 masks and (T,) validity for the context observations."""
        t = time.perf_counter()
        out = self._masks(obs)
        self.latency.add(time.perf_counter() - t)
        return out

    def _masks(self, obs: list[Observation]) -> tuple[np.ndarray, np.ndarray]:
        h, w = obs[0].rgb.shape[:2]
        return np.zeros((len(obs), h, w), np.uint8), np.zeros(len(obs), bool)


class TopicMaskSource(MaskSource):
    name = 'topic'

    def _masks(self, obs):
        h, w = obs[0].rgb.shape[:2]
        masks = np.stack([o.mask if o.mask is not None else np.zeros((h, w), np.uint8) for o in obs])
        return masks, np.array([o.mask is not None for o in obs])


class LearnedMaskSource(MaskSource):
    name = 'learned'

    def __init__(self, checkpoint: str | Path, device: str = 'cpu'):
        super().__init__()
        from ..model.checkpoint_kinds import load_mask_net

        self.net = load_mask_net(checkpoint, device)
        self.device = device

    def _masks(self, obs):
        import torch

        rgb = torch.from_numpy(np.stack([o.rgb for o in obs])).to(self.device)
        depth = torch.from_numpy(np.stack([o.depth for o in obs])).to(self.device)
        prob = self.net.predict(rgb, depth).cpu().numpy()
        return (prob > 0.5).astype(np.uint8), np.ones(len(obs), bool)


class KinematicMaskSource(MaskSource):
    """Masks rendered from the robot model: the joint state nearest each context frame (within
    `tolerance_s`) poses it, the frame's camera_info (centre-crop-resized to the model resolution) projects it.
    A frame with no such joint state or no camera_info yet gets mask_valid = false."""
    name = 'kinematic'

    def __init__(self, renderer: Any, tolerance_s: float = 0.05, occlusion_m: float = 0.03):
        super().__init__()
        self.renderer = renderer            # robot.mask.KinematicMask or serving.robot_kinematics.RobotKinematics
        self.tol_ns = int(tolerance_s * 1e9)
        self.occlusion_m = occlusion_m
        self.lock = threading.Lock()
        self.joints: deque[tuple[int, list[str], list[float]]] = deque(maxlen=1024)
        self.intrinsics: dict[tuple[int, int], Any] = {}   # source (w, h) -> msg_adapters.Intrinsics

    def add_joint_state(self, stamp_ns: int, names: list[str], positions: list[float]) -> None:
        with self.lock:
            self.joints.append((stamp_ns, list(names), list(positions)))

    def add_intrinsics(self, intr: Any) -> None:
        with self.lock:
            self.intrinsics[(intr.width, intr.height)] = intr

    def _nearest(self, stamp: int) -> tuple[list[str], list[float]] | None:
        with self.lock:
            best = min(self.joints, key=lambda j: abs(j[0] - stamp), default=None)
        return None if best is None or abs(best[0] - stamp) > self.tol_ns else (best[1], best[2])

    def _masks(self, obs):
        h, w = obs[0].rgb.shape[:2]
        masks, valid = np.zeros((len(obs), h, w), np.uint8), np.zeros(len(obs), bool)
        for i, o in enumerate(obs):
            joints, intr = self._nearest(o.stamp), self.intrinsics.get(tuple(o.src_size))
            if joints is None or intr is None:
                continue
            mask = self.renderer.pose_and_render(*joints, intr.center_crop_resize(w, h), o.depth, self.occlusion_m,
                                                 o.frame_id)
            if mask is not None:         # None: the robot model or the camera pose is not known yet
                masks[i], valid[i] = mask, True
        return masks, valid


def kinematic_source(params: Any, kinematics: Any = None) -> KinematicMaskSource:
    """The kinematic source from PredictorParams (robot_model or /robot_description, camera_pose or
    /tf_static, joint_name_map, state_tolerance_s, mask_occlusion_m); RobotModelError says what is wrong."""
    from .robot_kinematics import RobotKinematics

    kin = kinematics if kinematics is not None else RobotKinematics(params)
    return KinematicMaskSource(kin, params.state_tolerance_s, params.mask_occlusion_m)


def make_mask_source(kind: str, checkpoint: str | Path | None = None, device: str = 'cpu',
                     params: Any = None, kinematics: Any = None) -> MaskSource:
    if kind == 'topic':
        return TopicMaskSource()
    if kind == 'learned':
        if not checkpoint:
            raise ValueError("mask_source 'learned' needs mask_checkpoint")
        return LearnedMaskSource(checkpoint, device)
    if kind == 'kinematic':
        if params is None:
            raise ValueError("mask_source 'kinematic' needs the predictor parameters (robot_model, camera_pose ...)")
        return kinematic_source(params, kinematics)
    if kind == 'none':
        return MaskSource()
    raise ValueError(f'mask_source must be one of {SOURCES}, got {kind!r}')
