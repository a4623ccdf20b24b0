"""FVD: the Fréchet distance against closed forms, and the plain-torch I3D loading weights by path."""
from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg
import torch
from safetensors.torch import save_file

from rodyn_ros.eval.fvd import I3D, frechet_distance, fvd_from_features, i3d_features, load_i3d
from rodyn_ros.model.checkpoint import CheckpointError


def test_frechet_distance_of_gaussians_matches_the_closed_forms():
    rng = np.random.default_rng(0)
    mu1, mu2 = rng.normal(size=5), rng.normal(size=5)
    a, b = rng.uniform(0.1, 2, 5), rng.uniform(0.1, 2, 5)
    # diagonal (and, after a shared rotation, commuting) covariances: sum (sqrt a - sqrt b)^2
    closed = ((mu1 - mu2) ** 2).sum() + ((np.sqrt(a) - np.sqrt(b)) ** 2).sum()
    assert frechet_distance(mu1, np.diag(a), mu2, np.diag(b)) == pytest.approx(closed, rel=1e-10)
    q, _ = np.linalg.qr(rng.normal(size=(5, 5)))
    assert frechet_distance(mu1, q @ np.diag(a) @ q.T, mu2, q @ np.diag(b) @ q.T) == pytest.approx(closed, rel=1e-8)
    # general covariances: the textbook formula with a matrix square root
    s1 = rng.normal(size=(5, 5))
    s2 = rng.normal(size=(5, 5))
    c1, c2 = s1 @ s1.T, s2 @ s2.T
    ref = ((mu1 - mu2) ** 2).sum() + np.trace(c1 + c2 - 2 * scipy.linalg.sqrtm(c1 @ c2).real)
    assert frechet_distance(mu1, c1, mu2, c2) == pytest.approx(ref, rel=1e-6)
    assert frechet_distance(mu1, c1, mu1, c1) == pytest.approx(0.0, abs=1e-8)


def test_fvd_from_samples_converges_to_the_distance_of_the_generating_gaussians():
    rng = np.random.default_rng(1)
    mu1, mu2 = np.zeros(3), np.array([1.0, -0.5, 0.25])
    a, b = np.array([1.0, 0.5, 2.0]), np.array([0.25, 1.0, 1.0])
    x = rng.normal(size=(40000, 3)) * np.sqrt(a) + mu1
    y = rng.normal(size=(40000, 3)) * np.sqrt(b) + mu2
    closed = ((mu1 - mu2) ** 2).sum() + ((np.sqrt(a) - np.sqrt(b)) ** 2).sum()
    assert fvd_from_features(x, y) == pytest.approx(closed, rel=0.03)
    with pytest.raises(ValueError, match='at least 2'):
        fvd_from_features(x[:1], y)


def test_i3d_loads_safetensors_by_path_and_embeds_clips(tmp_path):
    torch.manual_seed(0)
    net = I3D()
    sd = net.state_dict()
    # the module names of the common PyTorch I3D port, so its weights convert one to one
    for key in ('Conv3d_1a_7x7.conv3d.weight', 'Conv3d_1a_7x7.bn.running_var', 'Mixed_3b.b1b.conv3d.weight',
                'Mixed_5c.b3b.bn.weight', 'logits.conv3d.weight', 'logits.conv3d.bias'):
        assert key in sd, key
    assert tuple(sd['Conv3d_1a_7x7.conv3d.weight'].shape) == (64, 3, 7, 7, 7)
    assert tuple(sd['logits.conv3d.weight'].shape) == (400, 1024, 1, 1, 1)
    path = tmp_path / 'i3d.safetensors'
    save_file({k: v.contiguous() for k, v in sd.items()}, str(path))
    loaded = load_i3d(path)
    clips = torch.randint(0, 256, (3, 8, 16, 16, 3), dtype=torch.uint8)
    f = i3d_features(loaded, clips, size=32)
    assert f.shape == (3, 400) and np.isfinite(f).all()
    np.testing.assert_allclose(f, i3d_features(net.eval(), clips, size=32), rtol=1e-5, atol=1e-5)
    assert fvd_from_features(f, f) == pytest.approx(0.0, abs=1e-6)
    broken = {k: v for k, v in sd.items() if k != 'Mixed_4b.b0.conv3d.weight'}
    save_file({k: v.contiguous() for k, v in broken.items()}, str(tmp_path / 'broken.safetensors'))
    with pytest.raises(CheckpointError, match='missing'):
        load_i3d(tmp_path / 'broken.safetensors')
    (tmp_path / 'i3d.pt').write_bytes(b'not a pickle we would ever load')
    with pytest.raises(CheckpointError, match='safetensors'):
        load_i3d(tmp_path / 'i3d.pt')
