"""Action plans from ROS messages, in the dataset's action space (docs/dataset_format.md):
plan[j] = [x, y, z, qx, qy, qz, qw, gripper] of future frame j."""
from __future__ import annotations

from typing import Any

import numpy as np

from msg_adapters import MessageFormatError, pose_to_numpy


def plan_from_array(msg: Any, action_dim: int = 8) -> np.ndarray:
    """std_msgs/Float32MultiArray shaped [H, D] (layout.dim) or flat with a multiple of D values."""
    data = np.asarray(msg.data, dtype=np.float32)
    dims = [int(d.size) for d in msg.layout.dim]
    if len(dims) == 2:
        if dims[1] != action_dim or dims[0] * dims[1] != data.size:
            raise MessageFormatError('layout.dim', f'expected [H, {action_dim}] matching {data.size} values, '
                                     f'got {dims}')
        plan = data.reshape(dims[0], dims[1])
    elif not dims and data.size and data.size % action_dim == 0:
        plan = data.reshape(-1, action_dim)
    else:
        raise MessageFormatError('layout.dim', f'expected [H, {action_dim}] (or no layout and a multiple of '
                                 f'{action_dim} values), got dims {dims} with {data.size} values')
    if not np.all(np.isfinite(plan)):
        raise MessageFormatError('data', 'plan contains non-finite values')
    if plan.shape[0] == 0:
        raise MessageFormatError('data', 'empty plan')
    return plan


def plan_from_pose_array(msg: Any, gripper: float, quat_norm_tol: float = 1e-3) -> np.ndarray:
    """geometry_msgs/PoseArray (e.g. the A1's /arm_target_trajectory); the gripper holds its current value."""
    if not msg.poses:
        raise MessageFormatError('poses', 'empty PoseArray')
    rows = [np.r_[np.concatenate(pose_to_numpy(p, tol=quat_norm_tol)), gripper] for p in msg.poses]
    return np.asarray(rows, dtype=np.float32)


def hold_plan(ee_pose: np.ndarray, gripper: float, horizon: int) -> np.ndarray:
    """`no_plan: hold`: the robot stays where it is."""
    return np.tile(np.r_[ee_pose, gripper].astype(np.float32), (horizon, 1))


def fit_horizon(plan: np.ndarray, horizon: int) -> np.ndarray:
    """Truncate a longer plan; extend a shorter one by holding its last action."""
    if plan.shape[0] >= horizon:
        return plan[:horizon]
    return np.concatenate([plan, np.repeat(plan[-1:], horizon - plan.shape[0], axis=0)])


class CandidatesRefused(MessageFormatError):
    """A candidate-plans message that is refused; `reason` is the counted kind (docs/node.md)."""

    def __init__(self, reason: str, problem: str):
        self.reason = reason
        super().__init__('candidate_plans', problem)


def candidates_from_array(msg: Any, max_candidates: int, max_horizon: int, action_dim: int = 8
                          ) -> tuple[np.ndarray, str]:
    """std_msgs/Float32MultiArray with layout.dim [K, H, 8] (row k = candidate k, the plan layout of
    plan_from_array) -> ((K, H, 8) float32, the request label: layout.dim[0].label, echoed in the answer).
    Refused with a counted reason: wrong layout, K = 0 or K > max_candidates, H outside 1..max_horizon,
    non-finite values."""
    dims = [int(d.size) for d in msg.layout.dim]
    data = np.asarray(msg.data, dtype=np.float32)
    if len(dims) != 3 or dims[2] != action_dim or int(np.prod(dims)) != data.size:
        raise CandidatesRefused('wrong shape', f'expected layout.dim [K, H, {action_dim}] matching {data.size} values, '
                                f'got dims {dims}')
    k, h = dims[0], dims[1]
    if not 1 <= k <= max_candidates:
        raise CandidatesRefused('too many candidates' if k > max_candidates else 'no candidates',
                                f'{k} candidate plans; 1..{max_candidates} accepted (max_candidates)')
    if not 1 <= h <= max_horizon:
        raise CandidatesRefused('horizon out of range', f'plans of {h} frames; 1..{max_horizon} accepted '
                                '(the horizon parameter)')
    plans = data.reshape(k, h, action_dim)
    if not np.all(np.isfinite(plans)):
        raise CandidatesRefused('non-finite values', 'candidate plans contain NaN or inf')
    return plans, str(msg.layout.dim[0].label)
