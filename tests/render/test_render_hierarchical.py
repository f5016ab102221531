"""Inverse-CDF sampling and the coarse-to-fine sampler of rays without depth."""

from __future__ import annotations

import pytest
import torch

from semslam.render.neus import render_weights
from semslam.render.sampling import hierarchical_samples, sample_pdf, stratified


def gen(seed=0):
    g = torch.Generator()
    g.manual_seed(seed)
    return g


def test_sample_pdf_follows_the_weights():
    bins = torch.linspace(0.0, 4.0, 9).repeat(3, 1)  # 8 bins of 0.5
    w = torch.zeros(3, 8)
    w[0, 5] = 1.0  # all the mass in [2.5, 3.0]
    w[1] = 1.0  # uniform
    w[2, 1], w[2, 6] = 3.0, 1.0  # three quarters in [0.5, 1.0], one in [3.0, 3.5]
    t = sample_pdf(bins, w, 400, perturb=True, generator=gen())
    assert t.shape == (3, 400)
    assert bool((t[:, 1:] >= t[:, :-1]).all())  # stratified u: sorted draws
    assert float(t.min()) >= 0.0 and float(t.max()) <= 4.0
    assert float(((t[0] >= 2.5) & (t[0] <= 3.0)).float().mean()) > 0.99
    hist = torch.histc(t[1], bins=8, min=0.0, max=4.0)
    assert float(hist.min()) >= 45 and float(hist.max()) <= 55
    first = float(((t[2] >= 0.5) & (t[2] <= 1.0)).float().mean())
    second = float(((t[2] >= 3.0) & (t[2] <= 3.5)).float().mean())
    assert first == pytest.approx(0.75, abs=0.02) and second == pytest.approx(0.25, abs=0.02)
    # without weights (a field with no surface yet) the range is sampled uniformly; no perturbation:
    # the CDF's quantile centres, deterministic
    t0 = sample_pdf(bins[:1], torch.zeros(1, 8), 8, perturb=False)
    torch.testing.assert_close(t0, torch.linspace(0.25, 3.75, 8)[None], atol=1e-4, rtol=0)


def test_sample_pdf_gives_no_gradient_to_the_weights():
    w = torch.rand(2, 5, requires_grad=True)
    t = sample_pdf(torch.linspace(0, 1, 6).repeat(2, 1), w, 7, generator=gen())
    assert not t.requires_grad


def test_hierarchical_samples_gather_at_the_first_surface():
    """A wall at t = 2.3 on rays over [0.5, 4.5]: the importance samples land within a coarse interval
    of it, the coarse ones stay, all sorted and inside the range."""
    n, n_c, n_i = 64, 16, 24
    t0, t1 = torch.full((n,), 0.5), torch.full((n,), 4.5)
    tc = stratified(t0, t1, n_c, True, gen(1))
    sdf = 2.3 - tc  # the SDF of the wall along the ray (positive in front)
    t = hierarchical_samples(tc, sdf, 20.0, n_i, True, gen(2))
    assert t.shape == (n, n_c + n_i)
    assert bool((t[:, 1:] >= t[:, :-1]).all())
    assert float(t.min()) >= 0.5 and float(t.max()) <= 4.5
    # the union: every coarse sample is still there
    for i in range(n):
        assert bool(torch.isin(tc[i], t[i]).all())
    spacing = 4.0 / n_c
    near_wall = ((t - 2.3).abs() <= spacing).sum(1).float()
    # about one or two coarse samples lie that close; nearly every importance sample does
    assert float(near_wall.mean()) > 0.9 * n_i, near_wall.mean()
    # the pdf was the coarse pass's NeuS weights: their mass sits at the interval with the crossing
    w = render_weights(sdf, 20.0)
    assert bool(((w.argmax(1) - ((tc < 2.3).sum(1) - 1)).abs() <= 1).all())


def test_hierarchical_samples_edge_cases():
    tc = torch.linspace(0.1, 1.0, 8).repeat(4, 1)
    flat = hierarchical_samples(tc, torch.full_like(tc, 0.5), 50.0, 8, perturb=False)
    # no surface (a constant SDF): the extra samples spread over the whole range
    assert flat.shape == (4, 16) and float((flat[:, 1:] - flat[:, :-1]).max()) < 0.2
    assert torch.equal(hierarchical_samples(tc, tc, 10.0, 0), tc)
    with pytest.raises(ValueError, match=r"\(N, S>=2\)"):
        hierarchical_samples(tc, tc[:, :3], 10.0, 4)
    with pytest.raises(ValueError, match=r"\(N, S>=2\)"):
        hierarchical_samples(tc[:, :1], tc[:, :1], 10.0, 4)
