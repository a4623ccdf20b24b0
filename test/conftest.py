"""Shared fixtures: ROS discovery stays on localhost, each test session gets its own domain id; the simulator."""
from __future__ import annotations

import os
import random

import pytest

os.environ.setdefault('MUJOCO_GL', 'egl')   # before any test module imports mujoco: the simulator renders offscreen
os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
os.environ.setdefault('ROS_DOMAIN_ID', str(random.Random(os.getpid()).randint(1, 100)))


def in_ci() -> bool:
    return os.environ.get('CI', '').strip().lower() in ('true', '1', 'yes')


@pytest.fixture(scope='session')
def sim():
    """rodyn_ros.sim.scene, or a skip with the reason only when the simulator cannot start here (metaworld /
    mujoco missing or no offscreen GL context: scene.SimUnavailable). Any other exception is a bug and fails
    the tests; under CI=true a simulator that cannot start fails them too."""
    from rodyn_ros.sim import scene
    from rodyn_ros.sim.camera import CameraConfig
    try:
        env = scene.make_env('push', 0)
        r = scene.SceneRenderer(env, 16, 16, CameraConfig())
    except scene.SimUnavailable as exc:
        if in_ci():
            pytest.fail(f'CI=true but the simulator cannot start: {exc}')
        pytest.skip(f'simulator cannot start here: {exc}')
    r.render()
    r.close()
    env.close()
    return scene


@pytest.fixture(scope='session')
def typestore():
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_JAZZY)


@pytest.fixture(scope='session')
def bag_factory(tmp_path_factory):
    """Write a synthetic bag once per distinct spec and reuse it across tests (writing costs seconds)."""
    from rodyn_ros.data.synthetic_bag import SyntheticSpec, write_synthetic_bag

    cache: dict[str, object] = {}
    root = tmp_path_factory.mktemp('bags')

    def make(**kwargs):
        spec = SyntheticSpec(**kwargs)
        key = repr(spec)
        if key not in cache:
            cache[key] = write_synthetic_bag(root / f'bag{len(cache)}', spec)
        return cache[key]

    return make
