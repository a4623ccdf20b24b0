"""Metrics against references: skimage SSIM / PSNR, hand-computed depth errors and IoU; LPIPS and the
perceptual loss load user weight files (random weights here: the loading and the algebra are under test)."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from skimage.metrics import peak_signal_noise_ratio, structural_similarity

from rodyn_ros.eval import metrics


def images(seed=0, noise=30):
    rng = np.random.default_rng(seed)
    a = rng.integers(0, 255, (3, 64, 64, 3), dtype=np.uint8)
    b = np.clip(a.astype(int) + rng.integers(-noise, noise, a.shape), 0, 255).astype(np.uint8)
    return a, b


def test_ssim_and_psnr_match_skimage():
    a, b = images()
    ours = metrics.ssim(torch.from_numpy(a), torch.from_numpy(b)).numpy()
    ref = [structural_similarity(x, y, channel_axis=2, gaussian_weights=True, sigma=1.5,
                                 use_sample_covariance=False, data_range=255) for x, y in zip(a, b)]
    np.testing.assert_allclose(ours, ref, rtol=1e-9)
    np.testing.assert_allclose(metrics.psnr(torch.from_numpy(a), torch.from_numpy(b)).numpy(),
                               [peak_signal_noise_ratio(x, y, data_range=255) for x, y in zip(a, b)], rtol=1e-9)
    assert float(metrics.ssim(torch.from_numpy(a[:1]), torch.from_numpy(a[:1]))) == pytest.approx(1.0)


def test_masked_psnr_counts_only_mask_pixels():
    a, b = images()
    mask = np.zeros((3, 64, 64), bool)
    mask[:, :10, :10] = True
    b2 = b.copy()
    b2[:, 10:] = 0                     # errors outside the mask do not count
    p1 = metrics.masked_psnr(torch.from_numpy(b), torch.from_numpy(a), torch.from_numpy(mask))
    p2 = metrics.masked_psnr(torch.from_numpy(b2), torch.from_numpy(a), torch.from_numpy(mask))
    np.testing.assert_allclose(p1.numpy(), p2.numpy())
    empty = metrics.masked_psnr(torch.from_numpy(b), torch.from_numpy(a), torch.zeros(3, 64, 64, dtype=torch.bool))
    assert torch.isnan(empty).all()


def test_depth_errors_on_valid_pixels_only():
    gt = torch.tensor([[[1.0, 2.0], [float('nan'), 4.0]]])
    pred = torch.tensor([[[1.1, 2.0], [3.0, float('nan')]]])
    e = metrics.depth_errors(pred, gt)
    assert float(e['absrel']) == pytest.approx((0.1 / 1.0 + 0.0) / 2)
    assert float(e['rmse']) == pytest.approx(np.sqrt(0.01 / 2))
    assert float(e['delta1']) == 1.0
    assert torch.isnan(metrics.depth_errors(pred, torch.full_like(gt, float('nan')))['absrel']).all()


def test_mask_iou():
    t = torch.zeros(2, 4, 4)
    t[0, :2] = 1
    p = torch.zeros(2, 4, 4)
    p[0, :1] = 0.9
    iou = metrics.mask_iou(p, t)
    assert iou.tolist() == [0.5, 1.0]   # the second pair is empty in both


def _random_vgg_state(taps_to=30):
    from rodyn_ros.model.vgg import VGG16Features

    torch.manual_seed(0)
    v = VGG16Features(taps=(3, 8, 15, 22, 29))
    for p in v.parameters():
        p.data.normal_(0, 0.05)
    return {f'features.{k}': t for k, t in v.features.state_dict().items()}


def test_lpips_from_weight_files(tmp_path):
    from safetensors.torch import save_file

    from rodyn_ros.eval.lpips import LPIPS

    save_file(_random_vgg_state(), str(tmp_path / 'vgg16.safetensors'))
    torch.save({f'lin{i}.model.1.weight': torch.rand(1, c, 1, 1) for i, c in enumerate((64, 128, 256, 512, 512))},
               tmp_path / 'lin.pth')
    lp = LPIPS(str(tmp_path / 'vgg16.safetensors'), str(tmp_path / 'lin.pth'))
    a, b = images()
    same = lp(torch.from_numpy(a), torch.from_numpy(a))
    diff = lp(torch.from_numpy(a), torch.from_numpy(b))
    assert torch.allclose(same, torch.zeros(3), atol=1e-7) and (diff > 0).all()
    torch.save({'lin0.model.1.weight': torch.rand(1, 3, 1, 1)}, tmp_path / 'bad.pth')
    with pytest.raises(ValueError, match='lin0.model.1.weight'):
        LPIPS(str(tmp_path / 'vgg16.safetensors'), str(tmp_path / 'bad.pth'))


def test_perceptual_loss_from_pth(tmp_path):
    from rodyn_ros.model.losses import LossConfig, PerceptualLoss

    torch.save(_random_vgg_state(), tmp_path / 'vgg16.pth')
    loss = PerceptualLoss(str(tmp_path / 'vgg16.pth'))
    x = torch.rand(2, 3, 64, 64) * 2 - 1
    assert float(loss(x, x)) == pytest.approx(0.0, abs=1e-9)
    assert float(loss(x, -x)) > 0
    with pytest.raises(ValueError, match='perceptual_weights'):
        LossConfig(perceptual=0.1)
    torch.save({'classifier.0.weight': torch.zeros(1)}, tmp_path / 'other.pth')
    with pytest.raises(ValueError, match='not a torchvision vgg16'):
        PerceptualLoss(str(tmp_path / 'other.pth'))
