"""The package installs the way colcon's ament_python build installs it, so `ros2 run rodyn_ros ...` works."""
from __future__ import annotations

import ast
import os
import re
import signal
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
    assert (prefix / 'share/rodyn_ros/launch/predictor.launch.py').is_file()     # ros2 launch rodyn_ros ...
    bag = prefix / 'share/rodyn_ros/samples/metaworld_push_bag'                   # the player's default source
    assert (bag / 'metadata.yaml').is_file() and list(bag.glob('*.mcap'))
    # `ros2 run` executes lib/rodyn_ros/<exe> through its shebang: the Python that ran the build (hence
    # README: build with the venv's `python -m colcon build`, so that its packages are the ones imported)
    shebang = (prefix / 'lib/rodyn_ros/predictor').read_text().splitlines()[0]
    assert shebang == f'#!{sys.executable}', shebang
    exe = prefix / 'lib/rodyn_ros/bag2dataset'
    site = Path(sysconfig.get_path('purelib', vars={'base': str(prefix)}))
    assert (site / 'msg_adapters' / '__init__.py').is_file()
    env = {**os.environ, 'PYTHONPATH': str(site)}
    run = subprocess.run([str(exe), '--help'], capture_output=True, text=True, env=env, cwd=tmp_path, timeout=120)
    assert run.returncode == 0 and '--out' in run.stdout, run.stderr
    # the installed copy (not the checkout) runs a conversion with its packaged default config
    # (-S: no site-packages, so the editable install of the checkout cannot shadow the installed copy)
    where = subprocess.run([sys.executable, '-S', '-c', 'import rodyn_ros.paths as p; print(p.__file__); '
                            'print(p.config_path("bag2dataset.yaml")); print(p.model_path("default/world_model")); '
                            'print(p.sample_path()); print(p.launch_path())'],
                           capture_output=True, text=True, env=env, cwd=tmp_path, timeout=60)
    module, config, model, sample, launch = where.stdout.split()
    assert module.startswith(str(prefix)) and config == str(prefix / 'share/rodyn_ros/config/bag2dataset.yaml')
    assert model == str(prefix / 'share/rodyn_ros/models/default/world_model')
    assert sample == str(bag) and launch == str(prefix / 'share/rodyn_ros/launch/predictor.launch.py')
    # `ros2 run rodyn_ros predictor` starts the installed executable, whose inference process (spawned with
    # the node's sys.path, not re-running the script) must start from the installed copy too, then stop on Ctrl-C
    from test_nodes import Collector, next_domain
    from tiny_models import write_tiny_checkpoints

    wm, mask = write_tiny_checkpoints(tmp_path)
    domain = next_domain()
    node_env = {**env, 'ROS_DOMAIN_ID': domain, 'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST',
                'PYTHONUNBUFFERED': '1'}
    col = Collector(domain)
    pred = subprocess.Popen([str(prefix / 'lib/rodyn_ros/predictor'), '--ros-args', '-p', f'checkpoint:={wm}', '-p',
                             f'mask_checkpoint:={mask}'], env=node_env, cwd=tmp_path, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    lines = []
    try:
        for line in pred.stdout:                  # until the ready line (or the process ends)
            lines.append(line)
            if 'ready in' in line:
                break
    finally:
        # into rclpy.spin (a SIGINT inside its executor's constructor makes rclpy print noise): its /diagnostics
        # timer publishes, rather than a fixed sleep after the ready line
        col.wait(lambda: bool(col.diagnostics()) or pred.poll() is not None, 60)
        col.close()
        pred.send_signal(signal.SIGINT)
        rest, _ = pred.communicate(timeout=60)
    out = ''.join(lines) + rest
    assert pred.returncode == 0 and 'Traceback' not in out, out[-3000:]
    assert re.search(r'ready in [\d.]+ s: .* in inference process \d+', out), out[-3000:]


def _setup_lists() -> dict[str, list[str]]:
    """The dependency lists of setup.py (CORE, SIM, ...), read without running it."""
    tree = ast.parse((REPO / 'setup.py').read_text())
    return {t.id: ast.literal_eval(n.value) for n in tree.body if isinstance(n, ast.Assign)
            for t in n.targets if isinstance(t, ast.Name) and isinstance(n.value, ast.List)}


def _requirements(name: str) -> list[str]:
    lines = (REPO / 'requirements' / name).read_text().splitlines()
    return [re.sub(r'\s+#.*$', '', x).strip() for x in lines if x.strip() and not x.lstrip().startswith('#')]


def test_ros_requirements_pin_exactly_setup_py_core():
    """requirements/ros.txt (the venv beside a ROS install) = setup.py's CORE, pin for pin, plus only the
    setuptools window that torch (>=77.0.3) and colcon-core (<80) both accept."""
    reqs = _requirements('ros.txt')
    pins = [r for r in reqs if '==' in r]
    assert sorted(pins) == sorted(_setup_lists()['CORE'])
    assert [r for r in reqs if '==' not in r] == ['setuptools>=77.0.3,<80']
    assert _requirements('kinematic.txt') == [r for r in _setup_lists()['SIM'] if r.startswith('mujoco==')]


def test_package_xml_declares_rosdep_keys():
    import xml.etree.ElementTree as ET

    deps = {e.text for e in ET.parse(REPO / 'package.xml').getroot().iter('exec_depend')}
    # rosdistro rosdep/python.yaml keys (each has an ubuntu entry) for CORE packages Ubuntu ships
    assert {'python3-numpy', 'python3-yaml', 'python3-opencv', 'python3-tqdm', 'python3-pil'} <= deps
    assert {'rclpy', 'sensor_msgs', 'geometry_msgs', 'std_msgs', 'diagnostic_msgs', 'launch', 'launch_ros',
            'ament_index_python'} <= deps
