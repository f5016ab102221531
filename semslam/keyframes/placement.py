"""Where the subspace cubes of a map go (pure functions over point sets).

``auto`` placement, in three parts:

- ``manhattan_frame``: the grid frame's rotation, from the surface normals of the first keyframes:
  the dominant normal direction (a floor or a wall) and the dominant one orthogonal to it, so the
  cubes stand square to the room (a tracker's map frame is its first camera's, tilted and turned
  against the walls: axis-aligned cubes there cut a room into many more pieces).
- ``anchor_center``: the first cube's centre, per grid axis from the surface seen so far and the
  cameras: where the surface closes on both sides of the cameras the cube is centred on it; where
  it is open on one side (not seen yet) the room is taken to extend about the cameras, so the cube is
  centred on them, shifted only as far as needed to hold the closed side's surface.
- ``SurfaceTally``: the observed surface of the map as a set of voxels; a new cube of the grid's
  lattice starts only when at least ``min_share`` of that surface lies in it and outside every
  existing cube (grown by the margin): a sliver of wall gets no network of its own, its keyframes'
  pixels go to the cube nearest to them.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional, Sequence, Set, Tuple

import numpy as np

from semslam.geometry import Intrinsics
from semslam.keyframes.subspace import SubspaceKey

#: normals within this angle (degrees) of a direction support it
_SUPPORT_DEG = 12.0


def depth_normals_cam(depth: np.ndarray, intrinsics: Intrinsics, stride: int, step: int = 2) -> np.ndarray:
    """Camera-frame unit normals ``(M, 3) float64`` of the surface in ``depth: (H, W)`` metres, at
    every ``stride``-th pixel, from the cross product of its back-projected neighbours ``step``
    pixels right and down (pixels where the three depths are valid and within 5 % of each other;
    depth edges give no normal). The neighbours stay close whatever the stride: far apart, a
    slanted floor changes depth by more than 5 % between them and gives no normal at all."""
    d = np.asarray(depth, dtype=np.float64)
    h, w = d.shape
    step = max(1, int(step))
    v, u = np.mgrid[0:h - step:max(1, stride), 0:w - step:max(1, stride)]
    z0, zr, zd = d[v, u], d[v, u + step], d[v + step, u]
    ok = (z0 > 0) & (zr > 0) & (zd > 0) & np.isfinite(z0 + zr + zd)
    ok &= (np.abs(zr - z0) < 0.05 * z0) & (np.abs(zd - z0) < 0.05 * z0)

    def back(uu, vv, zz):
        return np.stack([(uu - intrinsics.cx) / intrinsics.fx * zz, (vv - intrinsics.cy) / intrinsics.fy * zz, zz], -1)

    p0 = back(u[ok], v[ok], z0[ok])
    n = np.cross(back(u[ok] + step, v[ok], zr[ok]) - p0, back(u[ok], v[ok] + step, zd[ok]) - p0)
    norm = np.linalg.norm(n, axis=1)
    keep = norm > 1e-12
    return n[keep] / norm[keep, None]


def point_normals(points: np.ndarray, k: int = 12, planarity: float = 0.1) -> np.ndarray:
    """Unit normals ``(M, 3) float64`` of a sparse point set ``points: (N, 3)`` (e.g. a tracker's map
    points, any frame): at each point, the least principal axis of its ``k`` nearest neighbours,
    kept where they lie on a plane (smallest eigenvalue at most ``planarity`` of the middle one). An
    RGB-only run has no depth image to take normals from (``depth_normals_cam``); its map points
    still lie on the floor and the walls. Fewer than ``k + 1`` points give none."""
    from scipy.spatial import cKDTree

    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    p = p[np.all(np.isfinite(p), axis=1)]
    if len(p) < k + 1:
        return np.zeros((0, 3))
    _, idx = cKDTree(p).query(p, k=k + 1)
    nb = p[idx] - p[idx].mean(axis=1, keepdims=True)  # (N, k + 1, 3)
    vals, vecs = np.linalg.eigh(np.einsum("nki,nkj->nij", nb, nb))
    keep = vals[:, 0] <= planarity * np.maximum(vals[:, 1], 1e-18)
    return vecs[keep, :, 0]


def _dominant_direction(normals: np.ndarray, candidates: int = 256, seed: int = 0) -> Optional[np.ndarray]:
    """The unit axis ``(3,)`` (sign-free) that most of ``normals: (M, 3)`` lie within
    ``_SUPPORT_DEG`` of, refined as the principal direction of its supporters; None if too few."""
    if len(normals) < 10:
        return None
    rng = np.random.default_rng(seed)
    cand = normals[rng.choice(len(normals), size=min(candidates, len(normals)), replace=False)]
    cos = np.cos(np.radians(_SUPPORT_DEG))
    support = (np.abs(cand @ normals.T) >= cos).sum(axis=1)
    best = cand[int(np.argmax(support))]
    inl = normals[np.abs(normals @ best) >= cos]
    # principal axis of the supporters (sign-free): the top eigenvector of sum n n^T
    _, vecs = np.linalg.eigh(inl.T @ inl)
    return vecs[:, -1]


def manhattan_frame(normals_map: np.ndarray, up_hint: np.ndarray) -> np.ndarray:
    """``R_grid_map (3, 3)``: rows are the grid axes in the map frame. ``normals_map: (M, 3)`` unit
    surface normals in the map frame; ``up_hint: (3,)`` a rough up direction (the first camera's
    image up): the grid's z axis is the Manhattan axis nearest to it. Identity-like (the hint's
    frame) when the normals show no dominant plane."""
    up = np.asarray(up_hint, dtype=np.float64)
    up = up / max(np.linalg.norm(up), 1e-12)
    n = np.asarray(normals_map, dtype=np.float64).reshape(-1, 3)
    a1 = _dominant_direction(n)
    if a1 is None:
        a1 = up
    ortho = n[np.abs(n @ a1) <= np.sin(np.radians(_SUPPORT_DEG))]
    ortho = ortho - (ortho @ a1)[:, None] * a1
    ortho = ortho[np.linalg.norm(ortho, axis=1) > 1e-6]
    ortho /= np.linalg.norm(ortho, axis=1, keepdims=True) if len(ortho) else 1.0
    a2 = _dominant_direction(ortho)
    if a2 is None:
        # no second plane: any axis orthogonal to a1 (the one nearest the hint, or a fixed one)
        ref = up if abs(up @ a1) < 0.9 else np.array([1.0, 0.0, 0.0]) if abs(a1[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        a2 = ref - (ref @ a1) * a1
    a2 = a2 - (a2 @ a1) * a1
    a2 /= np.linalg.norm(a2)
    axes = [a1, a2, np.cross(a1, a2)]
    # z: the axis nearest the up hint, pointing up; x, y: the others, right-handed
    zi = int(np.argmax([abs(a @ up) for a in axes]))
    z = axes[zi] * np.sign(axes[zi] @ up or 1.0)
    x = axes[(zi + 1) % 3]
    y = np.cross(z, x)
    return np.stack([x, y, z])


def anchor_center(points_grid: np.ndarray, cameras_grid: np.ndarray, size: float, margin: float,
                  closed_gap: float = 0.5, pad: float = 0.1) -> np.ndarray:
    """The first cube's centre ``(3,)`` in the grid frame (see the module docstring).

    ``points_grid: (N, 3)`` observed surface; ``cameras_grid: (K, 3)`` camera centres. Along an
    axis the surface is closed on a side when some of it lies more than ``closed_gap`` beyond the
    cameras there; the cube (grown by ``margin``, less ``pad``) then holds that side's surface.
    """
    pts = np.asarray(points_grid, dtype=np.float64).reshape(-1, 3)
    cams = np.asarray(cameras_grid, dtype=np.float64).reshape(-1, 3)
    cam = cams.mean(axis=0)
    half = 0.5 * size + margin - pad
    out = cam.copy()
    if len(pts) < 10:
        return out
    lo_all, hi_all = np.percentile(pts, 1.0, axis=0), np.percentile(pts, 99.0, axis=0)
    for a in range(3):
        lo_closed = lo_all[a] < cams[:, a].min() - closed_gap
        hi_closed = hi_all[a] > cams[:, a].max() + closed_gap
        if lo_closed and hi_closed:
            out[a] = 0.5 * (lo_all[a] + hi_all[a])
        elif hi_closed:
            out[a] = max(cam[a], hi_all[a] - half)  # the seen side inside, the unseen one about the cameras
        elif lo_closed:
            out[a] = min(cam[a], lo_all[a] + half)
    return out


@dataclass
class SurfaceTally:
    """The observed surface of one map in its grid frame, as ``voxel``-sized cells, and the lattice
    cells (keys; a lattice of edge ``size`` whose cube (0, 0, 0) is centred at ``origin_center``)
    that deserve a network: a cell whose cube, grown by ``margin``, holds at least ``min_share`` of
    the surface (and ``min_voxels`` voxels) that no existing cube holds. A voxel near a face counts
    for every cube whose grown box holds it, so a wall just past a face goes to the cube beside it,
    not to a sliver cube beyond."""

    size: float
    margin: float
    origin_center: np.ndarray
    min_share: float = 0.05
    voxel: float = 0.1
    min_voxels: int = 50
    _voxels: Set[Tuple[int, int, int]] = field(default_factory=set)
    _uncovered: Set[Tuple[int, int, int]] = field(default_factory=set)

    def key_of(self, points_grid: np.ndarray) -> np.ndarray:
        """Lattice keys ``(N, 3) int64`` of the cells holding grid-frame ``points_grid: (N, 3)``."""
        p = np.asarray(points_grid, dtype=np.float64).reshape(-1, 3)
        return np.floor((p - self.origin_center) / self.size + 0.5).astype(np.int64)

    def center_of(self, key: SubspaceKey) -> np.ndarray:
        """Grid-frame centre ``(3,)`` of lattice cell ``key``."""
        return self.origin_center + np.asarray(key, dtype=np.float64) * self.size

    @property
    def total(self) -> int:
        """Voxels of observed surface so far."""
        return len(self._voxels)

    @property
    def uncovered(self) -> int:
        """Voxels that no cube holds."""
        return len(self._uncovered)

    def add(self, points_grid: np.ndarray, covered: np.ndarray) -> None:
        """Record surface ``points_grid: (N, 3)``; ``covered: (N,) bool``: those an existing cube holds."""
        p = np.asarray(points_grid, dtype=np.float64).reshape(-1, 3)
        vox = [tuple(v) for v in np.floor(p / self.voxel).astype(np.int64).tolist()]
        self._voxels.update(vox)
        self._uncovered.update(v for v, c in zip(vox, np.asarray(covered, dtype=bool).tolist()) if not c)

    def _centres(self, voxels) -> np.ndarray:
        return (np.array(sorted(voxels), dtype=np.float64).reshape(-1, 3) + 0.5) * self.voxel

    def cover(self, cube_contains) -> None:
        """A cube was created: drop the uncovered voxels it holds (``cube_contains(points) -> (N,) bool``)."""
        if not self._uncovered:
            return
        vox = sorted(self._uncovered)
        inside = cube_contains(self._centres(vox))
        self._uncovered = {v for v, i in zip(vox, np.asarray(inside).tolist()) if not i}

    def best_new(self, existing: Sequence[SubspaceKey], min_share: Optional[float] = None) -> Optional[SubspaceKey]:
        """The lattice cell that deserves a network now (the one holding the most uncovered
        surface, if that is enough: ``min_voxels`` and ``min_share``, or the ``min_share`` given),
        or None."""
        if not self._uncovered:
            return None
        share = self.min_share if min_share is None else min_share
        need = max(self.min_voxels, share * self.total)
        if len(self._uncovered) < need:
            return None
        pts = self._centres(self._uncovered)
        lo, hi = self.key_of(pts - self.margin), self.key_of(pts + self.margin)
        cand = {tuple(k) for corner in range(8) for k in np.where(
            [(corner >> a) & 1 for a in range(3)], hi, lo).tolist()} - {tuple(k) for k in existing}
        have = np.array(sorted({tuple(k) for k in existing}), dtype=np.int64).reshape(-1, 3)
        best, best_score = None, None
        for k in sorted(cand):
            off = np.abs(pts - self.center_of(k))
            n = int(np.all(off <= 0.5 * self.size + self.margin, axis=1).sum())
            # the most surface in its grown cube; on a tie, the one nearest the existing cubes (a
            # strip within the margin of a row of cubes continues that row, not a row beyond it)
            steps = int(np.abs(have - np.asarray(k)).sum(axis=1).min()) if len(have) else 0
            score = (n, -steps)
            if best_score is None or score > best_score:
                best, best_score = k, score
        return best if best_score is not None and best_score[0] >= need else None
