"""When a rollout request is made and when it is still worth serving: staleness of the inputs, enough history
at the model's frame interval, the age of the plan and the `no_plan` rule, the age of a queued request.

Pure functions of message times and the node clock (integer nanoseconds); a refusal is a `Skip` whose reason
is the key counted under `dropped: ...` in /diagnostics.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..conventions import NS
from .history import ContextHistory, Observation
from .plan import fit_horizon, hold_plan

NO_OBSERVATION = 'no synchronized observation yet'
STALE = 'stale observations'
NO_HISTORY = 'not enough history'
NO_PLAN = 'no plan (no_plan: skip)'
SUPERSEDED = 'superseded by a newer request'
SYNC_NAMES = {'gripper': 'joint_state'}     # synchronizer stream -> the input it comes from
TOO_OLD = 'request too old when served'


@dataclass
class Request:
    context: list[Observation]
    plan: np.ndarray          # (horizon, 8)
    created_ns: int
    frame_id: str
    reason: str               # what asked for it: 'timer' | 'plan'
    future_joints: tuple | None = None   # (names, (horizon, n)) where the plan was given in joint space


@dataclass(frozen=True)
class Skip:
    reason: str               # counted under `dropped: <reason>`
    detail: str = ''          # a line for the log, when worth one


@dataclass(frozen=True)
class TimedPlan:
    plan: np.ndarray
    received_ns: int          # node clock when it arrived
    joints: tuple | None = None   # (names, (H, n) positions) of a joint-space plan at the frame times


@dataclass(frozen=True)
class RequestGate:
    context_frames: int
    frame_dt_s: float
    horizon: int
    max_obs_age_s: float
    max_plan_age_s: float
    max_request_age_s: float
    no_plan: str = 'hold'     # hold | skip

    def request(self, now_ns: int, history: ContextHistory, plan: TimedPlan | None, reason: str) -> Request | Skip:
        """A request for the newest context, or why none is made."""
        latest = history.latest
        if latest is None:
            return Skip(NO_OBSERVATION)
        age_ns = now_ns - latest.stamp
        if age_ns > self.max_obs_age_s * NS:
            return Skip(STALE, f'newest synchronized observation is {age_ns / NS:.2f} s old: no rollout')
        ctx = history.context(self.context_frames, self.frame_dt_s)
        if ctx is None:
            return Skip(NO_HISTORY)
        actions, joints = None, None
        if plan is not None and now_ns - plan.received_ns <= self.max_plan_age_s * NS:
            actions = plan.plan
            if plan.joints is not None:
                joints = (plan.joints[0], fit_horizon(plan.joints[1], self.horizon))
        if actions is None:
            if self.no_plan == 'skip':
                return Skip(NO_PLAN)
            actions = hold_plan(latest.ee_pose, latest.gripper, self.horizon)
        return Request(ctx, fit_horizon(actions, self.horizon), now_ns, latest.frame_id, reason, joints)

    def still_fresh(self, req: Request, now_ns: int) -> bool:
        """False when the request waited longer than `max_request_age_s` (drop it, reason TOO_OLD)."""
        return now_ns - req.created_ns <= self.max_request_age_s * NS


def stale_detail(head: str, arrival_age_s: dict[str, float | None], max_age_s: float,
                 sync_dropped: dict[str, int]) -> str:
    """Why observations are stale, naming the stream: those that stopped arriving (seconds since their last
    message, or never), else -- every stream arrives -- that their stamps do not meet (the synchronizer's
    drop reasons), so the colour frames find no partners."""
    late = [f'{name} ({"never received" if age is None else f"last message {age:.1f} s ago"})'
            for name, age in arrival_age_s.items() if age is None or age > max_age_s]
    if late and len(late) == len(arrival_age_s):
        return f'{head}: no input arrives (every stream stopped: {", ".join(late)})'
    if late:
        return f'{head}: missing or late: {", ".join(late)}'
    if sync_dropped:
        reasons = ', '.join(f'{k.replace("no gripper", "no joint_state")} x{n}' for k, n in sync_dropped.items())
        return f'{head}: every input arrives, but their stamps do not match: frames dropped ({reasons})'
    return f'{head}: every input arrives, but stamped {max_age_s:g} s or more behind the node clock'
