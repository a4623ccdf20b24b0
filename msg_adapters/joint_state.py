"""sensor_msgs/JointState -> the value of one named joint (e.g. the A1's `gripper`)."""
from __future__ import annotations

import math
from typing import Any

from .errors import MessageFormatError

FIELDS = ('position', 'velocity', 'effort')


def joint_value(msg: Any, name: str, field: str = 'position') -> float:
    if field not in FIELDS:
        raise MessageFormatError('field', f'expected one of {FIELDS}, got {field!r}')
    names = list(msg.name)
    if name not in names:
        raise MessageFormatError('name', f'joint {name!r} not in JointState names {names}')
    values = list(getattr(msg, field))
    i = names.index(name)
    if i >= len(values):
        raise MessageFormatError(field, f'{len(values)} values for {len(names)} names; joint {name!r} is '
                                 f'index {i}')
    value = float(values[i])
    if not math.isfinite(value):
        raise MessageFormatError(field, f'joint {name!r} has non-finite {field} {value}')
    return value
