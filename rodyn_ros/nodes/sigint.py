"""Ctrl-C for a node's main(): the first one is an orderly shutdown, a second one interrupts.

rclpy's own SIGINT handler shuts the contexts down (spin then raises ExternalShutdownException at a safe point),
and it chains to the handler that was installed before `rclpy.init`. With Python's default one, that chain also
raises KeyboardInterrupt in the main thread, at whatever bytecode runs then: inside pybind11's argument
conversion of `take_message` it surfaces as "RuntimeError: Unable to convert call argument", inside
`rclpy.task.Task.__init__` it leaves a half-built Task whose `__del__` prints a traceback. Neither is a
shutdown the caller can tell from a crash. Installed before `rclpy.init`, the handler here lets the first
Ctrl-C be rclpy's shutdown alone; a second one (the user insisting while a worker finishes) raises
KeyboardInterrupt as usual, and so does any Ctrl-C while rclpy's handler is not installed (before init,
after shutdown), when nothing else would stop the process.
"""
from __future__ import annotations

import signal
import threading
from collections.abc import Iterator
from contextlib import contextmanager

from rclpy.signals import SignalHandlerOptions, get_current_signal_handlers_options


def rclpy_handles_sigint() -> bool:
    return get_current_signal_handlers_options() in (SignalHandlerOptions.ALL, SignalHandlerOptions.SIGINT)


class OrderlySigint:
    """The SIGINT handler; `count` is how many Ctrl-C it has seen."""

    def __init__(self) -> None:
        self.count = 0

    def __call__(self, signum, frame) -> None:
        self.count += 1
        if self.count > 1 or not rclpy_handles_sigint():
            raise KeyboardInterrupt


@contextmanager
def orderly_sigint() -> Iterator[OrderlySigint | None]:
    """Enter before `rclpy.init`; the handler that was there before is back on exit. Only the main thread can
    own a signal handler: elsewhere (a node's main run from a test's thread) this does nothing, yields None."""
    if threading.current_thread() is not threading.main_thread():
        yield None
        return
    handler = OrderlySigint()
    previous = signal.signal(signal.SIGINT, handler)
    try:
        yield handler
    finally:
        signal.signal(signal.SIGINT, previous)
