"""The mask sources (values and validity, the `none` fallback included) and what the serving core hands to the
world model and makes of its output: metres in, metres out, masks {0, 1}; no DDS."""
from __future__ import annotations

from types import SimpleNamespace as N

import numpy as np
import pytest
import torch

from rodyn_ros.serving.history import Observation
from rodyn_ros.serving.masks import LearnedMaskSource, MaskSource, TopicMaskSource, make_mask_source
from rodyn_ros.serving.predictor_core import PredictorCore

MS = 1_000_000


def obs(t: int, mask: np.ndarray | None = None, depth_m: float = 0.9, size: int = 8) -> Observation:
    rgb = np.full((size, size, 3), 10 * t, np.uint8)
    return Observation(t * 50 * MS, rgb, np.full((size, size), depth_m, np.float32),
                       np.array([0.1 * t, 0.2, 0.3, 0, 0, 0, 1.0]), 0.5 + t, mask)


def test_none_source_marks_every_mask_absent():
    masks, valid = make_mask_source('none').masks([obs(0), obs(1), obs(2)])
    assert masks.shape == (3, 8, 8) and masks.dtype == np.uint8
    assert not masks.any(), 'the fallback has no mask: all zeros'
    assert valid.dtype == bool and valid.shape == (3,) and not valid.any(), 'and says so: mask_valid false'


def test_topic_source_passes_masks_through_and_marks_missing_ones_invalid():
    m0 = np.zeros((8, 8), np.uint8)
    m0[2:5, 1:3] = 1
    m2 = np.eye(8, dtype=np.uint8)
    src = make_mask_source('topic')
    assert isinstance(src, TopicMaskSource)
    masks, valid = src.masks([obs(0, m0), obs(1, None), obs(2, m2)])
    assert valid.tolist() == [True, False, True]
    assert np.array_equal(masks[0], m0) and np.array_equal(masks[2], m2) and not masks[1].any()
    masks, valid = src.masks([obs(0), obs(1)])              # the segmentation node never published
    assert not valid.any() and not masks.any()
    assert len(src.latency.values) == 2                     # timed for /diagnostics


def test_learned_source_thresholds_the_net_probabilities():
    src = LearnedMaskSource.__new__(LearnedMaskSource)       # a stub net: known probabilities, no checkpoint
    MaskSource.__init__(src)
    seen = {}

    def predict(rgb, depth):
        seen['rgb'], seen['depth'] = rgb, depth
        p = torch.zeros(rgb.shape[0], 8, 8)
        p[:, 0, :3] = torch.tensor([0.2, 0.5, 0.7])
        p[1, 4, 4] = 0.99
        return p

    src.net, src.device = N(predict=predict), 'cpu'
    masks, valid = src.masks([obs(0, depth_m=0.9), obs(1, depth_m=1.5)])
    assert valid.tolist() == [True, True] and masks.dtype == np.uint8
    assert masks[:, 0, :3].tolist() == [[0, 0, 1], [0, 0, 1]]                 # > 0.5 only
    assert masks.sum() == 3 and masks[1, 4, 4] == 1
    assert seen['rgb'].dtype == torch.uint8 and seen['rgb'][1, 0, 0, 0] == 10   # the frames, unchanged
    assert torch.allclose(seen['depth'][:, 0, 0], torch.tensor([0.9, 1.5]))     # metres


def test_learned_source_from_a_checkpoint(tmp_path):
    from tiny_models import write_tiny_checkpoints

    _, mask_ckpt = write_tiny_checkpoints(tmp_path)
    src = make_mask_source('learned', mask_ckpt)
    frames = [obs(t, size=64) for t in range(3)]
    masks, valid = src.masks(frames)
    assert masks.shape == (3, 64, 64) and set(np.unique(masks)) <= {0, 1} and valid.all()
    with torch.no_grad():
        prob = src.net.predict(torch.from_numpy(np.stack([o.rgb for o in frames])),
                               torch.from_numpy(np.stack([o.depth for o in frames]))).numpy()
    assert np.array_equal(masks, (prob > 0.5).astype(np.uint8))


def test_mask_source_choices_fail_clearly():
    with pytest.raises(ValueError, match="mask_source 'learned' needs mask_checkpoint"):
        make_mask_source('learned', None)
    with pytest.raises(ValueError, match=r"mask_source must be one of \('topic', 'learned', 'kinematic', 'none'\)"):
        make_mask_source('segment-anything')
    with pytest.raises(ValueError, match="mask_source 'kinematic' needs"):
        make_mask_source('kinematic')


class RecordingModel:
    """Stands in for WorldModel: records what it was handed, returns known frames (depth 1.5 m, mask prob)."""
    context_frames = 2

    def __init__(self, rate_hz=20.0):
        self.data_info = {'rate_hz': rate_hz}
        self.calls = []

    def rollout(self, context, plan, n_samples=1, temperature=1.0, top_k=None, seed=0, passes=None):
        self.calls.append(dict(context=context, plan=plan, n_samples=n_samples, temperature=temperature,
                               top_k=top_k, seed=seed, passes=passes))
        b, h = plan.shape[:2]
        size = context['rgb'].shape[2]
        prob = torch.zeros(b, n_samples, h, size, size)
        prob[..., 0, 0] = 0.9
        prob[..., 0, 1] = 0.4
        return N(rgb=torch.full((b, n_samples, h, size, size, 3), 7, dtype=torch.uint8),
                 depth=torch.full((b, n_samples, h, size, size), 1.5), mask=prob,
                 reward=torch.zeros(b, n_samples, h))


def test_core_hands_the_model_metres_and_publishes_metres():
    """A 16UC1 frame of 900 mm everywhere, decoded as the node decodes it, reaches the model as 0.9 m; the
    model's depth (1.5 m) comes back as 1.5 m, not scaled; masks become {0, 1}; stamps at the model rate."""
    from sensor_msgs.msg import Image
    from std_msgs.msg import Header

    from msg_adapters import numpy_to_image
    from rodyn_ros.data.decode import decode_depth

    msg = numpy_to_image(np.full((48, 64), 900, np.uint16), '16UC1', Image, Header())
    depth, src = decode_depth(msg, (32, 32), 0.001)
    assert src == (64, 48)
    context = []
    for t in range(2):
        o = obs(t, size=32)
        o.depth = depth
        context.append(o)
    model = RecordingModel()
    core = PredictorCore(model, make_mask_source('none'), horizon=3, samples=2, temperature=0.5, top_k=7, seed=11)
    plan = np.tile(np.arange(8, dtype=np.float32), (3, 1))
    pred = core.predict(context, plan)
    got = model.calls[0]['context']
    assert got['depth'].shape == (1, 2, 32, 32) and got['depth'].dtype == torch.float32
    np.testing.assert_allclose(got['depth'].numpy(), 0.9, rtol=1e-6)            # 900 mm -> 0.9 m
    assert got['rgb'].dtype == torch.uint8 and got['rgb'][0, 1, 0, 0, 0] == 10
    assert not got['robot_mask_valid'].any() and not got['robot_mask'].any()    # mask_source none
    np.testing.assert_allclose(got['ee_pose'][0, :, 0].numpy(), [0.0, 0.1], atol=1e-7)
    np.testing.assert_allclose(got['gripper'][0].numpy(), [0.5, 1.5])
    assert torch.equal(model.calls[0]['plan'], torch.from_numpy(plan)[None])
    assert (model.calls[0]['n_samples'], model.calls[0]['temperature'], model.calls[0]['top_k'],
            model.calls[0]['seed']) == (2, 0.5, 7, 11)
    assert pred.depth.shape == (2, 3, 32, 32) and pred.depth.dtype == np.float32
    np.testing.assert_allclose(pred.depth, 1.5)                                  # metres out
    assert pred.rgb.dtype == np.uint8 and (pred.rgb == 7).all()
    assert pred.mask.dtype == np.uint8 and pred.mask[..., 0, 0].all() and not pred.mask[..., 0, 1].any()
    assert set(np.unique(pred.mask)) == {0, 1}
    assert pred.stamps == [context[-1].stamp + j * 50 * MS for j in (1, 2, 3)] and pred.seed == 11
    assert core.predict(context, plan).seed == 12 and model.calls[1]['seed'] == 12   # seed + call index


def test_core_needs_a_known_frame_rate():
    with pytest.raises(ValueError, match='rate_hz is 0'):
        PredictorCore(RecordingModel(rate_hz=0), MaskSource(), horizon=2)
    with pytest.raises(ValueError, match='rate_hz is -20'):
        PredictorCore(RecordingModel(rate_hz=-20), MaskSource(), horizon=2)
    assert PredictorCore(RecordingModel(rate_hz=0), MaskSource(), horizon=2, frame_dt_s=0.1).dt_s == 0.1
