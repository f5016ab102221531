"""Marching-cubes meshing, colouring, semantic colouring, frustum culling and PLY output."""

import numpy as np
import pytest
import trimesh

from semslam.geometry import Intrinsics
from semslam.mapping.meshing import (
    MeshingError,
    color_vertices,
    color_vertices_by_labels,
    cull_outside_frusta,
    extract_mesh,
    semantic_mesh,
    vertex_labels,
    write_ply,
)
from semslam.semantics.palette import Palette


def sphere_sdf(p: np.ndarray, r: float = 0.5, c=(0.1, -0.2, 0.3)) -> np.ndarray:
    return np.linalg.norm(p - np.asarray(c, np.float32), axis=1) - r


def box_sdf(p: np.ndarray, half=(0.3, 0.2, 0.4)) -> np.ndarray:
    q = np.abs(p) - np.asarray(half, np.float32)
    outside = np.linalg.norm(np.maximum(q, 0.0), axis=1)
    return outside + np.minimum(q.max(axis=1), 0.0)


@pytest.mark.parametrize("voxel", [0.01, 0.037])
def test_sphere_area_volume_and_outward_normals(voxel):
    r = 0.5
    lo, hi = np.array([-0.5, -0.8, -0.3]), np.array([0.7, 0.4, 0.9])
    m = extract_mesh(sphere_sdf, lo, hi, voxel, chunk=50_000)
    assert m.area == pytest.approx(4 * np.pi * r**2, rel=0.02)
    assert m.volume == pytest.approx(4 / 3 * np.pi * r**3, rel=0.03)  # > 0: faces wound outward
    assert m.is_watertight
    d = np.linalg.norm(m.vertices - [0.1, -0.2, 0.3], axis=1)
    assert np.abs(d - r).max() < 0.1 * voxel + 1e-3  # world coordinates, on the surface
    n = m.face_normals
    out = (m.triangles_center - [0.1, -0.2, 0.3]) / r
    dots = np.sum(n * out, axis=1)
    # a handful of sliver faces (area ~1e-15) have zero normals in trimesh; none points inward
    assert np.all(dots >= 0) and np.mean(dots > 0.9) > 0.999


def test_box_area_chunk_independent():
    half = (0.3, 0.2, 0.4)
    m = extract_mesh(box_sdf, [-0.5] * 3, [0.5] * 3, 0.01, chunk=4096)
    area = 8 * (half[0] * half[1] + half[1] * half[2] + half[0] * half[2])
    # marching cubes rounds the box's edges by under a voxel
    assert m.area == pytest.approx(area, rel=0.02)
    m2 = extract_mesh(box_sdf, [-0.5] * 3, [0.5] * 3, 0.01, chunk=1 << 20)
    assert np.allclose(m.vertices, m2.vertices) and np.array_equal(m.faces, m2.faces)


def test_no_surface_gives_empty_mesh():
    m = extract_mesh(lambda p: np.ones(len(p), np.float32), [0, 0, 0], [1, 1, 1], 0.1)
    assert len(m.faces) == 0


def test_extract_mesh_errors():
    with pytest.raises(MeshingError, match="3-vectors"):
        extract_mesh(sphere_sdf, [0, 0], [1, 1], 0.1)
    with pytest.raises(MeshingError, match="exceed"):
        extract_mesh(sphere_sdf, [0, 0, 0], [1, -1, 1], 0.1)
    with pytest.raises(MeshingError, match="voxel_size"):
        extract_mesh(sphere_sdf, [0, 0, 0], [1, 1, 1], 0.0)
    with pytest.raises(MeshingError, match=r"sdf_fn returned shape \(\d+, 2\)"):
        extract_mesh(lambda p: np.zeros((len(p), 2)), [0, 0, 0], [1, 1, 1], 0.1)
    with pytest.raises(MeshingError, match="non-finite"):
        extract_mesh(lambda p: np.full(len(p), np.nan), [0, 0, 0], [1, 1, 1], 0.1)


def test_vertex_colours_and_semantic_mesh(tmp_path):
    m = extract_mesh(sphere_sdf, [-0.5, -0.8, -0.3], [0.7, 0.4, 0.9], 0.05)
    lo, hi = np.array([-0.4, -0.7, -0.2]), np.array([0.6, 0.3, 0.8])
    col = color_vertices(m, lambda p: (p - lo) / (hi - lo), chunk=100)  # colour = position in the box
    assert col.visual.vertex_colors.shape == (len(m.vertices), 4)
    expected = np.clip((m.vertices - lo) / (hi - lo), 0, 1) * 255
    assert np.abs(col.visual.vertex_colors[:, :3] - expected).max() <= 0.51
    assert len(m.visual.vertex_colors) == 0 or not np.array_equal(m.visual.vertex_colors, col.visual.vertex_colors)
    # classes by height: below the centre = 2, above = 5; rendered colours carry a little noise
    pal = Palette.create(8)
    truth = np.where(m.vertices[:, 2] < 0.3, 2, 5)

    def semantic_fn(p):
        lab = np.where(p[:, 2] < 0.3, 2, 5)
        return pal.colours_float[lab] + 0.02

    labels = vertex_labels(m, semantic_fn, pal)
    assert np.array_equal(labels, truth)
    sm = semantic_mesh(m, semantic_fn, pal)
    assert np.array_equal(sm.visual.vertex_colors[:, :3], pal.colours[truth])
    path = tmp_path / "out" / "mesh_semantic.ply"
    write_ply(sm, path)
    back = trimesh.load(path, process=False)
    assert len(back.vertices) == len(sm.vertices)
    assert np.array_equal(back.visual.vertex_colors[:, :3], pal.colours[truth])
    with pytest.raises(MeshingError, match="one per vertex"):
        color_vertices_by_labels(m, truth[:-1], pal)
    with pytest.raises(MeshingError, match="color_fn returned shape"):
        color_vertices(m, lambda p: np.zeros((len(p), 4)))


def test_cull_removes_faces_behind_and_outside_a_camera():
    intr = Intrinsics(fx=100, fy=100, cx=49.5, cy=39.5, width=100, height=80)
    T = np.eye(4)  # camera at the origin looking along +z
    front = trimesh.creation.icosphere(subdivisions=2, radius=0.1).apply_translation([0, 0, 2.0])
    behind = trimesh.creation.icosphere(subdivisions=2, radius=0.1).apply_translation([0, 0, -2.0])
    aside = trimesh.creation.icosphere(subdivisions=2, radius=0.1).apply_translation([3.0, 0, 2.0])
    far = trimesh.creation.icosphere(subdivisions=2, radius=0.1).apply_translation([0, 0, 20.0])
    scene = trimesh.util.concatenate([front, behind, aside, far])
    scene.visual.vertex_colors = np.tile([10, 20, 30, 255], (len(scene.vertices), 1)).astype(np.uint8)
    kept = cull_outside_frusta(scene, T[None], intr, max_depth=10.0)
    assert len(kept.faces) == len(front.faces)
    assert np.all(np.abs(kept.vertices[:, 2] - 2.0) <= 0.1 + 1e-9)
    assert len(kept.vertices) == len(front.vertices)
    assert np.all(kept.visual.vertex_colors[:, :3] == [10, 20, 30])
    # a second keyframe turned around sees the sphere behind the first one
    T2 = np.eye(4)
    T2[:3, :3] = np.diag([-1.0, 1.0, -1.0])
    both = cull_outside_frusta(scene, np.stack([T, T2]), intr, max_depth=10.0)
    assert len(both.faces) == len(front.faces) + len(behind.faces)


def test_cull_with_depth_drops_what_is_hidden_behind_the_measured_surface():
    intr = Intrinsics(fx=100, fy=100, cx=49.5, cy=39.5, width=100, height=80)
    near_s = trimesh.creation.icosphere(subdivisions=2, radius=0.1).apply_translation([0, 0, 1.0])
    hidden = trimesh.creation.icosphere(subdivisions=2, radius=0.1).apply_translation([0, 0, 3.0])
    scene = trimesh.util.concatenate([near_s, hidden])
    depth = np.full((1, 80, 100), 1.2, np.float32)  # a wall at 1.2 m hides the far sphere
    kept = cull_outside_frusta(scene, np.eye(4)[None], intr, depths=depth, depth_margin=0.05)
    assert len(kept.faces) == len(near_s.faces)
    depth[:] = 0.0  # invalid depth: fall back to max_depth
    assert len(cull_outside_frusta(scene, np.eye(4)[None], intr, depths=depth).faces) == len(scene.faces)
    with pytest.raises(MeshingError, match=r"\(K, 4, 4\)"):
        cull_outside_frusta(scene, np.eye(4), intr)
    with pytest.raises(MeshingError, match="intrinsics say 100x80"):
        cull_outside_frusta(scene, np.eye(4)[None], intr, depths=np.ones((1, 40, 100)))
    with pytest.raises(MeshingError, match="2 intrinsics for 1 keyframes"):
        cull_outside_frusta(scene, np.eye(4)[None], [intr, intr])


def test_cull_with_sparse_depth_still_drops_what_is_behind_the_wall():
    """70 % of the wall's depth zeroed at random (``dataset.depth_sparsity``): a hole takes the
    farthest valid depth within ``hole_px``, so the sphere behind the wall still goes; with no
    filling most of its faces find a hole and stay."""
    intr = Intrinsics(fx=100, fy=100, cx=49.5, cy=39.5, width=100, height=80)
    near_s = trimesh.creation.icosphere(subdivisions=2, radius=0.1).apply_translation([0, 0, 1.0])
    hidden = trimesh.creation.icosphere(subdivisions=2, radius=0.1).apply_translation([0, 0, 3.0])
    scene = trimesh.util.concatenate([near_s, hidden])
    rng = np.random.default_rng(0)
    depth = np.where(rng.random((1, 80, 100)) < 0.7, 0.0, 1.2).astype(np.float32)
    kept = cull_outside_frusta(scene, np.eye(4)[None], intr, depths=depth, depth_margin=0.05)
    assert len(kept.faces) == len(near_s.faces)
    unfilled = cull_outside_frusta(scene, np.eye(4)[None], intr, depths=depth, depth_margin=0.05, hole_px=0)
    assert len(unfilled.faces) > len(near_s.faces) + len(hidden.faces) // 2


def test_observed_bounds_of_a_floor_view():
    from semslam.mapping.meshing import observed_bounds

    intr = Intrinsics(fx=50, fy=50, cx=39.5, cy=29.5, width=80, height=60)
    T = np.eye(4)
    T[:3, :3] = np.array([[1, 0, 0], [0, -1, 0], [0, 0, -1]], dtype=np.float64)  # looking down
    T[:3, 3] = [1.0, 2.0, 1.5]
    depth = np.full((1, 60, 80), 1.5, np.float32)
    depth[0, 0, 0] = 50.0  # a far outlier beyond max_depth is ignored
    lo, hi = observed_bounds(depth, T[None], intr, margin=0.1, pixel_stride=1)
    half_x, half_y = 39.5 / 50 * 1.5, 29.5 / 50 * 1.5
    assert np.allclose(lo, [1 - half_x - 0.1, 2 - half_y - 0.1, -0.1])
    assert np.allclose(hi, [1 + half_x + 0.1, 2 + half_y + 0.1, 0.1])
    with pytest.raises(MeshingError, match="no valid depth"):
        observed_bounds(np.zeros((1, 60, 80)), T[None], intr)
    with pytest.raises(MeshingError, match="2 depth maps but 1 poses"):
        observed_bounds(np.ones((2, 60, 80)), T[None], intr)


def test_points_bounds_trim_a_stray_point_and_keep_a_margin():
    from semslam.mapping.meshing import points_bounds

    rng = np.random.default_rng(0)
    room = [rng.uniform([-2, 0, -1], [2, 2.5, 1], (500, 3)) for _ in range(4)]
    stray = np.array([[40.0, 0.0, 0.0]])  # a wrong match, metres away
    lo, hi = points_bounds(room + [stray, np.full((2, 3), np.nan)], margin=0.5)
    assert np.allclose(lo, [-2.5, -0.5, -1.5], atol=0.05) and np.allclose(hi, [2.5, 3.0, 1.5], atol=0.05)
    with pytest.raises(MeshingError, match="no surface point"):
        points_bounds([np.zeros((0, 3))])
