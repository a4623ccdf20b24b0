"""The action space the world model is conditioned on, defined once.

The paper conditions each transition on the end-effector pose (position, orientation, gripper state).
We use the *next* absolute state as the action taken at t, which is what a planner's EE trajectory gives.
"""
from __future__ import annotations

import numpy as np

ACTION_NAMES = ('x', 'y', 'z', 'qx', 'qy', 'qz', 'qw', 'gripper')
ACTION_DIM = len(ACTION_NAMES)
ACTION_DEFINITION = (
    'action[t] = [ee_pose[t+1], gripper[t+1]]: the absolute end-effector pose (x, y, z in metres, '
    'quaternion qx, qy, qz, qw, in the pose topic frame) and gripper value the robot reaches at the next '
    'frame; the last frame of an episode repeats its own state (hold).'
)


def continuous_quaternions(quat: np.ndarray) -> np.ndarray:
    """Flip signs so consecutive quaternions (T, 4, xyzw) have a positive dot product, the first with w >= 0.

    q and -q are the same rotation; without this, a learned P_act would see spurious jumps.
    """
    q = np.array(quat, dtype=np.float64, copy=True)
    if q.shape[0] == 0:
        return q
    if q[0, 3] < 0:
        q[0] = -q[0]
    for t in range(1, q.shape[0]):
        if np.dot(q[t], q[t - 1]) < 0:
            q[t] = -q[t]
    return q


def make_actions(ee_pose: np.ndarray, gripper: np.ndarray) -> np.ndarray:
    """(T, 7) poses and (T,) gripper values of one episode -> (T, 8) actions per ACTION_DEFINITION."""
    state = np.concatenate([ee_pose, gripper[:, None]], axis=1).astype(np.float32)
    if state.shape[0] == 0:
        return state
    return np.concatenate([state[1:], state[-1:]], axis=0)
