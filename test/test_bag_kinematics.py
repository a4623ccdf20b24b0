"""bag2dataset with the arm's own description, end to end: `rodyn sim --bag` records like a real robot
(/robot_description, /tf_static, /tf, joint states with the fingers, no mask topic, meshes in a description
package), and the converter renders the robot masks from the URDF in the bag, posed by the joint states and
seen from the /tf_static camera pose; the EE pose by forward kinematics where no pose topic was recorded.
Bad inputs (a URDF that does not compile, meshes missing, joints missing, a TF chain that does not connect)
are one clear note each, and the bag's other streams are kept."""
from __future__ import annotations

import os
import shutil

import numpy as np
import pytest

from rodyn_ros.config import ConfigError, load_config
from rodyn_ros.data.bag2dataset import Bag2DatasetConfig, convert_bag
from rodyn_ros.data.bag_source import BagError
from rodyn_ros.data.clip_store import ClipStore

os.environ.setdefault('MUJOCO_GL', 'egl')   # before mujoco is imported: the simulator renders offscreen
pytest.importorskip('mujoco')


def _iou(a, b) -> float:
    a, b = a.astype(bool), b.astype(bool)
    return float((a & b).sum() / max((a | b).sum(), 1))


@pytest.fixture(scope='module')
def recorded(sim, tmp_path_factory):
    """One scripted push episode: the sim's clip store (exact masks at 64x64) and its bag (320x240 @ 40 Hz)."""
    from rodyn_ros.sim.cli import generate
    from rodyn_ros.sim.record import SimConfig

    root = tmp_path_factory.mktemp('kin')
    cfg = SimConfig(tasks=['push'], episodes=1, val_episodes=0, max_steps=96, tail_steps=8, workers=1)
    generate(cfg, root / 'sim.zarr', root / 'bags', progress=False)
    bag = next((root / 'bags').iterdir())
    return ClipStore(root / 'sim.zarr').episode(0), bag


def _convert(bag, **robot):
    over = {'rate_hz': 20.0, 'workers': 1, 'robot': robot} if robot else {'rate_hz': 20.0, 'workers': 1}
    return convert_bag(bag, load_config(Bag2DatasetConfig, overrides=over))


def test_sim_bag_masks_and_fk_from_the_bags_own_urdf(recorded, capsys):
    exact, bag = recorded
    assert {'description', 'metadata.yaml'} <= {p.name for p in bag.iterdir()}
    res = _convert(bag)
    ep = res.episodes[0].arrays
    assert ep['robot_mask_valid'].all()
    assert res.report.sources['robot_mask'].startswith('kinematic (robot_model from topic /robot_description, '
                                                       'camera_pose from /tf_static base -> '
                                                       'camera_color_optical_frame)')
    np.testing.assert_array_equal(ep['timestamp'], exact['timestamp'])
    ious = np.array([_iou(a, b) for a, b in zip(ep['robot_mask'], exact['robot_mask'])])
    np.testing.assert_allclose(ep['camera_pose'], exact['camera_pose'], atol=1e-5)
    # the EE pose by forward kinematics of the hand, where the bag had no pose topic
    fk = convert_bag(bag, load_config(Bag2DatasetConfig, overrides={
        'rate_hz': 20.0, 'workers': 1, 'topics': {'ee_pose': '/not_recorded'}, 'robot': {'ee_link': 'hand'}}))
    got = fk.episodes[0].arrays['ee_pose']
    err_mm = np.linalg.norm(got[:, :3] - exact['ee_pose'][:, :3], axis=1) * 1e3
    dot = np.abs(np.sum(got[:, 3:] * exact['ee_pose'][:, 3:], axis=1))
    with capsys.disabled():
        print(f'\nkinematic masks from a sim bag vs the exact masks ({len(ious)} frames, 64x64): IoU median '
              f'{np.median(ious):.4f}, 10th percentile {np.percentile(ious, 10):.4f}, min {ious.min():.4f}; '
              f'FK EE position error max {err_mm.max():.4f} mm')
    assert np.median(ious) >= 0.95 and np.percentile(ious, 10) >= 0.95
    assert err_mm.max() <= 5.0 and dot.min() > 1 - 1e-5
    assert fk.report.sources['ee_pose'] == "forward kinematics of link 'hand'"
    np.testing.assert_array_equal(fk.episodes[0].arrays['robot_mask'], ep['robot_mask'])


def _absent(res, *needles):
    """The masks are marked absent with one note naming the cause, and the other streams are all there."""
    ep = res.episodes[0].arrays
    assert not ep['robot_mask_valid'].any() and not ep['robot_mask'].any()
    assert ep['rgb'].shape[0] == ep['depth'].shape[0] == ep['ee_pose'].shape[0] > 10
    notes = [n for n in res.report.notes if n.startswith('robot masks marked absent')]
    assert len(notes) == 1, res.report.notes
    for needle in needles:
        assert needle in notes[0], notes[0]
    assert 'Traceback' not in res.report.summary()
    return notes[0]


BROKEN_URDF = """<robot name="broken"><link name="a"/>
<joint name="j" type="revolute"><parent link="a"/><child link="nowhere"/><axis xyz="0 0 1"/></joint></robot>"""
ONE_JOINT_URDF = """<robot name="one">
<link name="base"><visual><geometry><box size="0.1 0.1 0.1"/></geometry></visual></link>
<link name="arm"><visual><geometry><box size="0.3 0.05 0.05"/></geometry></visual>
<inertial><mass value="1"/><inertia ixx="0.01" iyy="0.01" izz="0.01" ixy="0" ixz="0" iyz="0"/></inertial></link>
<joint name="elbow" type="revolute"><parent link="base"/><child link="arm"/><axis xyz="0 0 1"/>
<limit lower="-3" upper="3" effort="1" velocity="1"/></joint></robot>"""


def test_bad_robot_inputs_are_one_clear_note_each(recorded, tmp_path):
    _, bag = recorded
    broken = tmp_path / 'broken.urdf'
    broken.write_text(BROKEN_URDF)
    _absent(_convert(bag, model=str(broken)), 'cannot compile', 'broken.urdf')
    _absent(_convert(bag, model=str(tmp_path / 'absent.urdf')), 'does not exist')
    one = tmp_path / 'one.urdf'
    one.write_text(ONE_JOINT_URDF)
    _absent(_convert(bag, model=str(one)), 'joints elbow of the robot model are not in the joint states',
            'right_j0')
    _absent(_convert(bag, camera_frame='wrist_camera_optical'), "no static transform chain from 'base' to "
            "'wrist_camera_optical'", 'camera_link')
    _absent(_convert(bag, description_topic='/not_recorded'), 'no robot model')
    with pytest.raises(ConfigError, match='joint map: expected "state_name:model_joint" items'):
        _convert(bag, joint_name_map='right_j0 nonsense')      # a config error, before any bag is read
    # the meshes gone (a bag copied without its description folder)
    bare = tmp_path / bag.name
    shutil.copytree(bag, bare, ignore=shutil.ignore_patterns('description'))
    _absent(_convert(bare), "mesh 'package://sawyer_description/meshes/", 'not found')
    # without masks wanted, the same bag converts with no note at all
    res = _convert(bare, masks='never')
    assert not [n for n in res.report.notes if 'robot masks' in n]
    assert res.report.sources['robot_mask'] == 'absent (robot.masks: never)'


def test_fk_without_a_model_or_link_is_a_clear_bag_error(recorded, tmp_path):
    _, bag = recorded
    bare = tmp_path / bag.name
    shutil.copytree(bag, bare, ignore=shutil.ignore_patterns('description'))
    over = {'rate_hz': 20.0, 'workers': 1, 'topics': {'ee_pose': '/not_recorded'}}
    with pytest.raises(BagError, match=r"no EE pose: '/not_recorded' is not recorded and forward kinematics is "
                                       r"unavailable: mesh 'package://sawyer_description"):
        convert_bag(bare, load_config(Bag2DatasetConfig, overrides={**over, 'robot': {'ee_link': 'hand'}}))
    with pytest.raises(BagError, match=r"link 'claw' is not in the URDF on /robot_description \(links: world, "
                                       r"base"):
        convert_bag(bag, load_config(Bag2DatasetConfig, overrides={**over, 'robot': {'ee_link': 'claw'}}))
