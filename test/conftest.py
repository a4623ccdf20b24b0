"""Shared fixtures. ROS discovery stays on localhost, and each test session gets its own domain id."""
from __future__ import annotations

import os
import random

import pytest

os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
os.environ.setdefault('ROS_DOMAIN_ID', str(random.Random(os.getpid()).randint(1, 100)))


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
