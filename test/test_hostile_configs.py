"""Hostile YAML (alias bombs, deep nesting) in --config, --set and a bag's metadata.yaml: refused quickly, one line."""
from __future__ import annotations

import os
import resource
import subprocess
import sys

import pytest
import yaml
from sample_paths import REPO, SAMPLE_DATASET

from rodyn_ros.cli import main
from rodyn_ros.config import MAX_YAML_DEPTH, ConfigError, parse_yaml
from rodyn_ros.data.bag_source import BagError, _bag_info
from rodyn_ros.train.engine import parse_overrides


def alias_bomb(levels: int = 9) -> str:
    """A list whose first element expands to 9**levels integers through aliases: under a known key (synthesize's
    `episodes`, a list of integers) the type error's repr of that element alone would take minutes and GBs."""
    parts = ['[[&a0 0']
    for i in range(1, levels + 1):
        parts.append(f', &a{i} [' + ', '.join([f'*a{i - 1}'] * 9) + ']')
    return ''.join(parts) + ']]'


def deep(n: int = 100_000) -> str:
    return '[' * n + ']' * n


def _limit_memory() -> None:   # the child must not eat the machine if the bomb goes off
    resource.setrlimit(resource.RLIMIT_AS, (3 << 30, 3 << 30))


def test_alias_bomb_in_a_config_is_refused_quickly(tmp_path):
    cfg = tmp_path / 'bomb.yaml'
    cfg.write_text(f'episodes: {alias_bomb()}\n')
    env = {**os.environ, 'OMP_NUM_THREADS': '1', 'PYTHONPATH': str(REPO)}
    proc = subprocess.run([sys.executable, '-m', 'rodyn_ros.cli', 'synthesize', '--config', str(cfg), '--data',
                           str(SAMPLE_DATASET), '--out', str(tmp_path / 'out.zarr')],
                          env=env, cwd=REPO, capture_output=True, text=True, timeout=120, preexec_fn=_limit_memory)
    assert proc.returncode == 2, proc.stderr[-2000:]
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and 'YAML expands to more than 100,000 values' in lines[0], proc.stderr[-2000:]
    assert str(cfg) in lines[0] and not (tmp_path / 'out.zarr').exists()


def test_deeply_nested_config_is_refused_with_one_line(tmp_path, capsys):
    cfg = tmp_path / 'deep.yaml'
    cfg.write_text(f'episodes: {deep()}\n')
    assert main(['synthesize', '--config', str(cfg), '--data', str(SAMPLE_DATASET), '--out',
                 str(tmp_path / 'out.zarr')]) == 2
    err = capsys.readouterr().err
    assert err.count('\n') == 1 and f'YAML nested deeper than {MAX_YAML_DEPTH} levels (line 1)' in err, err


def test_the_limits_hold_for_set_values_and_bag_metadata(tmp_path):
    with pytest.raises(ConfigError, match='--set train.steps: YAML expands to more than'):
        parse_overrides([f'train.steps={alias_bomb()}'])
    with pytest.raises(ConfigError, match='--set model.width: YAML nested deeper'):
        parse_overrides([f'model.width={deep()}'])
    with pytest.raises(ConfigError, match='not YAML'):
        parse_overrides(['model.width=[1, 2'])
    bag = tmp_path / 'bag'
    bag.mkdir()
    (bag / 'metadata.yaml').write_text(f'rosbag2_bagfile_information: {{files: {alias_bomb()}}}\n')
    with pytest.raises(BagError, match='metadata.yaml: YAML expands to more than'):
        _bag_info(bag)
    (bag / 'metadata.yaml').write_text(f'rosbag2_bagfile_information: {deep()}\n')
    with pytest.raises(BagError, match='metadata.yaml: YAML nested deeper'):
        _bag_info(bag)


def test_ordinary_yaml_is_unchanged():
    text = 'base: &b {width: 32, heads: 2}\nmodel: {<<: *b, depth: 2}\nlist: [1, [2, [3]]]\n'
    assert parse_yaml(text, 'x') == {'base': {'width': 32, 'heads': 2}, 'model': {'width': 32, 'heads': 2, 'depth': 2},
                                     'list': [1, [2, [3]]]}
    assert parse_yaml('', 'x') is None
    configs = sorted((REPO / 'config').glob('*.yaml'))
    assert configs
    for path in configs:   # every shipped config reads as before
        assert parse_yaml(path.read_text(), str(path)) == yaml.safe_load(path.read_text()), path
