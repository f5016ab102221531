"""The semantic SDF field: shapes, initial SDF, gradients reach every part, finite-difference normals."""

from __future__ import annotations

import pytest
import torch

from semslam.field import FieldSpec, HashGridSpec, SemanticSDFField


def small_field() -> SemanticSDFField:
    torch.manual_seed(0)
    spec = FieldSpec(grid=HashGridSpec(levels=4, log2_table_size=10, base_resolution=4, finest_resolution=32),
                     sdf_hidden=16, color_hidden=16, semantic_hidden=16, init_sdf=0.1)
    return SemanticSDFField(spec, [-1.0, -2.0, 0.0], [1.0, 2.0, 1.0])


def test_shapes_and_ranges():
    f = small_field()
    p = torch.rand(50, 3) * 2 - 1
    out = f(p)
    assert out["sdf"].shape == (50,) and out["rgb"].shape == (50, 3) and out["sem"].shape == (50, 3)
    assert bool(((out["rgb"] >= 0) & (out["rgb"] <= 1)).all())
    sdf, geo = f.sdf_and_feature(p)
    assert geo.shape == (50, 15)
    # layer counts of the paper: SDF 1 hidden layer, colour 3, semantic 2
    assert sum(isinstance(m, torch.nn.Linear) for m in f.sdf_net) == 2
    assert sum(isinstance(m, torch.nn.Linear) for m in f.color_net) == 4
    assert sum(isinstance(m, torch.nn.Linear) for m in f.semantic_net) == 3


def test_leaky_hidden_units_pass_a_gradient_below_zero():
    # a ReLU unit pushed below 0 on every input gets no gradient again (dead); a leaky one does
    from semslam.field.mlp import make_mlp

    for slope, alive in ((0.0, False), (0.05, True)):
        torch.manual_seed(0)
        net = make_mlp(4, 8, 2, 3, negative_slope=slope)
        with torch.no_grad():
            net[0].bias[0] = -100.0  # unit 0 of the first hidden layer: below 0 on every input
        net(torch.rand(64, 4)).sum().backward()
        assert (float(net[0].weight.grad[0].abs().sum()) > 0) == alive
        assert all(isinstance(m, torch.nn.LeakyReLU if slope else torch.nn.ReLU) for m in net[1:-1:2])
    with pytest.raises(ValueError, match="negative_slope"):
        make_mlp(4, 8, 1, 3, negative_slope=1.0)
    spec = FieldSpec(grid=HashGridSpec(levels=2, log2_table_size=8, base_resolution=4, finest_resolution=8),
                     sdf_hidden=8, color_hidden=8, semantic_hidden=8, negative_slope=0.05)
    f = SemanticSDFField(spec, [0.0, 0.0, 0.0], [1.0, 1.0, 1.0])
    assert all(m.negative_slope == 0.05 for net in (f.sdf_net, f.color_net, f.semantic_net)
               for m in net if isinstance(m, torch.nn.LeakyReLU))


def test_initial_sdf_is_free_space():
    f = small_field()
    sdf = f.sdf(torch.rand(1000, 3)).detach()
    assert abs(float(sdf.mean()) - 0.1) < 0.02 and bool((sdf > 0).all())


def test_gradients_reach_table_and_all_heads():
    f = small_field()
    out = f(torch.rand(200, 3))
    (out["sdf"].sum() + out["rgb"].sum() + out["sem"].sum()).backward()
    for name, p in f.named_parameters():
        assert p.grad is not None and float(p.grad.abs().sum()) > 0, name


def test_normalise_maps_bounds_into_unit_cube_isotropically():
    f = small_field()
    u = f.normalise(torch.tensor([[-1.0, -2.0, 0.0], [1.0, 2.0, 1.0]]))
    torch.testing.assert_close(u, torch.tensor([[0.0, 0.0, 0.0], [0.5, 1.0, 0.25]]))
    assert f.finest_cell_m == pytest.approx(4.0 / 32)


def test_finite_difference_gradient_of_a_linear_sdf():
    f = small_field()
    # sdf_gradient differentiates whatever ``sdf`` is: check it on a known linear function.
    f.sdf = lambda p: 0.3 * p[:, 0] + 0.1 * p[:, 2]  # type: ignore[method-assign]
    g = f.sdf_gradient(torch.rand(10, 3), eps=1e-2)
    torch.testing.assert_close(g, torch.tensor([[0.3, 0.0, 0.1]]).expand(10, 3), atol=1e-5, rtol=1e-4)


def test_bad_bounds():
    with pytest.raises(ValueError, match="max > min"):
        SemanticSDFField(
            FieldSpec(grid=HashGridSpec(levels=2, log2_table_size=8, base_resolution=2, finest_resolution=4)),
            [0, 0, 0],
            [1, 0, 1],
        )
