"""NeuS alpha and transmittance by hand, rays, box intersection, depth-guided samples, zero crossings."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from semslam.geometry import Intrinsics, make_T
from semslam.render import (
    camera_directions,
    depth_guided_samples,
    first_zero_crossing,
    image_directions,
    neus_alpha,
    ray_box_exit,
    rays_from_pose,
    render_weights,
    transmittance,
)


def sig(x):
    return 1.0 / (1.0 + math.exp(-x))


def test_alpha_and_transmittance_by_hand():
    sdf = torch.tensor([[0.3, 0.1, -0.05, -0.2]], dtype=torch.float64)
    s = 10.0
    phi = [sig(s * v) for v in sdf[0].tolist()]
    alpha_hand = [max((phi[i] - phi[i + 1]) / phi[i], 0.0) for i in range(3)]
    alpha = neus_alpha(sdf, s)
    assert alpha.shape == (1, 3)
    np.testing.assert_allclose(alpha[0].numpy(), alpha_hand, rtol=1e-4)
    T = transmittance(alpha)
    T_hand = [1.0, 1 - alpha_hand[0], (1 - alpha_hand[0]) * (1 - alpha_hand[1])]
    np.testing.assert_allclose(T[0].numpy(), T_hand, rtol=1e-5)
    w = render_weights(sdf, s)
    np.testing.assert_allclose(w[0].numpy(), np.array(T_hand) * np.array(alpha_hand), rtol=1e-4)


def test_alpha_is_zero_where_sdf_increases_and_weights_bounded():
    sdf = torch.tensor([[-0.2, -0.1, 0.1, 0.3]])
    assert float(neus_alpha(sdf, 50.0).max()) == 0.0
    w = render_weights(torch.randn(100, 20), 30.0)
    assert bool((w >= 0).all()) and bool((w.sum(-1) <= 1 + 1e-5).all())
    with pytest.raises(ValueError, match=r"\(N, S>=2\)"):
        neus_alpha(torch.zeros(5), 1.0)


def test_rays_z_depth_parametrisation():
    intr = Intrinsics(100.0, 120.0, 20.0, 10.0, 40, 20)
    d = camera_directions(intr, torch.tensor([20.0, 30.0]), torch.tensor([10.0, 22.0]))
    torch.testing.assert_close(d, torch.tensor([[0.0, 0.0, 1.0], [0.1, 0.1, 1.0]]))
    dirs = image_directions(intr)
    assert dirs.shape == (800, 3)
    torch.testing.assert_close(dirs[1 * 40 + 3], torch.tensor([(3 - 20) / 100.0, (1 - 10) / 120.0, 1.0]))
    R = torch.tensor([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    T = torch.from_numpy(make_T(R.numpy(), [1.0, 2.0, 3.0])).float()
    o, dw = rays_from_pose(d, T)
    torch.testing.assert_close(o, torch.tensor([[1.0, 2.0, 3.0]] * 2))
    torch.testing.assert_close(dw, d @ R.T)
    # batched poses give the same
    o2, dw2 = rays_from_pose(d, T.expand(2, 4, 4))
    torch.testing.assert_close(dw2, dw)


def test_ray_box_exit():
    o = torch.tensor([[0.0, 0.0, 0.0], [0.0, 0.0, -5.0], [5.0, 5.0, 5.0]])
    d = torch.tensor([[1.0, 0.0, 0.0], [0.0, 0.0, 2.0], [1.0, 0.0, 0.0]])
    t0, t1 = ray_box_exit(o, d, torch.tensor([-1.0, -1.0, -1.0]), torch.tensor([2.0, 1.0, 1.0]))
    torch.testing.assert_close(t0[:2], torch.tensor([0.0, 2.0]))
    torch.testing.assert_close(t1[:2], torch.tensor([2.0, 3.0]))
    assert bool(t1[2] <= t0[2])  # misses


def test_depth_guided_samples():
    g = torch.Generator().manual_seed(0)
    depth = torch.tensor([2.0, 0.0, 1.0])
    near = torch.full((3,), 0.1)
    far = torch.full((3,), 5.0)
    t = depth_guided_samples(depth, near, far, n_uniform=8, n_band=16, band=0.1, perturb=True, generator=g)
    assert t.shape == (3, 24)
    assert bool((t[:, 1:] >= t[:, :-1]).all())
    # valid rays: 16 band samples inside depth +- band, everything up to depth + band
    for i, d in ((0, 2.0), (2, 1.0)):
        assert int(((t[i] >= d - 0.1) & (t[i] <= d + 0.1)).sum()) >= 16
        assert float(t[i].max()) <= d + 0.1 + 1e-6 and float(t[i].min()) >= 0.1
    # invalid depth: both sets stratified over [near, far], so each eighth holds 1 + 2 samples
    bins = torch.floor((t[1] - 0.1) / (4.9 / 8)).long()
    assert torch.bincount(bins, minlength=8).tolist() == [3] * 8


def test_first_zero_crossing():
    t = torch.linspace(0, 1, 11).expand(3, 11)
    sdf = torch.stack([0.55 - t[0], torch.full((11,), 0.2), 0.25 - (t[2] - 0.5).abs()])
    th, hit = first_zero_crossing(t, sdf)
    assert hit.tolist() == [True, False, True]
    assert float(th[0]) == pytest.approx(0.55, abs=1e-6)
    assert float(th[2]) == pytest.approx(0.75, abs=1e-6)
