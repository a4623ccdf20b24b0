"""The package installs the way colcon's ament_python build installs it, so `ros2 run rodyn_ros ...` works."""
from __future__ import annotations

import os
import subprocess
import sys
import sysconfig
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def test_colcon_style_install_layout(tmp_path):
    build, prefix = tmp_path / 'build', tmp_path / 'install'
    build.mkdir()
    # what colcon runs for an ament_python package (colcon-ros' ament_python build step)
    cmd = [sys.executable, 'setup.py', 'egg_info', '--egg-base', str(build), 'build', '--build-base',
           str(build / 'build'), 'install', '--prefix', str(prefix), '--record', str(build / 'install.log'),
           '--single-version-externally-managed']
    done = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    assert (prefix / 'share/ament_index/resource_index/packages/rodyn_ros').is_file()
    assert (prefix / 'share/rodyn_ros/package.xml').is_file()
    assert (prefix / 'share/rodyn_ros/config/bag2dataset.yaml').is_file()
    for name in ('predictor', 'player', 'bag2dataset', 'rodyn'):
        exe = prefix / 'lib/rodyn_ros' / name      # where `ros2 run rodyn_ros <name>` looks
        assert exe.is_file() and os.access(exe, os.X_OK), name
        assert not (prefix / 'bin' / name).exists()
    assert (prefix / 'share/rodyn_ros/config/predictor.yaml').is_file()
    assert (prefix / 'share/rodyn_ros/models/default/world_model.safetensors').is_file()
    exe = prefix / 'lib/rodyn_ros/bag2dataset'
    site = Path(sysconfig.get_path('purelib', vars={'base': str(prefix)}))
    assert (site / 'msg_adapters' / '__init__.py').is_file()
    env = {**os.environ, 'PYTHONPATH': str(site)}
    run = subprocess.run([str(exe), '--help'], capture_output=True, text=True, env=env, cwd=tmp_path, timeout=120)
    assert run.returncode == 0 and '--out' in run.stdout, run.stderr
    # the installed copy (not the checkout) runs a conversion with its packaged default config
    # (-S: no site-packages, so the editable install of the checkout cannot shadow the installed copy)
    where = subprocess.run([sys.executable, '-S', '-c', 'import rodyn_ros.paths as p; print(p.__file__); '
                            'print(p.config_path("bag2dataset.yaml")); print(p.model_path("default/world_model"))'],
                           capture_output=True, text=True, env=env, cwd=tmp_path, timeout=60)
    module, config, model = where.stdout.split()
    assert module.startswith(str(prefix)) and config == str(prefix / 'share/rodyn_ros/config/bag2dataset.yaml')
    assert model == str(prefix / 'share/rodyn_ros/models/default/world_model')
