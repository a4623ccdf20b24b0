"""`rodyn motion-oracle`: what moving the reference could gain on moved objects, from the data alone. A store
with one textured square that slides by a known whole number of pixels per frame: the centroid shift and the
best shift draw it exactly, copy-last-frame does not; a store without motion ties the three."""
from __future__ import annotations

import json

import numpy as np
import pytest

from rodyn_ros.cli import main
from rodyn_ros.data.clip_store import ClipStore
from rodyn_ros.eval import motion_oracle

RES = 32


def sliding_square(frames: int, step: tuple[int, int], rng: np.random.Generator, start=(6, 8), size=6):
    bg = rng.integers(0, 60, size=(RES, RES, 3), dtype=np.uint8)
    tex = rng.integers(120, 255, size=(size, size, 3), dtype=np.uint8)
    rgb = np.repeat(bg[None], frames, 0)
    obj = np.zeros((frames, RES, RES), np.uint8)
    for t in range(frames):
        y, x = start[0] + step[1] * t, start[1] + step[0] * t
        rgb[t, y:y + size, x:x + size] = tex
        obj[t, y:y + size, x:x + size] = 1
    return rgb, obj


def write_store(path, steps, frames=10):
    rng = np.random.default_rng(0)
    store = ClipStore.create(path, (RES, RES), 10.0, tuple(f'a{i}' for i in range(8)), 'test')
    for n, step in enumerate(steps):
        rgb, obj = sliding_square(frames, step, rng)
        arrays = {'rgb': rgb, 'depth': np.ones((frames, RES, RES), np.float32),
                  'robot_mask': np.zeros((frames, RES, RES), np.uint8), 'robot_mask_valid': np.ones(frames, bool),
                  'object_mask': obj, 'object_mask_valid': np.ones(frames, bool),
                  'ee_pose': np.zeros((frames, 7), np.float32), 'gripper': np.zeros(frames, np.float32),
                  'action': np.zeros((frames, 8), np.float32),
                  'timestamp': np.arange(frames, dtype=np.int64) * 10 ** 8,
                  'intrinsics': np.ones((frames, 4), np.float32)}
        store.append_episode(arrays, {'uid': f'ep{n}', 'task': 'slide', 'split': 'val'})
    return path


def test_translate_moves_content_by_the_shift():
    ref = np.zeros((RES, RES, 3), np.uint8)
    ref[10, 12] = 200
    import torch
    out = motion_oracle.translate(torch.from_numpy(ref), torch.tensor([[3.0, -2.0]], dtype=torch.float64))[0]
    assert out[8, 15, 0] == pytest.approx(200) and out[10, 12, 0] == pytest.approx(0)


def test_oracle_draws_a_sliding_object_exactly_and_copy_does_not(tmp_path, capsys):
    data = write_store(tmp_path / 'slide.zarr', [(1, 0), (0, 1), (1, 1)])
    out = tmp_path / 'oracle'
    assert main(['motion-oracle', '--data', str(data), '--max-windows', '3', '--search-px', '8', '--step', '1',
                 '--out', str(out), '--no-progress']) == 0
    rep = json.loads((out / 'report.json').read_text())
    rows = rep['overall']
    copy, cen, best = (rows[n]['psnr_object_moved'] for n in motion_oracle.ROWS)
    # the square moves 1-8 px past its context position: copying it misses; its true shift draws it exactly
    assert copy < 25 and cen == pytest.approx(100.0) and best == pytest.approx(100.0)
    assert rows['centroid shift']['psnr_object_changed'] == pytest.approx(100.0)
    assert rep['moved_frames'] == 3 * 8 and rep['centroid_shift_px']['median'] > 1
    table = capsys.readouterr().out
    assert '| all | copy-last-frame |' in table and (out / 'table.md').read_text() == table


def test_oracle_ties_copy_where_nothing_moves(tmp_path):
    data = write_store(tmp_path / 'still.zarr', [(0, 0)])
    rep = motion_oracle.evaluate_oracle(data, 'val', max_windows=1, search_px=2, step=1, progress=False)
    # no frame moved: no moved-object figure for any row, and no moved frame counted
    assert rep['moved_frames'] == 0
    assert all(not np.isfinite(r['psnr_object_moved']) for r in rep['overall'].values())


def test_oracle_refuses_bad_options_and_missing_stores(tmp_path, capsys):
    data = write_store(tmp_path / 's.zarr', [(1, 0)])
    assert main(['motion-oracle', '--data', str(data), '--step', '0']) == 2
    assert 'step' in capsys.readouterr().err
    assert main(['motion-oracle', '--data', str(tmp_path / 'missing.zarr'), '--no-progress']) == 2
    assert main(['motion-oracle', '--data', str(data), '--horizon', '40', '--no-progress']) == 2
    assert 'no window' in capsys.readouterr().err
