"""Sane ranges for the model configs (TokenizerConfig, TransformerConfig, MaskNetConfig).

A config comes from YAML or from a checkpoint's JSON sidecar, which anyone can edit; the `__post_init__` of
each config checks its values against these bounds before any module is built, so a typo or a tampered
sidecar is a clear `ValueError` (a `CheckpointError` when loading a checkpoint) instead of a ZeroDivisionError,
an OverflowError or an attempt to allocate tens of gigabytes. The bounds are far above anything this project
trains (the GPU configs use width 512, 12 layers, 8192 codes) and only exclude nonsense.
"""
from __future__ import annotations

import math

MAX_WIDTH = 4096            # channels of a transformer / tokenizer trunk
MAX_LAYERS = 64             # depth of any stack of blocks
MAX_HEADS = 256
MAX_MLP_RATIO = 16.0        # SwiGLU hidden = width * mlp_ratio
MAX_RESOLUTION = 1024       # square model resolution in pixels
MAX_CODEBOOK = 65536        # codes per VQ codebook (also the transformer's vocabularies)
MAX_CODE_DIM = 1024
MAX_TOKENS = 16384          # tokens per frame
MAX_FRAMES = 256            # context frames, future frames
MAX_SEQUENCE = 65536        # transformer max_len (context + future tokens and slots)
MAX_ACTION_DIM = 256
MAX_CHANNELS = 1024         # conv channels (refinement, mask net)
MAX_ABS_VALUE = 1e6         # normalisation constants (depth mean / std, action mean / std, reward scale)
MIN_DATA_RATE_HZ = 0.01     # a world model's frame rate (sidecar data.rate_hz): frames 100 s apart at most
MAX_DATA_RATE_HZ = 1000.0   # as bag2dataset's MAX_RATE_HZ


def check_int(name: str, value: object, lo: int, hi: int) -> None:
    """`value` is an int (not a bool) in [lo, hi], else ValueError naming `name`."""
    if isinstance(value, bool) or not isinstance(value, int):
        raise ValueError(f'{name} must be an integer, got {value!r}')
    if not lo <= value <= hi:
        raise ValueError(f'{name} must be in [{lo}, {hi}], got {value}')


def check_float(name: str, value: object, lo: float, hi: float, lo_open: bool = False) -> None:
    """`value` is a finite number in [lo, hi] ((lo, hi] with lo_open), else ValueError naming `name`."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ValueError(f'{name} must be a number, got {value!r}')
    v = float(value)
    if not math.isfinite(v) or v > hi or v < lo or (lo_open and v == lo):
        raise ValueError(f'{name} must be a finite number in {"(" if lo_open else "["}{lo:g}, {hi:g}], got {value!r}')


def check_floats(name: str, values: object, lo: float, hi: float, lo_open: bool = False) -> None:
    if not isinstance(values, (list, tuple)):
        raise ValueError(f'{name} must be a list of numbers, got {values!r}')
    for i, v in enumerate(values):
        check_float(f'{name}[{i}]', v, lo, hi, lo_open)


def check_data_info(info: object) -> dict:
    """The `data` entry of a world-model sidecar (what the model was trained on), before anything derives a
    rate, a frame spacing or a size from it: rate_hz a finite number in [MIN_DATA_RATE_HZ, MAX_DATA_RATE_HZ],
    resolution [width, height] in [1, MAX_RESOLUTION], action_names at most MAX_ACTION_DIM strings. Every key is
    optional (older checkpoints lack some); ValueError naming the key otherwise."""
    if not isinstance(info, dict):
        raise ValueError(f'config "data" must be a mapping, got {type(info).__name__}')
    if info.get('rate_hz') is not None:
        check_float('data.rate_hz', info['rate_hz'], MIN_DATA_RATE_HZ, MAX_DATA_RATE_HZ)
    if info.get('resolution') is not None:
        res = info['resolution']
        if not isinstance(res, (list, tuple)) or len(res) != 2:
            raise ValueError(f'data.resolution must be [width, height], got {res!r}')
        for i, v in enumerate(res):
            check_int(f'data.resolution[{i}]', v, 1, MAX_RESOLUTION)
    if info.get('action_names') is not None:
        names = info['action_names']
        if (not isinstance(names, (list, tuple)) or len(names) > MAX_ACTION_DIM
                or not all(isinstance(n, str) and len(n) <= 256 for n in names)):
            raise ValueError(f'data.action_names must be a list of at most {MAX_ACTION_DIM} names, got '
                             f'{str(names)[:80]}')
    return info
