"""Shape checks at the public entry points: a wrong shape fails at the boundary, naming the argument."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh

from semslam.field import FieldSpec, HashGridSpec, SemanticSDFField
from semslam.geometry import Intrinsics
from semslam.geometry.shapes import check_shape, format_shape
from semslam.mapping.config import MappingConfig
from semslam.mapping.mapper import Mapper, MapperError, compute_losses, depth_edge_pixels, pose_correction
from semslam.mapping.meshing import MeshingError, cull_outside_frusta, evaluate_on_points
from semslam.render import band_samples, march, ray_box_exit, rays_from_pose, render_rays


def small_field() -> SemanticSDFField:
    torch.manual_seed(0)
    spec = FieldSpec(grid=HashGridSpec(levels=2, log2_table_size=8, base_resolution=2, finest_resolution=8),
                     sdf_hidden=8, color_hidden=8, semantic_hidden=8)
    return SemanticSDFField(spec, [-1.0, -1.0, -1.0], [1.0, 1.0, 1.0])


@pytest.mark.parametrize("make", [np.zeros, torch.zeros], ids=["numpy", "torch"])
def test_check_shape_accepts_binds_and_rejects(make):
    dims = check_shape("f", "points", make((5, 3)), ("N", 3))
    assert dims == {"N": 5}
    # a name bound by one array holds for the next; the dict is returned for chaining
    assert check_shape("f", "t", make((5, 8)), ("N", "S>=2"), dims) is dims and dims == {"N": 5, "S": 8}
    check_shape("f", "v", make((5, 8, 2, 2)), ("N", "S", ...), dims)  # ... = any further axes
    check_shape("f", "scalar_rest", make((5,)), ("N", ...), dims)
    with pytest.raises(ValueError, match=r"^f: points must have shape \(N, 3\), got \(5, 4\)$"):
        check_shape("f", "points", make((5, 4)), ("N", 3))
    with pytest.raises(ValueError, match=r"^f: points must have shape \(N, 3\), got \(15,\)$"):
        check_shape("f", "points", make((15,)), ("N", 3))
    with pytest.raises(ValueError, match=r"^f: dirs must have shape \(N, 3\) with N = 5, got \(4, 3\)$"):
        check_shape("f", "dirs", make((4, 3)), ("N", 3), dims)
    with pytest.raises(ValueError, match=r"must have shape \(N, S>=2\), got \(5, 1\)"):
        check_shape("f", "t", make((5, 1)), ("N", "S>=2"))
    with pytest.raises(ValueError, match=r"must have shape \(N, S, \.\.\.\) with N = 5, S = 8, got \(5,\)"):
        check_shape("f", "v", make((5,)), ("N", "S", ...), dims)
    with pytest.raises(ValueError, match=r"must have shape \(4, 4\), got \(1, 4, 4\)"):
        check_shape("f", "T", make((1, 4, 4)), (4, 4))
    # a failed check leaves the names it would have bound unbound
    fresh = {}
    with pytest.raises(ValueError):
        check_shape("f", "x", make((2, 3, 4)), ("A", "B", 5), fresh)
    assert fresh == {}
    with pytest.raises(MapperError, match="f: x must be an array of shape"):
        check_shape("f", "x", [1.0, 2.0], ("N",), error=MapperError)


def test_check_shape_reads_only_the_shape():
    # a meta tensor has no data: a check that copied or synced would fail on it
    check_shape("f", "x", torch.empty(7, 3, device="meta"), ("N", 3))
    assert format_shape(("N",)) == "(N,)" and format_shape(("N", 3, ...)) == "(N, 3, ...)"


def test_field_entry_points_name_the_argument():
    f = small_field()
    with pytest.raises(ValueError, match=r"sdf_and_feature: points must have shape \(N, 3\), got \(10, 4\)"):
        f.sdf_and_feature(torch.rand(10, 4))
    with pytest.raises(ValueError, match=r"normalise: points must have shape \(N, 3\), got \(3,\)"):
        f.normalise(torch.rand(3))
    with pytest.raises(ValueError, match=r"sdf_gradient: points must have shape \(N, 3\)"):
        f.sdf_gradient(torch.rand(2, 5, 3))
    with pytest.raises(ValueError, match=r"color: geo must have shape \(N, G\) with G = 15, got \(4, 14\)"):
        f.color(torch.rand(4, 14))
    with pytest.raises(ValueError, match=r"semantic: geo must have shape \(N, G\) with G = 15"):
        f.semantic(torch.rand(4, 3))
    with pytest.raises(ValueError, match=r"HashGridEncoding.forward: x must have shape \(N, 3\)"):
        f.encoding(torch.rand(4, 2))
    # the right shapes still go through
    assert f.color(f.sdf_and_feature(torch.rand(4, 3))[1]).shape == (4, 3)


def test_render_entry_points_check_shapes_and_agreement():
    f = small_field()
    o, d, t = torch.zeros(8, 3), torch.rand(8, 3), torch.linspace(0.1, 1.0, 6).expand(8, 6)
    assert render_rays(f, o, d, t, 10.0)["rgb"].shape == (8, 3)
    with pytest.raises(ValueError, match=r"render_rays: dirs must have shape \(N, 3\) with N = 8, got \(7, 3\)"):
        render_rays(f, o, d[:7], t, 10.0)
    with pytest.raises(ValueError, match=r"render_rays: t must have shape \(N, S>=2\) with N = 8, got \(8,\)"):
        render_rays(f, o, d, t[:, 0], 10.0)
    with pytest.raises(ValueError, match=r"render_rays: t must have shape \(N, S>=2\) with N = 8, got \(8, 1\)"):
        render_rays(f, o, d, t[:, :1], 10.0)
    with pytest.raises(ValueError, match=r"ray_box_exit: bmin must have shape \(3,\), got \(1, 3\)"):
        ray_box_exit(o, d, f.bounds_min[None], f.bounds_max)
    with pytest.raises(ValueError, match=r"rays_from_pose: T_frame_cam must have shape \(N, 4, 4\) with N = 8"):
        rays_from_pose(d, torch.eye(4).expand(3, 4, 4))
    with pytest.raises(ValueError, match=r"march: t1 must have shape \(N,\) with N = 8, got \(8, 1\)"):
        march(f.sdf, o, d, torch.zeros(8), torch.ones(8, 1), 4)
    with pytest.raises(ValueError, match=r"band_samples: hit must have shape \(N,\) with N = 8, got \(4,\)"):
        band_samples(torch.zeros(8), torch.zeros(4, dtype=torch.bool), torch.zeros(8), torch.ones(8), 4, 0.1)


def test_mapping_entry_points_check_shapes():
    with pytest.raises(ValueError, match=r"pose_correction: xi must have shape \(6,\), got \(1, 6\)"):
        pose_correction(torch.zeros(1, 6))
    with pytest.raises(ValueError, match=r"depth_edge_pixels: depth must have shape \(H, W\), got \(1, 4, 4\)"):
        depth_edge_pixels(np.ones((1, 4, 4), np.float32), 0.1, 1)
    with pytest.raises(MeshingError, match=r"evaluate_on_points: points must have shape \(N, 3\), got \(4, 2\)"):
        evaluate_on_points(lambda p: p[:, 0], np.zeros((4, 2), np.float32), None, 16, "sdf_fn")
    intr = Intrinsics(20.0, 20.0, 7.5, 5.5, 16, 12)
    with pytest.raises(MeshingError, match=r"depths must have shape \(K, H, W\) with K = 1, got \(2, 12, 16\)"):
        cull_outside_frusta(trimesh.creation.box(), np.eye(4)[None], intr, depths=np.ones((2, 12, 16)))
    cfg = MappingConfig(profile="cpu", rays_per_step=32, hash_levels=2, hash_log2_table_size=8,
                        hash_finest_resolution=16, n_uniform=4, n_band=4)
    m = Mapper(cfg, intr, [-2.0] * 3, [2.0] * 3)
    with pytest.raises(MapperError, match=r"Mapper.sdf: points_world must have shape \(N, 3\), got \(5, 2\)"):
        m.sdf(np.zeros((5, 2), np.float32))
    m.add_keyframe(0, np.full((12, 16, 3), 128, np.uint8), np.full((12, 16), 1.5, np.float32), np.eye(4))
    batch = m.sample_batch()
    compute_losses(m.field, m.sharpness(), batch, m.cfg)
    batch["depth"] = batch["depth"][:-1]
    with pytest.raises(ValueError, match=r"compute_losses: batch\['depth'\] must have shape \(N,\) with N = 32"):
        compute_losses(m.field, m.sharpness(), batch, m.cfg)
