"""Helpers for tests that interrupt a child process with SIGINT (Ctrl-C)."""
import signal


def restore_sigint() -> None:
    """Popen preexec_fn: give the child the default SIGINT disposition. A test run started as a background job
    of a non-interactive shell (`cmd &`, nohup) inherits SIGINT *ignored*, and Python then never raises
    KeyboardInterrupt, so a Ctrl-C test would see the child finish instead of being interrupted."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)
