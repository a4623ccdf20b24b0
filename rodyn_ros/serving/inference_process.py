"""The world model in a process of its own (predictor `inference_process: true`).

Why: in one process the executor's callbacks (decoding every 30 Hz camera frame, taking messages off DDS) and
the rollout's thousands of small torch ops share one interpreter lock, and each waits for the other
(bench/RESULTS.md, issue 13: the same rollout ran 31-34% slower beside the callbacks). A child process has its
own interpreter, so the two compete only for CPU time.

The child is started with `spawn` (never `fork`: the parent holds DDS and torch threads), loads the checkpoint
itself and serves `LocalRunner.run` over a duplex pipe. Messages are pickled tuples; a request and its frames
are tens of kB at 64x64.

    parent -> child   ('run', ctx, plan, seed, stream)  |  ('close',)
    child -> parent   ('ready', info)  |  ('step', j, rgb, depth, mask, reward)  |  ('done', rgb, depth, mask,
                      reward)  |  ('error', text)

The child ignores SIGINT (a terminal's Ctrl-C reaches the whole process group; the parent closes the child
when it shuts down) and exits when the pipe closes, so it never outlives a parent killed outright. A child
that dies, or sends nothing for `rollout_timeout_s` (hung; it is then killed), is reported by the call it
breaks and started again by the next one.
"""
from __future__ import annotations

import multiprocessing as mp
import os
import signal
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np


@dataclass(frozen=True)
class RunnerSpec:
    """What the child needs to build its LocalRunner (plain values: it crosses the process boundary)."""
    checkpoint: str
    device: str = 'cpu'
    torch_threads: int = 1         # 0 = torch's default
    samples: int = 1
    temperature: float = 1.0
    top_k: int | None = 100
    passes: int | None = None
    compiled_decode: bool = False
    nice: int = 0                  # added to the child's scheduling niceness (> 0: the callbacks go first)


class InferenceProcessError(RuntimeError):
    """The child failed to start, died, or raised while serving a request."""


class ProcessRunner:
    """`LocalRunner.run` in a child process. Start-up blocks until the child has loaded the model (and compiled
    the decode step when asked); `info` then holds what the child reported ('compile_s', 'compile_failed')."""

    def __init__(self, spec: RunnerSpec, start_timeout_s: float = 600.0, rollout_timeout_s: float = 120.0):
        self.spec, self.start_timeout_s, self.rollout_timeout_s = spec, start_timeout_s, rollout_timeout_s
        self.proc = self.conn = None
        self.info: dict[str, Any] = {}
        self.restarts = 0
        self._start()

    def _start(self) -> None:
        ctx = mp.get_context('spawn')
        parent, child = ctx.Pipe(duplex=True)
        proc = ctx.Process(target=_child_main, args=(child, asdict(self.spec)), name='rodyn-inference', daemon=True)
        proc.start()
        child.close()            # ours: the parent's pipe end then sees EOF when the child exits
        self.proc, self.conn = proc, parent
        if not parent.poll(self.start_timeout_s):
            self.close()
            raise InferenceProcessError(f'the inference process did not start within {self.start_timeout_s:g} s')
        msg = self._recv()
        if msg[0] != 'ready':
            self.close()
            raise InferenceProcessError(f'the inference process failed to start: {msg[1]}')
        self.info = msg[1]

    def _recv(self) -> tuple:
        try:
            return self.conn.recv()
        except (EOFError, OSError) as exc:
            code = None
            if self.proc is not None:
                self.proc.join(timeout=1.0)
                code = self.proc.exitcode
            raise InferenceProcessError(f'the inference process exited (exit code {code})') from exc

    @property
    def alive(self) -> bool:
        return self.proc is not None and self.proc.is_alive()

    def run(self, ctx: dict[str, np.ndarray], plan: np.ndarray, seed: int,
            on_step: Callable[..., None] | None = None):
        if not self.alive:        # died during an earlier call (reported there): a fresh child for this one
            self.close()
            self.restarts += 1
            self._start()
        try:
            self.conn.send(('run', ctx, plan, seed, on_step is not None))
        except (BrokenPipeError, OSError) as exc:
            raise InferenceProcessError(f'the inference process is gone ({exc})') from exc
        while True:
            if not self.conn.poll(self.rollout_timeout_s):   # hung, not dead: replace it rather than wait forever
                self.proc.kill()
                self.proc.join(5.0)
                raise InferenceProcessError(f'the inference process sent nothing for {self.rollout_timeout_s:g} s '
                                            '(killed; the next request starts a new one)')
            msg = self._recv()
            if msg[0] == 'step':
                on_step(*msg[1:])
            elif msg[0] == 'done':
                return msg[1:]
            else:
                raise InferenceProcessError(f'rollout failed in the inference process: {msg[1]}')

    def close(self, timeout_s: float = 5.0) -> None:
        proc, conn = self.proc, self.conn
        self.proc = self.conn = None
        if conn is not None:
            try:
                conn.send(('close',))
            except (BrokenPipeError, OSError):
                pass
            conn.close()
        if proc is not None:
            proc.join(timeout_s)
            if proc.is_alive():
                proc.terminate()
                proc.join(timeout_s)


def _child_main(conn, spec: dict[str, Any]) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        runner, info = _build(RunnerSpec(**spec))
    except Exception as exc:  # noqa: BLE001 - every start-up failure goes back to the parent as text
        conn.send(('error', f'{type(exc).__name__}: {exc}'))
        return
    conn.send(('ready', info))
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):
            return               # the parent is gone
        if msg[0] == 'close':
            return
        _, ctx, plan, seed, stream = msg
        try:
            send_step = (lambda *step: conn.send(('step', *step))) if stream else None
            conn.send(('done', *runner.run(ctx, plan, seed, send_step)))
        except (BrokenPipeError, EOFError, OSError):
            return               # the parent closed the pipe mid-rollout (shutting down)
        except Exception as exc:  # noqa: BLE001 - a failed rollout is the parent's to count and log
            try:
                conn.send(('error', f'{type(exc).__name__}: {exc}'))
            except OSError:
                return


def _build(spec: RunnerSpec):
    import torch

    from ..model.checkpoint_kinds import load_world_model
    from .predictor_core import LocalRunner

    if spec.nice:
        os.nice(spec.nice)
    if spec.torch_threads > 0:
        torch.set_num_threads(spec.torch_threads)
    model = load_world_model(spec.checkpoint, spec.device)
    info: dict[str, Any] = {'pid': mp.current_process().pid}
    if spec.compiled_decode:
        from ..model import fast_decode
        t = time.perf_counter()
        fast_decode.warm_up(model, spec.samples, passes=spec.passes)
        info['compile_s'] = time.perf_counter() - t
        info['compile_failed'] = fast_decode.get_decoder(model).failed
    return LocalRunner(model, spec.samples, spec.temperature, spec.top_k, spec.passes), info
