"""The world model in a process of its own (predictor `inference_process: true`).

Why: in one process the executor's callbacks (decoding every 30 Hz camera frame, taking messages off DDS) and
the rollout's thousands of small torch ops share one interpreter lock, and each waits for the other
(bench/RESULTS.md, issue 13: the same rollout ran 31-34% slower beside the callbacks). A child process has its
own interpreter, so the two compete only for CPU time.

The child is started with `spawn` (never `fork`: the parent holds DDS threads), loads the checkpoint itself (and,
with `mask_checkpoint`, the MaskNet: the parent then never imports torch) and serves `LocalRunner.run` over a
duplex pipe. `ProcessRunner(spec, wait=False)` returns as soon as the child is spawned, so the node wires its
topics while the child loads; `wait_ready()` then blocks until the child's 'ready' (with the model's facts).
Messages are pickled tuples; a request and its frames are tens of kB at 64x64.

    parent -> child   ('run', ctx, plan, seed, stream)  |  ('score', ctx, plans, seed)  |  ('close',)
    child -> parent   ('loading', what)  |  ('ready', info)  |  ('masked', seconds)  |  ('step', j, rgb, depth,
                      mask, reward)  |  ('done', rgb, depth, mask, reward)  |  ('scored', rewards)  |
                      ('error', text)

The child ignores SIGINT (a terminal's Ctrl-C reaches the whole process group; the parent closes the child
when it shuts down) and exits when the pipe closes, so it never outlives a parent killed outright. A child
that dies, or sends nothing for `rollout_timeout_s` (hung; it is then killed), is reported by the call it
breaks and started again by the next one.
"""
from __future__ import annotations

import multiprocessing as mp
import os
import signal
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from types import SimpleNamespace
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:      # light on purpose: `rodyn_ros.nodes.launch_predictor` starts the child before numpy loads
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
    passes: int | None = None      # -1: compat's auto rule on the loaded checkpoint
    compiled_decode: bool = False
    nice: int = 0                  # added to the child's scheduling niceness (> 0: the callbacks go first)
    mask_checkpoint: str | None = None   # a MaskNet the child runs on contexts sent without 'robot_mask'


class InferenceProcessError(RuntimeError):
    """The child failed to start, died, or raised while serving a request."""


class ProcessRunner:
    """`LocalRunner.run` in a child process. Start-up (`wait=True`, or `wait_ready()`) blocks until the child has
    loaded the model (and compiled the decode step when asked); `info` then holds what the child reported
    ('pid', 'facts': the model's `compat.ModelFacts` as a dict, 'load_s', 'compile_s', 'compile_failed'), and
    `phase` what it is doing meanwhile. `mask_latency` collects the child's mask extraction times."""

    def __init__(self, spec: RunnerSpec, start_timeout_s: float = 600.0, rollout_timeout_s: float = 120.0,
                 wait: bool = True, early: EarlyChild | None = None):
        from .stats import Latency

        self.spec, self.start_timeout_s, self.rollout_timeout_s = spec, start_timeout_s, rollout_timeout_s
        self.proc = self.conn = None
        self.info: dict[str, Any] = {}
        self.phase = 'not started'
        self.restarts = 0
        self.mask_latency = Latency()
        self._spawn(early)
        if wait:
            self.wait_ready()

    def _spawn(self, early: EarlyChild | None = None) -> None:
        early = early if early is not None and early.alive else EarlyChild()
        early.conn.send(('spec', asdict(self.spec)))
        self.proc, self.conn = early.proc, early.conn
        early.proc = early.conn = None    # ours now
        self.phase = f'starting the inference process (pid {self.proc.pid}, importing torch)'

    def wait_ready(self, say: Callable[[str], None] | None = None) -> dict[str, Any]:
        """Block until the spawned child has loaded the model; its info. `say(phase)` hears each step it
        reports (importing torch, loading ...). InferenceProcessError if it fails or is closed meanwhile."""
        end = time.monotonic() + self.start_timeout_s
        while True:
            conn = self.conn
            try:
                if conn is None or not conn.poll(max(0.0, end - time.monotonic())):
                    self.close()
                    raise InferenceProcessError('the inference process was closed while starting' if conn is None
                                                else f'the inference process did not start within '
                                                f'{self.start_timeout_s:g} s')
            except OSError as exc:      # closed by another thread (shutting down) while polling
                raise InferenceProcessError('the inference process was closed while starting') from exc
            msg = self._recv()
            if msg[0] == 'loading':
                self.phase = f'inference process {self.proc.pid}: {msg[1]}'
                if say is not None:
                    say(self.phase)
                continue
            if msg[0] != 'ready':
                self.close()
                raise InferenceProcessError(f'the inference process failed to start: {msg[1]}')
            self.info = msg[1]
            self.phase = 'ready'
            return self.info

    def _start(self) -> None:
        self._spawn()
        self.wait_ready()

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
        return self._call(('run', ctx, plan, seed, on_step is not None), on_step)

    def score(self, ctx: dict[str, np.ndarray], plans: np.ndarray, seed: int):
        """`LocalRunner.score` in the child: the (K, N, H) rewards of K candidate plans."""
        return self._call(('score', ctx, plans, seed))[0]

    def _call(self, request: tuple, on_step: Callable[..., None] | None = None):
        if not self.alive:        # died during an earlier call (reported there): a fresh child for this one
            self.close()
            self.restarts += 1
            self._start()
        try:
            self.conn.send(request)
        except (BrokenPipeError, OSError) as exc:
            raise InferenceProcessError(f'the inference process is gone ({exc})') from exc
        while True:
            if not self.conn.poll(self.rollout_timeout_s):   # hung, not dead: replace it rather than wait forever
                self.proc.kill()
                self.proc.join(5.0)
                raise InferenceProcessError(f'the inference process sent nothing for {self.rollout_timeout_s:g} s '
                                            '(killed; the next request starts a new one)')
            msg = self._recv()
            if msg[0] == 'masked':
                self.mask_latency.add(msg[1])
            elif msg[0] == 'step':
                on_step(*msg[1:])
            elif msg[0] in ('done', 'scored'):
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


class EarlyChild:
    """An inference process started before its RunnerSpec is known: it imports torch and the model code at
    once (seconds on a small CPU) while the node starts ROS and reads its parameters; `ProcessRunner(...,
    early=)` then sends it the spec. `close()` it when it is not used (it also exits when this process does)."""

    def __init__(self):
        ctx = mp.get_context('spawn')
        self.conn, child = ctx.Pipe(duplex=True)
        self.proc = ctx.Process(target=_child_main, args=(child,), name='rodyn-inference', daemon=True)
        main = sys.modules.get('__main__')
        hidden = {k: main.__dict__.pop(k) for k in ('__spec__', '__file__') if main is not None and k in main.__dict__}
        try:   # spawn re-imports the parent's __main__ in the child (the node, rclpy ...): it needs none of it
            if main is not None:
                main.__spec__ = None
            self.proc.start()
        finally:
            if main is not None:
                main.__dict__.update(hidden)
                if '__spec__' not in hidden:
                    del main.__spec__
        child.close()            # ours: the parent's pipe end then sees EOF when the child exits

    @property
    def alive(self) -> bool:
        return self.proc is not None and self.proc.is_alive()

    def close(self) -> None:
        if self.conn is not None:
            self.conn.close()     # the child, waiting for its spec, sees EOF and exits
        if self.proc is not None:
            self.proc.join(5.0)
            if self.proc.is_alive():
                self.proc.terminate()
        self.proc = self.conn = None


def _child_main(conn) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    t = time.perf_counter()
    import torch  # noqa: F401 - the slow imports first, before the spec arrives

    from ..model import checkpoint_kinds  # noqa: F401
    from . import predictor_core  # noqa: F401
    try:
        msg = conn.recv()
    except (EOFError, OSError):
        return                   # not used: the parent closed it or is gone
    spec = msg[1]
    # The parent may stop while the model loads (Ctrl-C before the first rollout): its pipe end is then
    # closed, and the child ends quietly instead of printing a BrokenPipeError traceback into the node's log.
    try:
        conn.send(('loading', f'torch imported in {time.perf_counter() - t:.1f} s; loading the world model '
                              f'{spec["checkpoint"]}'))
        try:
            runner, info = _build(RunnerSpec(**spec), lambda what: conn.send(('loading', what)))
        except (EOFError, ConnectionError):   # BrokenPipeError among them
            raise
        except Exception as exc:  # noqa: BLE001 - every start-up failure goes back to the parent as text
            conn.send(('error', f'{type(exc).__name__}: {exc}'))
            return
        conn.send(('ready', info))
    except (EOFError, ConnectionError):   # BrokenPipeError among them
        return
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):
            return               # the parent is gone
        if msg[0] == 'close':
            return
        try:
            runner.on_masks = lambda seconds: conn.send(('masked', seconds))
            if msg[0] == 'score':
                _, ctx, plans, seed = msg
                conn.send(('scored', runner.score(ctx, plans, seed)))
                continue
            _, ctx, plan, seed, stream = msg
            send_step = (lambda *step: conn.send(('step', *step))) if stream else None
            conn.send(('done', *runner.run(ctx, plan, seed, send_step)))
        except (BrokenPipeError, EOFError, OSError):
            return               # the parent closed the pipe mid-rollout (shutting down)
        except Exception as exc:  # noqa: BLE001 - a failed rollout is the parent's to count and log
            try:
                conn.send(('error', f'{type(exc).__name__}: {exc}'))
            except OSError:
                return


def _build(spec: RunnerSpec, say: Callable[[str], None]):
    t = time.perf_counter()
    if spec.nice:
        os.nice(spec.nice)
    import torch

    from ..model.checkpoint_kinds import load_mask_net, load_world_model
    from ..runtime import keep_freed_memory
    from .compat import ModelFacts, decode_passes
    from .predictor_core import LocalRunner

    keep_freed_memory()
    if spec.torch_threads > 0:
        torch.set_num_threads(spec.torch_threads)
    model = load_world_model(spec.checkpoint, spec.device)
    masks = None
    if spec.mask_checkpoint:
        say(f'loading the MaskNet {spec.mask_checkpoint}')
        masks = load_mask_net(spec.mask_checkpoint, spec.device)
    facts = ModelFacts.of(model, spec.checkpoint)
    if spec.passes == -1:
        spec = replace(spec, passes=decode_passes(SimpleNamespace(decode_passes=-1), facts))
    info: dict[str, Any] = {'pid': mp.current_process().pid, 'facts': asdict(facts), 'passes': spec.passes,
                            'load_s': time.perf_counter() - t}
    if spec.compiled_decode:
        from ..model import fast_decode
        say('compiling the decode step')
        t = time.perf_counter()
        fast_decode.warm_up(model, spec.samples, passes=spec.passes)
        info['compile_s'] = time.perf_counter() - t
        info['compile_failed'] = fast_decode.get_decoder(model).failed
    return LocalRunner(model, spec.samples, spec.temperature, spec.top_k, spec.passes, mask_net=masks,
                       device=spec.device), info
