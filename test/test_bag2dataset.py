"""bag2dataset on real rosbag2 files written by rosbags: content, sync, report counts and every bad input."""
from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from sample_paths import SAMPLE_BAG, SAMPLE_DATASET

from rodyn_ros.config import load_config
from rodyn_ros.data.bag2dataset import Bag2DatasetConfig, convert, convert_bag, main
from rodyn_ros.data.bag_source import BagError, MissingTopicError
from rodyn_ros.data.clip_dataset import ClipDataset
from rodyn_ros.data.clip_store import ClipStore
from rodyn_ros.data.synthetic_bag import TOPICS, Scene, SyntheticSpec, ee_state, intrinsics_for

SMALL = dict(width=160, height=120, duration_s=4.0)


def cfg(**kw) -> Bag2DatasetConfig:
    return load_config(Bag2DatasetConfig, overrides={'workers': 1, **kw})


def assert_report_consistent(report):
    assert report.frames_kept + sum(report.frames_dropped.values()) == report.grid_slots, report.summary()


def source_frame(spec: SyntheticSpec, stamp_ns: int):
    """The synthetic input behind the colour frame with this stamp (no jitter): RGB uint8, depth in
    millimetres (uint16, 0 = no data), robot mask (0/255), at the bag's resolution."""
    t = (stamp_ns - spec.start_ns) / 1e9
    pos, _, grip = ee_state(np.array([t]))
    return Scene(intrinsics_for(spec), spec.seed).render(pos[0], float(grip[0]))


def blocks(img: np.ndarray, k: int) -> np.ndarray:
    """(H, W, ...) -> (H/k, W/k, k*k, ...): the k x k source block behind each output pixel."""
    h, w = img.shape[:2]
    b = img.reshape(h // k, k, w // k, k, *img.shape[2:]).swapaxes(1, 2)
    return b.reshape(h // k, w // k, k * k, *img.shape[2:])


# Converted at an integer downscale (4x), so every expected value is plain arithmetic on the source pixels:
# 160x120 -> 40x30 keeps the aspect (no crop); 160x120 -> 30x30 crops columns 20..139 first.
@pytest.mark.parametrize('storage,size,x0', [('mcap', (30, 30), 20), ('sqlite3', (40, 30), 0)])
def test_clean_bag_content_is_exact(bag_factory, storage, size, x0):
    spec = SyntheticSpec(**SMALL, storage=storage, with_mask=True)
    result = convert_bag(bag_factory(**SMALL, storage=storage, with_mask=True), cfg(resolution=list(size)))
    r = result.report
    assert_report_consistent(r)
    assert r.frames_kept == 40 and r.episodes == 1 and not r.frames_dropped
    assert r.messages_read[TOPICS['color']] == 120 and r.messages_read[TOPICS['ee_pose']] == 400
    ep = result.episodes[0].arrays
    w, h = size
    assert ep['rgb'].shape == (40, h, w, 3) and ep['depth'].dtype == np.float32
    assert np.all(np.diff(ep['timestamp']) == 100_000_000)
    for k in (0, 17, 39):
        rgb, depth_mm, mask = (a[:, x0:x0 + 4 * w] for a in source_frame(spec, int(ep['timestamp'][k])))
        # colour: the mean of each 4x4 block, rounded either way
        mean = blocks(rgb.astype(np.float64), 4).mean(axis=2)
        assert np.abs(ep['rgb'][k] - mean).max() <= 0.5 + 1e-9
        # depth: millimetres / 1000, averaged over the valid (non-zero) pixels of a block; NaN where fewer
        # than half of its 16 pixels are valid
        mm = blocks(depth_mm.astype(np.float64), 4)
        n_valid = (mm > 0).sum(axis=2)
        with np.errstate(invalid='ignore', divide='ignore'):
            want = np.where(n_valid >= 8, mm.sum(axis=2) / 1000.0 / n_valid, np.nan)
        assert np.isnan(want).any() and np.isfinite(want).mean() > 0.9   # the synthetic holes are there
        np.testing.assert_allclose(ep['depth'][k], want, rtol=1e-5, equal_nan=True)
        # mask: nearest neighbour = the top-left pixel of each block, 255 -> 1
        np.testing.assert_array_equal(ep['robot_mask'][k], (mask[::4, ::4] > 0).astype(np.uint8))
    assert ep['robot_mask_valid'].all() and not ep['object_mask_valid'].any()
    t = (ep['timestamp'] - spec.start_ns) / 1e9
    pos, quat, grip = ee_state(np.round(t * 100) / 100)   # nearest 100 Hz pose sample
    np.testing.assert_allclose(ep['ee_pose'][:, :3], pos, atol=1e-6)
    np.testing.assert_allclose(ep['ee_pose'][:, 3:], quat, atol=1e-6)
    np.testing.assert_allclose(ep['gripper'], grip, atol=1e-6)
    np.testing.assert_allclose(ep['action'][:-1, :7], ep['ee_pose'][1:])
    np.testing.assert_allclose(ep['action'][:-1, 7], ep['gripper'][1:])
    np.testing.assert_allclose(ep['action'][-1], np.r_[ep['ee_pose'][-1], ep['gripper'][-1]])
    # intrinsics by hand: the bag's camera_info has f = 0.95 * 80 / tan(34.5 deg), cx = 80.75, cy = 58.75;
    # crop shifts cx by x0, a 4x downscale maps pixel centres u + 0.5 -> (u + 0.5) / 4
    f = 0.95 * 80 / np.tan(np.deg2rad(34.5))
    expect = [f / 4, f / 4, (80.75 - x0 + 0.5) / 4 - 0.5, (58.75 + 0.5) / 4 - 0.5]
    np.testing.assert_allclose(ep['intrinsics'], np.tile(expect, (40, 1)), rtol=1e-6)


def test_default_resolution_depth_range_and_intrinsics(bag_factory):
    """At the default 64x64 (crop to 120x120, non-integer scale): every depth value lies between the arm
    (z of 0.50..0.60 m) and the far edge of the table (800 + 0.05 * 119 mm, truncated: 805 mm), and the
    intrinsics are the hand-computed crop + 64/120 scale of the bag's camera_info."""
    ep = convert_bag(bag_factory(**SMALL), cfg()).episodes[0].arrays
    assert ep['rgb'].shape == (40, 64, 64, 3)
    assert 0.50 <= np.nanmin(ep['depth']) and np.nanmax(ep['depth']) <= 0.805 + 1e-6
    assert np.nanmax(ep['depth']) >= 0.800                 # the table is in view
    f, s = 0.95 * 80 / np.tan(np.deg2rad(34.5)), 64 / 120
    expect = [f * s, f * s, (80.75 - 20 + 0.5) * s - 0.5, (58.75 + 0.5) * s - 0.5]
    np.testing.assert_allclose(ep['intrinsics'], np.tile(expect, (40, 1)), rtol=1e-6)


def test_sqlite3_and_mcap_give_identical_episodes(bag_factory):
    a = convert_bag(bag_factory(**SMALL, storage='mcap'), cfg()).episodes[0].arrays
    b = convert_bag(bag_factory(**SMALL, storage='sqlite3'), cfg()).episodes[0].arrays
    for k in a:
        np.testing.assert_array_equal(a[k], b[k])


def test_bare_mcap_file_and_256_resolution(bag_factory):
    bag = bag_factory(**SMALL)
    mcap_file = next(Path(bag).glob('*.mcap'))
    result = convert_bag(mcap_file, cfg(resolution=[256, 256]))
    assert result.report.storage == 'mcap'
    assert result.episodes[0].arrays['rgb'].shape == (40, 256, 256, 3)


def test_jitter_dropped_malformed_duplicate_and_bad_encoding_frames(bag_factory):
    spec = dict(**SMALL, stamp_jitter_ms=4.0, drop_color=list(range(2, 8)), malformed_color=[20, 50],
                duplicate_color=[33, 34], yuv_color=[61])
    result = convert_bag(bag_factory(**spec), cfg())
    r = result.report
    assert_report_consistent(r)
    color = TOPICS['color']
    assert r.messages_read[color] == 120 - 6 + 2
    reasons = r.malformed[color]
    assert sum(n for k, n in reasons.items() if 'len(data)' in k) == 2
    assert sum(n for k, n in reasons.items() if "unsupported encoding 'yuv422'" in k) == 1
    assert r.duplicates[color] == 2
    assert r.frames_dropped == {'no colour frame near the grid time': 2}   # grid 0.1 s and 0.2 s
    ep = result.episodes[0].arrays
    # with jitter, every kept colour frame still sits with its own depth frame: the rendered arm
    # (orange in RGB) is exactly where depth is nearer than the table
    arm_rgb = (ep['rgb'][..., 0] > 200) & (ep['rgb'][..., 2] < 80)
    near = ep['depth'] < 0.7
    agree = (arm_rgb == near).mean()
    assert agree > 0.97, agree


def test_corrupt_tail_keeps_what_precedes_it(bag_factory, tmp_path):
    src = Path(bag_factory(**SMALL))
    bag = tmp_path / 'damaged'
    shutil.copytree(src, bag)
    mcap = next(bag.glob('*.mcap'))
    data = mcap.read_bytes()
    mcap.write_bytes(data[: int(len(data) * 0.7)])
    result = convert_bag(bag, cfg())
    r = result.report
    assert r.damage and 'unreadable from byte' in r.damage
    assert r.lost_messages[TOPICS['color']] > 0
    assert 0 < r.frames_kept < 40
    assert_report_consistent(r)
    assert 'DAMAGED' in r.summary()


def test_garbage_file_is_a_clear_error(tmp_path):
    bad = tmp_path / 'junk.mcap'
    bad.write_bytes(b'not an mcap file at all' * 10)
    with pytest.raises(BagError):
        convert_bag(bad, cfg())


def test_missing_required_topic_names_it_and_lists_present(bag_factory):
    with pytest.raises(MissingTopicError) as e:
        convert_bag(bag_factory(**SMALL), cfg(**{'topics.ee_pose': '/a1_ee_pose'}))
    msg = str(e.value)
    assert "ee_pose topic '/a1_ee_pose'" in msg and TOPICS['ee_pose'] in msg and 'sensor_msgs/msg/Image' in msg


def test_whole_stream_unsupported_encoding_is_an_error(bag_factory):
    with pytest.raises(BagError, match=r"no usable color message .* 120 malformed"):
        convert_bag(bag_factory(**SMALL, yuv_color=list(range(120))), cfg())


def test_bgr8_and_compressed_colour(bag_factory):
    ref = convert_bag(bag_factory(**SMALL), cfg()).episodes[0].arrays['rgb']
    bgr = convert_bag(bag_factory(**SMALL, color_encoding='bgr8'), cfg()).episodes[0].arrays['rgb']
    np.testing.assert_array_equal(bgr, ref)
    result = convert_bag(bag_factory(**SMALL, compressed_color=True), cfg())
    assert any('/compressed' in n for n in result.report.notes)
    jpeg = result.episodes[0].arrays['rgb']
    assert np.abs(jpeg.astype(int) - ref).mean() < 3


def test_clock_jump_splits_episodes(bag_factory):
    result = convert_bag(bag_factory(**SMALL, clock_jump_at_s=2.0), cfg())
    r = result.report
    assert r.clock_jumps == 1 and r.episodes == 2
    assert [e.arrays['rgb'].shape[0] for e in result.episodes] == [20, 20]
    for e in result.episodes:
        assert np.all(np.diff(e.arrays['timestamp']) > 0)
    assert_report_consistent(r)


def test_time_gap_splits_episodes_without_counting_drops(bag_factory):
    result = convert_bag(bag_factory(**{**SMALL, 'duration_s': 6.0}, gap_at_s=2.0, gap_s=2.0), cfg())
    r = result.report
    assert r.episodes == 2 and not r.frames_dropped
    assert [e.arrays['rgb'].shape[0] for e in result.episodes] == [20, 20]
    one = convert_bag(bag_factory(**{**SMALL, 'duration_s': 6.0}, gap_at_s=2.0, gap_s=2.0),
                      cfg(split_gap_s=None, min_episode_frames=1))
    assert one.report.episodes == 1


def test_all_invalid_depth_is_a_clear_error(bag_factory):
    with pytest.raises(BagError, match='depth is invalid .* in every frame'):
        convert_bag(bag_factory(**SMALL, invalid_depth=True), cfg())


def test_stale_state_is_dropped_and_counted(bag_factory):
    result = convert_bag(bag_factory(**SMALL), cfg(**{'sync.state_tolerance_s': 0.0}))
    r = result.report
    assert_report_consistent(r)
    # 100 Hz poses coincide with 30 Hz frames only every 100 ms: t = 0, 0.1, 0.2 ... all do
    assert r.frames_kept == 40
    result = convert_bag(bag_factory(**SMALL, pose_hz=7.0), cfg())
    assert result.report.frames_dropped.get('no ee_pose within 30 ms', 0) > 0
    assert_report_consistent(result.report)


def test_store_append_skip_and_parallel_equivalence(bag_factory, tmp_path):
    a, b = bag_factory(**SMALL), bag_factory(**SMALL, seed=1)
    out = tmp_path / 'seq.zarr'
    convert([a], out, cfg(), progress=False)
    convert([b], out, cfg(), progress=False)
    again = convert([a], out, cfg(), progress=False)
    assert 'skipped' in again[0].notes[0]
    seq = ClipStore(out)
    assert seq.n_episodes == 2 and seq.n_frames == 80
    par_out = tmp_path / 'par.zarr'
    convert([a, b], par_out, dataclasses.replace(cfg(), workers=2), progress=False)
    par = ClipStore(par_out)
    for k in seq.keys:   # exact across processes: decoding and resizing are per pixel (no thread-split sums)
        np.testing.assert_array_equal(seq.data[k][:], par.data[k][:])
    assert par.stats['ee_pose']['count'] == 80
    ds = ClipDataset(out, context_frames=2, future_frames=8, split='all')
    assert len(ds) == 2 * (40 - 10 + 1)
    with pytest.raises(Exception, match='resolution'):
        convert([a], out, cfg(resolution=[32, 32]), progress=False)


def test_allow_duplicates_commits_a_bag_already_in_the_store_as_a_new_copy(bag_factory, tmp_path, capsys):
    """--allow-duplicates: a bag already in the store is converted and committed again, as new episodes with
    their own uid and copy id, in the original's split (split_key); without it the bag is skipped, also
    after a copy was made (a complete copy counts as converted)."""
    from rodyn_ros.data.clip_dataset import episode_splits

    a = bag_factory(**SMALL)
    out = tmp_path / 'dup.zarr'
    convert([a], out, cfg(), progress=False)
    args = [str(a), '-o', str(out), '--no-progress', '--workers', '1']
    assert main(args) == 0 and ClipStore(out).n_episodes == 1                 # skipped: already in it
    assert main([*args, '--allow-duplicates']) == 0
    assert 'committed again as copy' in capsys.readouterr().out
    store = ClipStore(out)
    assert store.n_episodes == 2 and store.n_frames == 80
    orig, dup = store.episodes
    assert dup['fingerprint'] == orig['fingerprint'] and dup['bag_episode'] == orig['bag_episode'] == 0
    assert dup['uid'] != orig['uid'] and dup['split_key'] == orig['uid'] and dup['copy'] and 'copy' not in orig
    for k in store.keys:                                        # the same bag, the same conversion
        np.testing.assert_array_equal(store.episode(0)[k], store.episode(1)[k], err_msg=k)
    convert([bag_factory(**SMALL, seed=1)], out, cfg(), progress=False)   # another bag
    for frac, seed in ((f, s) for f in (0.05, 0.5) for s in range(8)):   # 0.05: mostly the at-least-one-val
        splits = episode_splits(ClipStore(out), frac, seed)               # fallback; a copy never leaks
        assert (0 in splits['val']) == (1 in splits['val']) and splits['val'], (frac, seed, splits)
    # twice more in one run (the config key this time), then without the flag: skipped
    reports = convert([a, a], out, cfg(allow_duplicates=True), progress=False)
    assert ClipStore(out).n_episodes == 5 and len({e['uid'] for e in ClipStore(out).episodes}) == 5
    assert all('committed again' in r.notes[-1] for r in reports)
    again = convert([a], out, cfg(), progress=False)
    assert 'skipped' in again[0].notes[0] and ClipStore(out).n_episodes == 5


def test_cli_reports_and_exit_codes(bag_factory, tmp_path, capsys):
    good = bag_factory(**SMALL)
    bad = bag_factory(**SMALL, invalid_depth=True)
    out = tmp_path / 'cli.zarr'
    code = main([str(good), str(bad), '-o', str(out), '--no-progress', '--workers', '1',
                 '--report-json', str(tmp_path / 'r.json')])
    text = capsys.readouterr()
    assert code == 1 and 'depth is invalid' in text.out and '1 bag(s) failed' in text.err
    assert ClipStore(out).n_episodes == 1 and (tmp_path / 'r.json').is_file()
    assert main([str(tmp_path / 'nope'), '-o', str(out)]) == 2
    assert 'no such bag' in capsys.readouterr().err
    assert main([str(good), '-o', str(out), '--config', str(tmp_path / 'missing.yaml')]) == 2


# -- hostile inputs (issue 11 items 2, 4, 8) -------------------------------------------------------------
def rewrite_bag(src, dst: Path, edit) -> Path:
    """Copy a bag message by message; `edit(role, msg)` returns (msgtype, msg) to write instead, or None."""
    from rosbags.rosbag2 import Reader, StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_JAZZY)
    roles = {t: r for r, t in TOPICS.items()}
    with Reader(src) as reader, Writer(dst, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        conns = {}
        for conn, stamp, raw in reader.messages():
            msg = ts.deserialize_cdr(raw, conn.msgtype)
            msgtype, msg = edit(roles.get(conn.topic), msg) or (conn.msgtype, msg)
            if conn.topic not in conns:
                conns[conn.topic] = writer.add_connection(conn.topic, msgtype, typestore=ts)
            writer.write(conns[conn.topic], stamp, ts.serialize_cdr(msg, msgtype))
    return dst


def no_nonfinite_json(text: str):
    return json.loads(text, parse_constant=lambda c: pytest.fail(f'{c} is not JSON'))


def test_bad_metadata_yaml_fails_only_that_bag(bag_factory, tmp_path, capsys):
    good, good2 = bag_factory(**SMALL), bag_factory(**SMALL, seed=1)
    bad = {'binary': b'\xff\xfe\x00\x81garbage', 'list': b'- a\n- b\n',
           'syntax': b'rosbag2_bagfile_information: {storage_identifier: [mcap\n'}
    paths = []
    for name, content in bad.items():
        p = tmp_path / name
        shutil.copytree(good, p)
        (p / 'metadata.yaml').write_bytes(content)
        paths.append(str(p))
    out = tmp_path / 'meta.zarr'
    code = main([str(good), *paths, str(good2), '-o', str(out), '--no-progress', '--workers', '1',
                 '--report-json', str(tmp_path / 'r.json')])
    err = capsys.readouterr().err
    assert code == 1 and '3 bag(s) failed' in err and 'Traceback' not in err
    reports = {Path(r['source']).name: r for r in json.loads((tmp_path / 'r.json').read_text())}
    assert 'not a text file' in reports['binary']['error']
    assert 'expected a mapping' in reports['list']['error'] and 'list' in reports['list']['error']
    assert 'not valid YAML' in reports['syntax']['error']
    assert ClipStore(out).n_episodes == 2                     # the bags before and after still converted


def test_bags_without_an_episode_exit_nonzero_with_reasons(bag_factory, tmp_path, capsys):
    src = bag_factory(**SMALL)

    def string_colour(role, msg):
        if role == 'color':
            from rosbags.typesys import Stores, get_typestore
            return 'std_msgs/msg/String', get_typestore(Stores.ROS2_JAZZY).types['std_msgs/msg/String'](data='x')
        return None

    def wrong_info(role, msg):
        if role == 'camera_info':
            msg.width, msg.height = 320, 240
        return None

    cases = {
        'string': (rewrite_bag(src, tmp_path / 'string', string_colour),
                   "color topic '/camera/camera/color/image_raw' has type std_msgs/msg/String"),
        'short': (bag_factory(**{**SMALL, 'duration_s': 0.1}), 'episode shorter than min_episode_frames'),
        'info': (rewrite_bag(src, tmp_path / 'info', wrong_info), 'no camera_info for 160x120'),
        'yuv': (bag_factory(**SMALL, yuv_color=list(range(120))), 'no usable color message'),
    }
    for name, (bag, reason) in cases.items():
        rj = tmp_path / f'{name}.json'
        code = main([str(bag), '-o', str(tmp_path / f'{name}.zarr'), '--no-progress', '--workers', '1',
                     '--report-json', str(rj)])
        text = capsys.readouterr()
        assert code == 1, name
        (report,) = json.loads(rj.read_text())
        assert reason in report['error'], (name, report['error'])
        assert 'Traceback' not in text.err
    (yuv,) = json.loads((tmp_path / 'yuv.json').read_text())   # the failed bag keeps its counts and reasons
    assert yuv['messages_read'][TOPICS['color']] == 120
    assert any('yuv422' in k and n == 120 for k, n in yuv['malformed'][TOPICS['color']].items())


def test_absurd_finite_values_are_rejected_and_counted(bag_factory, tmp_path):
    from rosbags.typesys import Stores, get_typestore

    from msg_adapters import image_to_numpy, numpy_to_image

    Image = get_typestore(Stores.ROS2_JAZZY).types['sensor_msgs/msg/Image']
    src = bag_factory(**SMALL)
    count = {'pose': 0}

    def absurd(role, msg):
        if role == 'ee_pose':
            count['pose'] += 1
            if count['pose'] % 10 == 0:
                msg.pose.position.x = 1e300          # finite in float64, inf in float32
        if role == 'depth':
            d = image_to_numpy(msg).astype(np.float32) / 1000
            d[:6, :8] = 1e30                          # 48 absurd pixels in every depth frame
            return 'sensor_msgs/msg/Image', numpy_to_image(d, '32FC1', Image, msg.header)
        return None

    out = tmp_path / 'absurd.zarr'
    reports = convert([rewrite_bag(src, tmp_path / 'absurd', absurd)], out, cfg(), progress=False)
    r = reports[0]
    assert not r.error, r.error
    pose_reasons = r.malformed[TOPICS['ee_pose']]
    assert sum(n for k, n in pose_reasons.items() if 'workspace bound of 10 m' in k) == 40   # 400 poses / 10
    assert r.rejected == {'depth pixels outside [0, 20] m (made invalid)': 40 * 48}
    assert r.frames_kept == 40
    store = ClipStore(out)
    ep = store.episode(0)
    assert np.isfinite(ep['ee_pose']).all() and np.abs(ep['ee_pose'][:, :3]).max() < 1
    assert np.isfinite(ep['action']).all()
    assert np.nanmax(ep['depth']) < 1.0                        # table and arm only: 1e30 never blends in
    no_nonfinite_json((out / 'meta' / '.zattrs').read_text())
    for key in ('ee_pose', 'action', 'gripper', 'depth'):
        for stat in ('mean', 'std', 'min', 'max'):
            assert np.isfinite(store.stats[key][stat]).all(), (key, stat)
    assert 'rejected' in r.summary()


@pytest.mark.parametrize('flags', [['--rate', '1e9'], ['--rate', 'nan'], ['--rate', 'inf'], ['--rate', '0'],
                                   ['--resolution', '100000', '100000']])
def test_impossible_rates_and_resolutions_are_refused_before_any_store_exists(tmp_path, capsys, flags):
    """A frame grid at 1e9 Hz never ends (it hung), NaN passed a `<= 0` check and was stored as 'nan Hz': the
    config refuses them, and the resolution past 4096 px, with exit 2 and no store left behind."""
    from rodyn_ros import cli

    out = tmp_path / 'never.zarr'
    assert cli.main(['bag2dataset', str(SAMPLE_BAG), '-o', str(out), '--workers', '1', *flags]) == 2
    assert 'must be' in capsys.readouterr().err and not out.exists()


def test_a_run_where_every_bag_fails_leaves_no_new_store(tmp_path, capsys):
    """The store is created before the bags are read; when none gives an episode, the run removes the store it
    created (exit 1, 'not written'), so the next command does not trip over an empty store. An existing store
    is never removed."""
    from rodyn_ros import cli

    junk = tmp_path / 'notes.txt'
    junk.write_text('not a bag\n')
    out = tmp_path / 'new.zarr'
    assert cli.main(['bag2dataset', str(junk), '-o', str(out), '--workers', '1', '--no-progress']) == 1
    assert not out.exists() and 'not written' in capsys.readouterr().out
    assert not [p for p in tmp_path.iterdir() if p.name.startswith('.new.zarr')]
    kept = tmp_path / 'kept.zarr'
    shutil.copytree(SAMPLE_DATASET, kept)
    before = ClipStore(kept, mode='r').n_episodes
    cli.main(['bag2dataset', str(junk), '-o', str(kept), '--workers', '1', '--no-progress'])
    assert ClipStore(kept, mode='r').n_episodes == before > 0
