"""argparse `type=` checks for numeric options: a bad value is a usage error (exit 2, the option named)
before any model loads, not a traceback from deep inside a rollout."""
from __future__ import annotations

import argparse
import math


def int_at_least(lo: int):
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f'expected an integer, got {text!r}') from None
        if value < lo:
            raise argparse.ArgumentTypeError(f'must be >= {lo}, got {value}')
        return value
    parse.__name__ = f'integer >= {lo}'
    return parse


def float_at_least(lo: float):
    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f'expected a number, got {text!r}') from None
        if not math.isfinite(value) or value < lo:
            raise argparse.ArgumentTypeError(f'must be a finite number >= {lo:g}, got {text}')
        return value
    parse.__name__ = f'number >= {lo:g}'
    return parse


positive_int = int_at_least(1)
nonneg_int = int_at_least(0)
nonneg_float = float_at_least(0.0)
