"""The subspaces of one map (``MapGrid``): its grid frame, its cubes, and which cubes a keyframe feeds.

Three placements (``keyframes.placement``):

- ``auto`` (default): the grid frame and the first cube come from the first
  ``placement_keyframes`` keyframes (``semslam.keyframes.placement``); a further cube of the same
  lattice starts when a real share of the observed surface lies outside every existing cube.
- ``user``: the cubes of ``keyframes.cubes`` (centres in the map frame, edge ``subspace_size``);
  a keyframe that sees nothing inside any of them goes to the nearest.
- ``lattice``: the map frame's own lattice (cube ``k`` spans ``[k size, (k + 1) size)``); a cube
  starts as soon as any ray of a keyframe's frustum touches it.

A keyframe feeds the cubes that hold at least ``keyframe_share`` of its surface pixels (grown by the
margin; ``lattice``: every cube its frustum touches), each in proportion to its pixels there
(``shares``: what its iteration budget is split by).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Dict, List, Optional, Tuple

import numpy as np

from semslam.geometry import invert_T, transform_points
from semslam.keyframes.config import KeyframesConfig
from semslam.keyframes.cube import Cube
from semslam.keyframes.frustum import keys_of_rays
from semslam.keyframes.placement import SurfaceTally, anchor_center, manhattan_frame
from semslam.keyframes.subspace import SubspaceKey, sorted_keys, subspace_center


@dataclass
class PendingKeyframe:
    """A keyframe seen before the grid is placed: its surface and normals in the map frame."""

    kf_id: int
    points_map: np.ndarray  # (R, 3) surface points
    normals_map: np.ndarray  # (M, 3) unit normals
    camera_map: np.ndarray  # (3,) camera centre
    up_map: np.ndarray  # (3,) the camera's image-up direction


@dataclass
class Assignment:
    """Where one keyframe goes: ``shares`` key -> fraction of its budget (sums to 1), the cubes
    created for it (``new_cubes``), and whether it saw no cube and went to the nearest (``nearest``)."""

    shares: Dict[SubspaceKey, float] = field(default_factory=dict)
    new_cubes: List[SubspaceKey] = field(default_factory=list)
    nearest: bool = False


@dataclass
class MapGrid:
    """The subspace grid of one map (see the module docstring)."""

    cfg: KeyframesConfig
    T_grid_map: Optional[np.ndarray] = None  # None: not placed yet (auto)
    cubes: Dict[SubspaceKey, Cube] = field(default_factory=dict)
    pending: List[PendingKeyframe] = field(default_factory=list)
    tally: Optional[SurfaceTally] = None

    def __post_init__(self) -> None:
        if self.cfg.placement == "user":
            self.T_grid_map = np.eye(4)
            for n, c in enumerate(self.cfg.cubes):
                self.cubes[(n, 0, 0)] = self._cube((n, 0, 0), np.asarray(c, dtype=np.float64))
        elif self.cfg.placement == "lattice":
            self.T_grid_map = np.eye(4)

    # --- queries ---------------------------------------------------------------------------------
    @property
    def placed(self) -> bool:
        return self.T_grid_map is not None

    def cube(self, key: SubspaceKey) -> Cube:
        """The cube of ``key`` (a lattice cube is made on first use)."""
        key = tuple(int(v) for v in key)
        if key not in self.cubes:
            if self.cfg.placement != "lattice":
                raise KeyError(f"no subspace {key} in this map")
            self.cubes[key] = self._cube(key, subspace_center(key, self.cfg.subspace_size))
        return self.cubes[key]

    def _cube(self, key: SubspaceKey, center_grid: np.ndarray) -> Cube:
        T_map_grid = invert_T(self.T_grid_map) if self.T_grid_map is not None else np.eye(4)
        return Cube(key, center_grid, self.cfg.subspace_size, self.cfg.margin, T_map_grid)

    def reanchor(self, T_new_old: np.ndarray) -> None:
        """The map moved by the rigid ``T_new_old: (4, 4)`` (merged into another map's frame): the
        grid frame and every cube move with it (``Cube.reanchored``); what lives in the grid frame
        (cube centres, the surface tally) stays, and so do the networks. Pending keyframes move too."""
        T = np.asarray(T_new_old, dtype=np.float64)
        if self.T_grid_map is not None:
            self.T_grid_map = self.T_grid_map @ invert_T(T)
        self.cubes = {k: c.reanchored(T) for k, c in self.cubes.items()}
        for p in self.pending:
            p.points_map = transform_points(T, p.points_map) if len(p.points_map) else p.points_map
            p.normals_map = p.normals_map @ T[:3, :3].T
            p.camera_map = transform_points(T, p.camera_map[None])[0]
            p.up_map = T[:3, :3] @ p.up_map

    # --- placement -------------------------------------------------------------------------------
    def place(self) -> List[SubspaceKey]:
        """Place the auto grid from the pending keyframes (frame, first cube); returns the new keys."""
        if self.placed or not self.pending:
            return []
        cfg = self.cfg
        normals = np.concatenate([p.normals_map for p in self.pending])
        R = manhattan_frame(normals, self.pending[0].up_map)
        T = np.eye(4)
        T[:3, :3] = R
        self.T_grid_map = T
        pts = transform_points(T, np.concatenate([p.points_map for p in self.pending]))
        cams = transform_points(T, np.stack([p.camera_map for p in self.pending]))
        c0 = anchor_center(pts, cams, cfg.subspace_size, cfg.margin)
        self.cubes[(0, 0, 0)] = self._cube((0, 0, 0), c0)
        self.tally = SurfaceTally(cfg.subspace_size, cfg.margin, c0, min_share=cfg.min_share)
        return [(0, 0, 0)]

    # --- assignment ------------------------------------------------------------------------------
    def assign(self, ends_cam: np.ndarray, T_map_cam: np.ndarray, has_depth: bool, learn: bool) -> Assignment:
        """Where a keyframe with camera-frame ray ends ``ends_cam: (R, 3)`` at ``T_map_cam: (4, 4)``
        goes. ``learn``: a new keyframe (its surface counts for new auto cubes; a moved one's not).
        ``has_depth``: the ends are measured surface (else a near/far frustum)."""
        cfg = self.cfg
        out = Assignment()
        T_grid_cam = self.T_grid_map @ np.asarray(T_map_cam, dtype=np.float64)
        pts = transform_points(T_grid_cam, ends_cam)
        if cfg.placement == "lattice":
            keys = keys_of_rays(ends_cam, T_grid_cam, size=cfg.subspace_size, near=cfg.near, margin=cfg.margin)
            out.new_cubes = [k for k in sorted_keys(keys) if k not in self.cubes]
            counts = {k: float(self.cube(k).contains(pts).sum()) for k in sorted_keys(keys)}
            total = sum(counts.values())
            out.shares = {k: (v / total if total else 1.0 / len(counts)) for k, v in counts.items()}
            return out
        if cfg.placement == "auto" and learn and has_depth and self.tally is not None:
            self.tally.add(pts, self._covered(pts))
            while (k := self.tally.best_new(list(self.cubes))) is not None:
                self.cubes[k] = self._cube(k, self.tally.center_of(k))
                self.tally.cover(self.cubes[k].contains)
                out.new_cubes.append(k)
        counts = {k: float(c.contains(pts).sum()) for k, c in sorted(self.cubes.items())}
        n = max(len(pts), 1)
        kept = {k: v for k, v in counts.items() if v > 0 and v / n >= cfg.keyframe_share}
        if not kept:
            # it sees nothing inside any cube: the nearest one takes it (said once by the caller)
            centroid = pts.mean(axis=0, keepdims=True) if len(pts) else T_grid_cam[None, :3, 3]
            k = min(self.cubes, key=lambda key: (float(self.cubes[key].distance(centroid)[0]), key))
            out.shares = {k: 1.0}
            out.nearest = True
            return out
        total = sum(kept.values())
        out.shares = {k: v / total for k, v in kept.items()}
        return out

    def close_stream(self) -> List[SubspaceKey]:
        """The end of the stream (``auto``, ``final_cubes``): a cube for each lattice cell that holds
        at least the tally's ``min_voxels`` (0.5 m^2) of surface outside every cube, whatever its
        share. During the run a new cube waits for a real share of the surface, so that a strip
        seen in passing gets no network; at the end nothing more will come, and surface left
        outside every cube (the far wall of a short run's last views) would be missing from the
        map. Returns the new keys."""
        if self.cfg.placement != "auto" or not self.cfg.final_cubes or self.tally is None:
            return []
        new: List[SubspaceKey] = []
        while (k := self.tally.best_new(list(self.cubes), min_share=0.0)) is not None:
            self.cubes[k] = self._cube(k, self.tally.center_of(k))
            self.tally.cover(self.cubes[k].contains)
            new.append(k)
        return new

    def _covered(self, pts_grid: np.ndarray) -> np.ndarray:
        cov = np.zeros(len(pts_grid), dtype=bool)
        for c in self.cubes.values():
            cov |= c.contains(pts_grid)
        return cov

    def describe(self) -> Dict[str, object]:
        """JSON form for the run folder / viewer: the frame and every cube."""
        return {"placement": self.cfg.placement,
                "T_map_grid": (invert_T(self.T_grid_map).tolist() if self.placed else None),
                "cubes": [c.to_dict() for _, c in sorted(self.cubes.items())]}


def budget_split(total: int, shares: Dict[Tuple, float]) -> Dict[Tuple, int]:
    """Iterations of a budget of ``total`` per worker, in proportion to ``shares`` (largest
    remainders, so the parts add up to ``total``; every worker with a share gets at least 1 when
    ``total`` allows, so each acknowledges after training on the keyframe at least once)."""
    keys = sorted(shares)
    if not keys or total <= 0:
        return {k: 0 for k in keys}
    w = np.array([max(shares[k], 0.0) for k in keys], dtype=np.float64)
    w = w / w.sum() if w.sum() > 0 else np.full(len(keys), 1.0 / len(keys))
    raw = w * total
    parts = np.floor(raw).astype(int)
    for i in np.argsort(-(raw - parts), kind="stable")[: total - int(parts.sum())]:
        parts[i] += 1
    if total >= len(keys):
        for i in np.flatnonzero(parts == 0):  # take from the largest part
            j = int(np.argmax(parts))
            parts[j] -= 1
            parts[i] += 1
    return {k: int(p) for k, p in zip(keys, parts)}


def backfill_budget(total: int, share: float) -> int:
    """Iterations a network placed after a keyframe is owed on it: the part of the keyframe's
    ``total`` budget that its ``share`` of pixels in that cube would have bought (at least 1, so the
    worker acknowledges it; 0 when keyframes buy nothing)."""
    return max(1, int(round(total * max(share, 0.0)))) if total > 0 else 0


def final_split(total: int, keyframes: Dict[Tuple, int], iterations: Dict[Tuple, int],
                balance: float = 0.5) -> Dict[Tuple, int]:
    """The final refinement's ``total`` iterations per worker: ``1 - balance`` of it in proportion
    to each worker's ``keyframes`` (it reaches every network), the rest to the networks furthest
    behind in iterations per keyframe (``iterations`` each has run so far), filled up to a common
    level. Networks are trained unevenly before the end (one idles while another's keyframes come
    in, the last region seen gets the fewest turns); this part evens out what the run leaves."""
    keys = sorted(keyframes)
    if not keys or total <= 0:
        return {k: 0 for k in keys}
    fill = int(round(total * min(max(balance, 0.0), 1.0)))
    base = budget_split(total - fill, {k: float(keyframes[k]) for k in keys})
    kf = np.array([max(keyframes[k], 0) for k in keys], dtype=np.float64)
    done = np.array([max(iterations.get(k, 0), 0) + base[k] for k in keys], dtype=np.float64)
    if fill == 0 or kf.sum() == 0:
        return base
    # the level L with sum(max(0, L * kf - done)) = fill, by bisection on L (monotone in L)
    lo, hi = 0.0, float((done.sum() + fill) / kf[kf > 0].min())
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if np.maximum(0.0, mid * kf - done).sum() < fill else (lo, mid)
    want = {k: float(v) for k, v in zip(keys, np.maximum(0.0, hi * kf - done)) if v > 0}
    extra = budget_split(fill, want if want else {k: 1.0 for k in keys})
    return {k: base[k] + extra.get(k, 0) for k in keys}
