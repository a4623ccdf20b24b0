"""Helpers for tests that interrupt a child process with SIGINT (Ctrl-C)."""
import signal
import subprocess
import threading
import time


def restore_sigint() -> None:
    """Popen preexec_fn: give the child the default SIGINT disposition. A test run started as a background job
    of a non-interactive shell (`cmd &`, nohup) inherits SIGINT *ignored*, and Python then never raises
    KeyboardInterrupt, so a Ctrl-C test would see the child finish instead of being interrupted."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def interrupt_after(proc: subprocess.Popen, needle: str, then_s: float, timeout_s: float = 90.0) -> str:
    """Read `proc`'s output (text, stderr merged) until a line holds `needle` (start-up may be slow on a loaded
    machine), let it run `then_s` more seconds, check it is still running, send SIGINT, wait for it to exit
    and return everything it printed. A process that exits early fails the test with its output."""
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(iter(proc.stdout.readline, '')), daemon=True)
    reader.start()
    try:
        end = time.time() + timeout_s
        while time.time() < end and not any(needle in ln for ln in lines):
            assert proc.poll() is None, ''.join(lines)
            time.sleep(0.1)
        time.sleep(then_s)
        assert proc.poll() is None, ''.join(lines)
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        reader.join(timeout=5)
    return ''.join(lines)
