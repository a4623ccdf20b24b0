"""Duck-typed helpers shared by the adapters: rclpy and rosbags messages differ in how byte arrays look."""
from __future__ import annotations

import array
from typing import Any

import numpy as np


def as_uint8(data: Any) -> np.ndarray:
    """A uint8[] message field (rclpy array.array / bytes, rosbags np.ndarray) as a 1-D uint8 view."""
    if isinstance(data, np.ndarray):
        return data.reshape(-1).view(np.uint8) if data.dtype != np.uint8 else data.reshape(-1)
    return np.frombuffer(memoryview(data), dtype=np.uint8)


def is_rclpy_class(msg_cls: type) -> bool:
    """rclpy generated classes carry `_fields_and_field_types`; rosbags classes are dataclasses."""
    return hasattr(msg_cls, '_fields_and_field_types')


def uint8_field(msg_cls: type, buf: bytes | np.ndarray) -> Any:
    """A value for a uint8[] field that `msg_cls` accepts cheaply (array.array skips rclpy's per-item check)."""
    if is_rclpy_class(msg_cls):
        return array.array('B', buf.tobytes() if isinstance(buf, np.ndarray) else buf)
    return np.frombuffer(buf, dtype=np.uint8).copy() if not isinstance(buf, np.ndarray) else buf.reshape(-1)


def float_array_field(msg_cls: type, values: Any) -> Any:
    """A value for a float64[] / float64[N] field in the style `msg_cls` expects."""
    arr = np.asarray(values, dtype=np.float64).reshape(-1)
    return arr if not is_rclpy_class(msg_cls) else arr.copy()


def stamp_to_ns(stamp: Any) -> int:
    """builtin_interfaces/Time (sec, nanosec) as integer nanoseconds."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def make_header(header_cls: type, time_cls: type, stamp_ns: int, frame_id: str) -> Any:
    """A std_msgs/Header of either flavour for builders (both flavours accept keyword construction)."""
    sec, nanosec = divmod(int(stamp_ns), 1_000_000_000)
    return header_cls(stamp=time_cls(sec=sec, nanosec=nanosec), frame_id=frame_id)
