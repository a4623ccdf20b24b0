"""argparse `type=` checks for numeric options: a bad value is a usage error (exit 2, the option named)
before any model loads, not a traceback from deep inside a rollout."""
from __future__ import annotations

import argparse
import math


def at_least(kind: type, lo: float):
    """A `type=` for an int or float option that must be finite and >= lo."""
    noun = 'an integer' if kind is int else 'a number'

    def parse(text: str):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f'expected {noun}, got {text!r}') from None
        if not math.isfinite(value) or value < lo:
            raise argparse.ArgumentTypeError(f'must be {"a finite number " if kind is float else ""}>= {lo:g}, '
                                             f'got {text}')
        return value
    parse.__name__ = f'{noun} >= {lo:g}'
    return parse


positive_int = at_least(int, 1)
nonneg_int = at_least(int, 0)
nonneg_float = at_least(float, 0.0)
