"""Does a world-model checkpoint fit the predictor's parameters? Checked once at start-up; every mismatch is
an `IncompatibleCheckpoint` that says what the checkpoint has, what the node was asked for, and what to change.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from .params import ACTION_SPACES, PredictorParams


class IncompatibleCheckpoint(ValueError):
    """The configuration and the checkpoint do not fit; the node cannot start."""


@dataclass(frozen=True)
class ModelFacts:
    """What the node needs to know about a loaded world model."""
    name: str                               # the checkpoint prefix, for messages
    resolution: int                         # the tokenizer's frame size
    max_future_frames: int
    context_frames: int
    data_info: dict[str, Any] = field(default_factory=dict)   # rate_hz, resolution, action_names of the data
    parallel_decoding: bool = False         # trained with the query stream: decode_passes > 0 allowed
    dynamics_tokens: int = 16               # tokens per imagined frame (the most decode_passes can be)
    reward_head: bool = False               # predicts rewards: candidate plans can be scored

    @classmethod
    def of(cls, model: Any, name: str) -> ModelFacts:
        tc = model.transformer.cfg
        return cls(name, int(model.tokenizer.cfg.resolution), int(tc.max_future_frames),
                   int(model.context_frames), dict(getattr(model, 'data_info', {}) or {}),
                   bool(tc.parallel_decoding), int(tc.dynamics_tokens), bool(tc.reward_head))


def frame_dt_s(facts: ModelFacts) -> float:
    """Seconds between the model's frames: 1 / the training data's rate (which must be known and positive)."""
    rate = facts.data_info.get('rate_hz')
    if isinstance(rate, bool) or not isinstance(rate, (int, float)) or not rate > 0:
        raise IncompatibleCheckpoint(f'checkpoint {facts.name}: its data rate_hz is {rate!r}, expected a number > 0 '
                                     '(the frame rate of the training data, which spaces the context frames)')
    return 1.0 / float(rate)


AUTO_PASSES = 1   # decode_passes -1 on a parallel-decoding checkpoint (bench/RESULTS.md, issue 13: quality and speed)


def decode_passes(params: PredictorParams, facts: ModelFacts) -> int | None:
    """The passes per frame the node decodes with (None: token by token); `check` has validated the value."""
    if params.decode_passes < 0:
        return AUTO_PASSES if facts.parallel_decoding and facts.dynamics_tokens >= AUTO_PASSES else None
    return params.decode_passes or None


def check(params: PredictorParams, facts: ModelFacts) -> None:
    """Raise IncompatibleCheckpoint on the first mismatch between the checkpoint and the parameters."""
    res = facts.resolution
    if res != params.resolution:
        raise IncompatibleCheckpoint(
            f'checkpoint {facts.name} predicts {res}x{res} frames but resolution={params.resolution}; '
            f'set -p resolution:={res} or use another checkpoint')
    data_res = facts.data_info.get('resolution')
    if data_res is not None and [int(v) for v in data_res] != [res, res]:
        raise IncompatibleCheckpoint(f'checkpoint {facts.name}: trained on {data_res} frames but its tokenizer '
                                     f'predicts {res}x{res}')
    frame_dt_s(facts)
    names = facts.data_info.get('action_names')
    want = ACTION_SPACES[params.action_space]
    if names is not None and list(names) != want:
        raise IncompatibleCheckpoint(f'checkpoint {facts.name} was trained on actions {list(names)}, the node '
                                     f'expects {params.action_space} = {want}')
    if not 1 <= params.horizon <= facts.max_future_frames:
        raise IncompatibleCheckpoint(
            f'horizon={params.horizon} is outside 1..{facts.max_future_frames}, the checkpoint max_future_frames '
            f'(what {facts.name} was trained to imagine); set -p horizon:=<1..{facts.max_future_frames}>')
    if params.decode_passes > 0 and not facts.parallel_decoding:
        raise IncompatibleCheckpoint(
            f'decode_passes={params.decode_passes} needs a checkpoint trained with parallel_decoding; {facts.name} '
            'decodes token by token: set -p decode_passes:=0')
    if params.decode_passes > facts.dynamics_tokens:
        raise IncompatibleCheckpoint(f'decode_passes={params.decode_passes} exceeds the {facts.dynamics_tokens} '
                                     f'tokens per frame of {facts.name}')
