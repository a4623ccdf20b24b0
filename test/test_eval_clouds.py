"""`rodyn eval-clouds`: whole imagined episodes as DP3 point clouds, scored per task against the real object and
robot points (a tiny world model on the sample store; ~30 s)."""
from __future__ import annotations

import json

import numpy as np
from sample_paths import SAMPLE_DATASET
from tiny_models import write_tiny_checkpoints

from rodyn_ros.cli import main
from rodyn_ros.data.clip_dataset import episode_splits
from rodyn_ros.data.clip_store import ClipStore


def test_eval_clouds_scores_whole_imagined_episodes_per_task_and_resumes(tmp_path, capsys):
    wm = write_tiny_checkpoints(tmp_path / 'models')[0]
    out = tmp_path / 'clouds'
    args = ['eval-clouds', '--checkpoint', str(wm), '--data', str(SAMPLE_DATASET), '--split', 'val', '--out',
            str(out), '--max-frames', '60', '--no-progress']
    assert main(args) == 0
    res = json.loads((out / 'results.json').read_text())
    store = ClipStore(SAMPLE_DATASET)
    val = episode_splits(store, 0.1)['val']
    assert res['episodes'] == len(val) and set(res['tasks']) == {store.episodes[i]['task'] for i in val}
    assert 0 < res['frames'] <= 60 and sum(t['frames'] for t in res['tasks'].values()) == res['frames']
    for r in (res, *res['tasks'].values()):
        for part in ('object', 'robot'):
            kept, ceiling = r[f'{part}_points_kept'], r[f'{part}_points_kept_by_real_cloud']
            assert kept is None or 0.0 <= kept <= 1.0
            assert ceiling is None or 0.0 < ceiling <= 1.0
    # the real cloud's own coverage is the ceiling: an untrained tiny model's clouds keep less of the robot
    assert res['robot_points_kept'] < res['robot_points_kept_by_real_cloud']
    assert res['real_to_imagined_m'] > 0
    table = capsys.readouterr().out
    assert 'object kept' in table and '| all |' in table and (out / 'table.md').read_text().strip() in table
    before = {p.name: p.stat().st_mtime_ns for p in (out / 'dp3_real.zarr', out / 'dp3_imagined.zarr')}
    assert main(args) == 0          # a rerun resumes: nothing imagined or exported again, the same figures
    assert {p.name: p.stat().st_mtime_ns for p in (out / 'dp3_real.zarr', out / 'dp3_imagined.zarr')} == before
    again = json.loads((out / 'results.json').read_text())
    assert np.isclose(again['object_points_kept'] or 0, res['object_points_kept'] or 0)
    assert res['slide'] == 'imagined' and json.loads((out / 'settings.json').read_text())['slide'] == 'imagined'
    # a rerun with other settings would mix its episodes into the store the exports were made from: refused
    assert main([*args, '--slide', 'anchored']) == 2
    assert 'other settings (slide)' in capsys.readouterr().err
    assert ClipStore(out / 'imagined.zarr').n_episodes == res['episodes']
