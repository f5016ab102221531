"""Meshes from the field: marching cubes on the SDF, vertex colours, semantic colouring, culling.

Everything here takes plain callables and arrays so it works for any field (and for analytic SDFs
in tests): ``sdf_fn(points (N, 3) float32 world) -> (N,)`` SDF in metres (negative inside),
``color_fn(points) -> (N, 3)`` colours in [0, 1]. Field users wrap their network in such a function
(under ``torch.no_grad()``, moving points to the device and back).
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable, Optional, Sequence, Union

import cv2
import numpy as np
import trimesh
from skimage.measure import marching_cubes

from semslam.errors import SemslamError
from semslam.geometry import Intrinsics
from semslam.geometry.camera import frames_world_points
from semslam.geometry.shapes import check_shape
from semslam.semantics.palette import DEFAULT_MAX_DISTANCE, Palette

PointFn = Callable[[np.ndarray], np.ndarray]

#: points per call of ``sdf_fn`` / ``color_fn`` by default (bounds memory on CPU and GPU)
DEFAULT_CHUNK = 1 << 18


class MeshingError(SemslamError):
    """Bad meshing input: bounds, voxel size, an SDF or colour function returning the wrong thing."""


def _as_numpy(x) -> np.ndarray:
    # field wrappers may hand back torch tensors; accept them without importing torch here
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    return np.asarray(x)


def grid_shape(bounds_min: np.ndarray, bounds_max: np.ndarray, voxel_size: float) -> tuple:
    """Grid points per axis ``(nx, ny, nz)`` from ``bounds_min`` in steps of ``voxel_size`` until
    ``bounds_max`` is reached or passed (so the box is covered; at least 2 per axis)."""
    lo, hi = _check_bounds(bounds_min, bounds_max, voxel_size)
    return tuple(int(n) for n in np.ceil((hi - lo) / voxel_size - 1e-9).astype(np.int64) + 1)


def _check_bounds(bounds_min, bounds_max, voxel_size):
    lo = np.asarray(bounds_min, dtype=np.float64).reshape(-1)
    hi = np.asarray(bounds_max, dtype=np.float64).reshape(-1)
    if lo.shape != (3,) or hi.shape != (3,):
        raise MeshingError(f"bounds must be 3-vectors, got {np.shape(bounds_min)} and {np.shape(bounds_max)}")
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)) and np.all(hi > lo)):
        raise MeshingError(f"bounds_max must exceed bounds_min on every axis, got {lo.tolist()} .. {hi.tolist()}")
    if not (np.isfinite(voxel_size) and voxel_size > 0):
        raise MeshingError(f"voxel_size must be positive, got {voxel_size}")
    return lo, hi


def evaluate_on_points(fn: PointFn, points: np.ndarray, out_dim: Optional[int], chunk: int, name: str) -> np.ndarray:
    """``fn`` over ``points: (N, 3)`` float32 in chunks; ``(N,)`` (out_dim None) or ``(N, out_dim)`` float32."""
    check_shape("evaluate_on_points", "points", points, ("N", 3), error=MeshingError)
    n = len(points)
    shape = (n,) if out_dim is None else (n, out_dim)
    out = np.empty(shape, dtype=np.float32)
    for s in range(0, n, chunk):
        part = points[s:s + chunk]
        val = _as_numpy(fn(part))
        want = (len(part),) if out_dim is None else (len(part), out_dim)
        if val.shape != want and not (out_dim is None and val.shape == (len(part), 1)):
            raise MeshingError(f"{name} returned shape {val.shape} for {len(part)} points, expected {want}")
        out[s:s + chunk] = val.reshape(want)
    return out


def observed_bounds(
    depths: Union[np.ndarray, Sequence[np.ndarray]],
    T_world_cams: np.ndarray,
    intrinsics: Intrinsics,
    margin: float = 0.05,
    max_depth: float = 10.0,
    pixel_stride: int = 4,
) -> tuple:
    """``(bounds_min, bounds_max)``, each (3,) float64 world metres: the box around every valid
    back-projected depth pixel (``0 < depth <= max_depth``, every ``pixel_stride``-th pixel) of
    ``depths: (K, H, W)`` at ``T_world_cams: (K, 4, 4)``, grown by ``margin`` on each side."""
    try:
        clouds = frames_world_points(depths, T_world_cams, intrinsics, pixel_stride, max_depth)
    except ValueError as e:
        raise MeshingError(str(e)) from None
    lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
    for w in clouds:
        if len(w):
            lo, hi = np.minimum(lo, w.min(axis=0)), np.maximum(hi, w.max(axis=0))
    if not np.all(np.isfinite(lo)):
        raise MeshingError("no valid depth pixel in any frame: cannot bound the observed space")
    return lo - margin, hi + margin


def points_bounds(points_world: Sequence[np.ndarray], margin: float = 0.5, trim: float = 0.005) -> tuple:
    """``(bounds_min, bounds_max)``, each (3,) float64: the box of sparse surface points
    ``points_world`` (any number of ``(M, 3)`` arrays, world metres), between the ``trim`` and
    ``1 - trim`` quantiles on each axis (a wrong match can land metres away), grown by ``margin``
    (sparse points miss the plain parts of a room: on synthetic/room0 the highest of its
    triangulated points lie 0.4 m under the ceiling)."""
    pts = [np.asarray(p, np.float64).reshape(-1, 3) for p in points_world]
    pts = np.concatenate(pts) if pts else np.zeros((0, 3))
    pts = pts[np.isfinite(pts).all(1)]
    if len(pts) == 0:
        raise MeshingError("no surface point to bound the observed space")
    lo, hi = np.quantile(pts, trim, axis=0), np.quantile(pts, 1.0 - trim, axis=0)
    return lo - margin, hi + margin


def extract_mesh(
    sdf_fn: PointFn,
    bounds_min: np.ndarray,
    bounds_max: np.ndarray,
    voxel_size: float,
    chunk: int = DEFAULT_CHUNK,
    level: float = 0.0,
) -> trimesh.Trimesh:
    """Zero level set of ``sdf_fn`` over the box ``bounds_min, bounds_max: (3,)`` world metres, by
    marching cubes on a grid of ``voxel_size`` metres (the SDF is evaluated ``chunk`` points at a time).

    Returns a ``trimesh.Trimesh`` in world coordinates, faces wound so normals point to positive SDF
    (outward); empty when the SDF does not cross ``level`` inside the box. The grid is held in memory:
    ``nx * ny * nz`` float32 (a 5 x 5 x 3 m room at 2 cm is 12 M points, 50 MB).
    """
    lo, hi = _check_bounds(bounds_min, bounds_max, voxel_size)
    if chunk < 1:
        raise ValueError(f"chunk must be >= 1, got {chunk}")
    nx, ny, nz = grid_shape(lo, hi, voxel_size)  # >= 2 per axis; the last point may pass bounds_max
    axes = [(lo[i] + voxel_size * np.arange(n)).astype(np.float32) for i, n in enumerate((nx, ny, nz))]
    sdf = np.empty((nx, ny, nz), dtype=np.float32)
    # x-slabs of whole yz planes, about `chunk` points each: the point array never exceeds one slab
    yy, zz = np.meshgrid(axes[1], axes[2], indexing="ij")
    plane = np.stack([yy.ravel(), zz.ravel()], axis=1)
    slab = max(1, chunk // (ny * nz))
    for x0 in range(0, nx, slab):
        xs = axes[0][x0:x0 + slab]
        pts = np.empty((len(xs) * ny * nz, 3), dtype=np.float32)
        pts[:, 0] = np.repeat(xs, ny * nz)
        pts[:, 1:] = np.tile(plane, (len(xs), 1))
        sdf[x0:x0 + len(xs)] = evaluate_on_points(sdf_fn, pts, None, chunk, "sdf_fn").reshape(len(xs), ny, nz)
    if not np.all(np.isfinite(sdf)):
        raise MeshingError("sdf_fn returned non-finite values")
    if not (sdf.min() < level < sdf.max()):
        return trimesh.Trimesh(np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64), process=False)
    # with skimage's default 'descent' winding, normals point up the SDF gradient (outward)
    verts, faces, _, _ = marching_cubes(sdf, level=level, spacing=(voxel_size,) * 3, gradient_direction="descent")
    verts = verts.astype(np.float64) + lo
    mesh = trimesh.Trimesh(verts, faces.astype(np.int64), process=False)
    # where the surface passes through a grid point marching cubes emits coincident vertices and
    # zero-area triangles: merge the vertices first so dropping those triangles leaves no hole
    mesh.merge_vertices()
    mesh.update_faces(mesh.nondegenerate_faces())
    mesh.remove_unreferenced_vertices()
    return mesh


def color_vertices(mesh: trimesh.Trimesh, color_fn: PointFn, chunk: int = DEFAULT_CHUNK) -> trimesh.Trimesh:
    """Copy of ``mesh`` with vertex colours ``color_fn(vertices (V, 3) float32) -> (V, 3)`` in [0, 1]
    (clipped, stored as uint8 RGBA)."""
    rgb = evaluate_on_points(color_fn, _vertices32(mesh), 3, chunk, "color_fn")
    return _with_colours(mesh, np.clip(np.rint(np.clip(rgb, 0.0, 1.0) * 255.0), 0, 255).astype(np.uint8))


def vertex_labels(
    mesh: trimesh.Trimesh,
    semantic_fn: PointFn,
    palette: Palette,
    max_distance: float = DEFAULT_MAX_DISTANCE,
    chunk: int = DEFAULT_CHUNK,
) -> np.ndarray:
    """``(V,)`` int32 class of each vertex: ``semantic_fn(vertices) -> (V, 3)`` semantic colour in [0, 1],
    decoded to the nearest palette colour (0 = unknown beyond ``max_distance``)."""
    sem = evaluate_on_points(semantic_fn, _vertices32(mesh), 3, chunk, "semantic_fn")
    return palette.decode(sem, max_distance=max_distance)


def color_vertices_by_labels(mesh: trimesh.Trimesh, labels: np.ndarray, palette: Palette) -> trimesh.Trimesh:
    """Copy of ``mesh`` coloured by the palette colour of ``labels: (V,)`` (unknown = black)."""
    labels = np.asarray(labels)
    if labels.shape != (len(mesh.vertices),):
        raise MeshingError(f"labels must be ({len(mesh.vertices)},), one per vertex, got {labels.shape}")
    return _with_colours(mesh, palette.encode(labels))


def semantic_mesh(
    mesh: trimesh.Trimesh,
    semantic_fn: PointFn,
    palette: Palette,
    max_distance: float = DEFAULT_MAX_DISTANCE,
    chunk: int = DEFAULT_CHUNK,
) -> trimesh.Trimesh:
    """Copy of ``mesh`` coloured by decoded class (palette colour per vertex; see ``vertex_labels``)."""
    return color_vertices_by_labels(mesh, vertex_labels(mesh, semantic_fn, palette, max_distance, chunk), palette)


def cull_outside_frusta(
    mesh: trimesh.Trimesh,
    T_world_cams: np.ndarray,
    intrinsics: Union[Intrinsics, Sequence[Intrinsics]],
    depths: Optional[np.ndarray] = None,
    max_depth: float = 10.0,
    depth_margin: float = 0.05,
    near: float = 0.01,
    hole_px: int = 2,
) -> trimesh.Trimesh:
    """Copy of ``mesh`` keeping only faces seen by some keyframe.

    A face is seen by keyframe k when its centroid projects inside image k, at a depth in
    ``(near, max_depth]`` metres, and, when ``depths: (K, H, W)`` metres are given, not more than
    ``depth_margin`` behind the keyframe's measured depth at that pixel. A pixel with invalid depth
    takes the farthest valid depth within ``hole_px`` pixels (sparse depth: else every face behind
    a wall would find some keyframe whose pixel is a hole), and where there is none falls back to
    the ``max_depth`` test. ``T_world_cams: (K, 4, 4)`` camera-to-world; ``intrinsics`` one for all
    keyframes or one per keyframe. Unreferenced vertices are dropped; colours are kept.
    """
    T = np.asarray(T_world_cams, dtype=np.float64)
    dims = check_shape("cull_outside_frusta", "T_world_cams", T, ("K", 4, 4), error=MeshingError)
    K = len(T)
    intr_list = [intrinsics] * K if isinstance(intrinsics, Intrinsics) else list(intrinsics)
    if len(intr_list) != K:
        raise MeshingError(f"{len(intr_list)} intrinsics for {K} keyframes")
    if depths is not None:
        depths = np.asarray(depths)
        check_shape("cull_outside_frusta", "depths", depths, ("K", "H", "W"), dims, error=MeshingError)
        for k, intr in enumerate(intr_list):
            if depths.shape[1:] != (intr.height, intr.width):
                raise MeshingError(
                    f"depth map {k} is {depths.shape[2]}x{depths.shape[1]}, intrinsics say {intr.width}x{intr.height}"
                )
    if len(mesh.faces) == 0:
        return mesh.copy()
    centroids = mesh.vertices.view(np.ndarray)[mesh.faces.view(np.ndarray)].mean(axis=1)  # (F, 3)
    seen = np.zeros(len(centroids), dtype=bool)
    for k in range(K):
        intr = intr_list[k]
        R, t = T[k, :3, :3], T[k, :3, 3]
        cand = np.flatnonzero(~seen)  # faces already kept need no more tests
        p = (centroids[cand] - t) @ R  # world -> camera: R^T (x - t)
        z = p[:, 2]
        front = z > near
        cand, p, z = cand[front], p[front], z[front]
        u = intr.fx * p[:, 0] / z + intr.cx
        v = intr.fy * p[:, 1] / z + intr.cy
        # pixel centres sit at integers, so the image spans [-0.5, W - 0.5)
        inside = (u >= -0.5) & (u < intr.width - 0.5) & (v >= -0.5) & (v < intr.height - 0.5)
        cand, z, u, v = cand[inside], z[inside], u[inside], v[inside]
        ok = z <= max_depth
        if depths is not None:
            d = _fill_holes(depths[k], hole_px)[np.rint(v).astype(np.int64), np.rint(u).astype(np.int64)]
            ok = np.where(d > 0, z <= d + depth_margin, ok)
        seen[cand[ok]] = True
    out = mesh.copy()
    out.update_faces(seen)
    out.remove_unreferenced_vertices()
    return out


def _fill_holes(depth: np.ndarray, radius: int) -> np.ndarray:
    """``depth (H, W)`` with each invalid (0) pixel set to the farthest valid depth within
    ``radius`` pixels (still 0 where there is none); valid pixels are left as they are."""
    d = np.asarray(depth, dtype=np.float32)
    if radius <= 0 or d.all():
        return d
    far = cv2.dilate(np.where(d > 0, d, 0.0).astype(np.float32), np.ones((2 * radius + 1,) * 2, np.uint8))
    return np.where(d > 0, d, far)


def write_ply(mesh: trimesh.Trimesh, path: Union[str, Path]) -> None:
    """Write ``mesh`` (with its vertex colours) as binary PLY at ``path``."""
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        data = mesh.export(file_type="ply")
        path.write_bytes(data if isinstance(data, bytes) else data.encode())
    except OSError as e:
        raise MeshingError(f"cannot write mesh '{path}': {e.strerror or e}") from None


def _vertices32(mesh: trimesh.Trimesh) -> np.ndarray:
    if not isinstance(mesh, trimesh.Trimesh):
        raise TypeError(f"expected a trimesh.Trimesh, got {type(mesh).__name__}")
    return np.ascontiguousarray(mesh.vertices, dtype=np.float32)


def _with_colours(mesh: trimesh.Trimesh, rgb: np.ndarray) -> trimesh.Trimesh:
    out = mesh.copy()
    rgba = np.concatenate([rgb.astype(np.uint8), np.full((len(rgb), 1), 255, np.uint8)], axis=1)
    out.visual = trimesh.visual.ColorVisuals(out, vertex_colors=rgba)
    return out
