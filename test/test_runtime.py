"""runtime.keep_freed_memory: glibc's malloc told to keep freed tensor memory, once per process, and left alone
where the user asked (RODYN_MALLOC_TUNING=0, their own MALLOC_* variables)."""
from __future__ import annotations

import os
import platform
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PROBE = ('import ctypes, torch\n'
         'from rodyn_ros.runtime import keep_freed_memory\n'
         'print(keep_freed_memory(), keep_freed_memory())\n'
         'x = torch.ones(16, 32, 64, 64); y = torch.nn.functional.silu(x); print(float(y.sum()) > 0)\n')


def _probe(**env: str) -> list[str]:
    base = {k: v for k, v in os.environ.items() if not k.startswith(('MALLOC_', 'RODYN_MALLOC'))}
    done = subprocess.run([sys.executable, '-c', PROBE], env={**base, 'PYTHONPATH': str(REPO), **env},
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    return done.stdout.split()


@pytest.mark.skipif(platform.system() != 'Linux' or platform.libc_ver()[0] != 'glibc', reason='glibc only')
def test_allocator_tuning_applies_once_and_yields_to_the_user():
    assert _probe() == ['True', 'True', 'True']
    assert _probe(RODYN_MALLOC_TUNING='0') == ['False', 'False', 'True']
    assert _probe(MALLOC_TRIM_THRESHOLD_='1000000') == ['False', 'False', 'True']
    assert _probe(MALLOC_MMAP_THRESHOLD_='1000000') == ['False', 'False', 'True']
