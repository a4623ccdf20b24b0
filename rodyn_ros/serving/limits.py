"""Range checks of the predictor's inputs at the boundary (docs/hostile_inputs.md, "Predictor node").

Finite but absurd values (a pose of 1e300, a plan of 3e38, depth of 1e30) pass the type and finiteness checks
of `msg_adapters` and then break the model (float32 turns them into inf, every rollout fails). These checks
keep them out: a pose, joint state or plan beyond the limits is rejected (`MessageFormatError`, counted by the
node as a bad input); depth pixels outside [0, max_depth_m] become invalid (NaN); a stamp too far ahead of the
node's clock is refused. The limits are node parameters (`PredictorParams`), defaults as the converter's.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from msg_adapters import MessageFormatError, pose_to_numpy

from ..conventions import NS


class OutOfRange(MessageFormatError):
    """A well-formed value beyond a documented limit (counted as `<input>: out of range`)."""


@dataclass(frozen=True)
class InputLimits:
    max_position_m: float = 10.0      # |x|, |y|, |z| of an EE position (pose or plan), base frame
    quat_norm_tol: float = 0.01       # | |q| - 1 | within this: normalized; beyond (zero, garbage): rejected
    max_abs_gripper: float = 1000.0   # |gripper| (joint state or plan column 7; the A1 stroke is in mm)
    max_depth_m: float = 20.0         # depth pixels outside [0, this] become invalid (NaN)
    max_future_stamp_s: float = 1.0   # input stamps further ahead of the node clock are rejected

    @classmethod
    def of(cls, params: Any) -> InputLimits:
        return cls(params.max_position_m, params.quat_norm_tol, params.max_abs_gripper, params.max_depth_m,
                   params.max_future_stamp_s)


def check_position(pos: np.ndarray, lim: InputLimits, field: str = 'position') -> None:
    if not np.all(np.abs(np.asarray(pos, np.float64)) <= lim.max_position_m):
        raise OutOfRange(field, f'{np.asarray(pos).tolist()} beyond the workspace bound of '
                                 f'{lim.max_position_m:g} m per axis (max_position_m)')


def check_gripper(value: float, lim: InputLimits, field: str = 'gripper') -> float:
    v = float(value)
    if not abs(v) <= lim.max_abs_gripper:
        raise OutOfRange(field, f'gripper value {v:g} beyond {lim.max_abs_gripper:g} (max_abs_gripper)')
    return v


def unit_quaternions(quat: np.ndarray, lim: InputLimits, field: str = 'orientation') -> np.ndarray:
    """(..., 4) quaternions normalized when their norm is within `quat_norm_tol` of 1, else rejected."""
    q = np.asarray(quat, np.float64)
    with np.errstate(over='ignore', invalid='ignore'):
        norm = np.linalg.norm(q, axis=-1, keepdims=True)
    bad = ~(np.abs(norm - 1.0) <= lim.quat_norm_tol)
    if bad.any():
        first = q.reshape(-1, 4)[int(np.flatnonzero(bad.reshape(-1))[0])]
        raise OutOfRange(field, f'quaternion {first.tolist()} is not a unit quaternion (norm '
                                 f'{float(norm[bad][0]):g}, tolerance quat_norm_tol={lim.quat_norm_tol:g})')
    return q / norm


def check_pose(msg: Any, lim: InputLimits) -> np.ndarray:
    """A pose-carrying message -> (7,) x y z qx qy qz qw with a unit quaternion, or MessageFormatError."""
    try:
        with np.errstate(over='ignore', invalid='ignore'):   # |q| of 1e300 overflows: rejected below
            pos, quat = pose_to_numpy(msg, tol=lim.quat_norm_tol)
    except MessageFormatError as exc:
        if exc.field == 'orientation' and 'has norm' in exc.problem:
            raise OutOfRange(exc.field, f'{exc.problem} (quat_norm_tol)') from None
        raise
    check_position(pos, lim)
    return np.concatenate([pos, unit_quaternions(quat, lim)])


def check_plan(plan: np.ndarray, lim: InputLimits) -> np.ndarray:
    """(H, 8) float32 plan [x y z qx qy qz qw gripper]: positions within the workspace, unit quaternions
    (normalized within tolerance), gripper in range; returns it with normalized quaternions."""
    p = np.asarray(plan, np.float64)
    if p.ndim != 2 or p.shape[1] != 8:
        raise MessageFormatError('data', f'expected an (H, 8) plan, got shape {p.shape}')
    if not np.all(np.isfinite(p)):
        raise MessageFormatError('data', 'plan contains non-finite values')
    check_position(p[:, :3], lim, 'plan position')
    quat = unit_quaternions(p[:, 3:7], lim, 'plan orientation')
    if not np.all(np.abs(p[:, 7]) <= lim.max_abs_gripper):
        raise OutOfRange('plan gripper', f'gripper value beyond {lim.max_abs_gripper:g} (max_abs_gripper)')
    return np.concatenate([p[:, :3], quat, p[:, 7:]], 1).astype(np.float32)


def clean_depth(depth: np.ndarray, lim: InputLimits) -> tuple[np.ndarray, int]:
    """Depth (metres, NaN invalid) with every pixel outside [0, max_depth_m] (inf included) made NaN; returns
    the frame and how many pixels were made invalid."""
    d = np.asarray(depth, np.float32)
    with np.errstate(invalid='ignore'):
        bad = ~np.isnan(d) & ~((d >= 0) & (d <= lim.max_depth_m))
    n = int(np.count_nonzero(bad))
    if n:
        d = np.where(bad, np.float32(np.nan), d)
    return d, n


def too_far_ahead(stamp_ns: int, now_ns: int, lim: InputLimits) -> bool:
    """A stamp more than `max_future_stamp_s` ahead of the node clock (never when the clock is not running
    yet, e.g. use_sim_time before the first /clock)."""
    return now_ns > 0 and stamp_ns - now_ns > lim.max_future_stamp_s * NS


def too_small(src: tuple[int, int], min_side: int) -> bool:
    """A source frame (w, h) whose shorter side is below `min_side` pixels (min_frame_size): refused, never
    upsampled to the model input from a few pixels (a 1x1 frame 'predicted on')."""
    return min(src) < min_side
