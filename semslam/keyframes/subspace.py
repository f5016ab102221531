"""The subspace grid: cubes of edge ``size`` with integer keys ``(i, j, k)``.

Cube ``(i, j, k)`` spans ``[key * size, (key + 1) * size)`` per axis and has its centre at
``c = (key + 0.5) * size``; its network works in local coordinates ``t_S = t_G - c``. A key's
string id (folder names, entity paths) is ``"i_j_k"``, e.g. ``"1_0_0"`` or ``"-1_0_2"``.
"""

from __future__ import annotations

import re
from typing import Iterable, Set, Tuple

import numpy as np

#: an integer subspace index (i, j, k)
SubspaceKey = Tuple[int, int, int]

_ID_RE = re.compile(r"^(-?\d+)_(-?\d+)_(-?\d+)$")


def key_id(key: SubspaceKey) -> str:
    """String id ``"i_j_k"`` of a subspace key (negative indices keep their sign)."""
    i, j, k = (int(v) for v in key)
    return f"{i}_{j}_{k}"


def parse_key_id(text: str) -> SubspaceKey:
    """Inverse of ``key_id``; raises ``ValueError`` on anything else."""
    m = _ID_RE.match(text)
    if not m:
        raise ValueError(f"not a subspace id (expected 'i_j_k'): {text!r}")
    return int(m.group(1)), int(m.group(2)), int(m.group(3))


def subspace_center(key: SubspaceKey, size: float) -> np.ndarray:
    """Centre ``c: (3,) float64`` of cube ``key``."""
    return (np.asarray(key, dtype=np.float64) + 0.5) * size


def subspace_bounds(key: SubspaceKey, size: float, margin: float = 0.0) -> Tuple[np.ndarray, np.ndarray]:
    """World-frame ``(min, max)`` corners ``(3,) float64`` of cube ``key`` grown by ``margin`` on every side."""
    lo = np.asarray(key, dtype=np.float64) * size
    return lo - margin, lo + size + margin


def clip_to_subspace(points: np.ndarray, key: SubspaceKey, size: float, margin: float = 0.0) -> np.ndarray:
    """Mask ``(N,) bool`` of the world ``points: (N, 3)`` inside cube ``key`` (grown by ``margin``).

    With ``margin=0`` the cubes partition space (half-open intervals): every point is inside
    exactly one cube, which is what merging clipped sub-meshes needs.
    """
    lo, hi = subspace_bounds(key, size, margin)
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if margin == 0.0:
        return np.all((p >= lo) & (p < hi), axis=1)
    return np.all((p >= lo) & (p <= hi), axis=1)


def point_keys(points: np.ndarray, size: float) -> np.ndarray:
    """Key ``(N, 3) int64`` of the cube holding each point of ``points: (N, 3)``."""
    return np.floor(np.asarray(points, dtype=np.float64).reshape(-1, 3) / size).astype(np.int64)


def subspace_keys(points: np.ndarray, size: float, margin: float = 0.0) -> Set[SubspaceKey]:
    """Keys of every cube (grown by ``margin``) that holds at least one of ``points: (N, 3)``."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    p = p[np.isfinite(p[:, 0] + p[:, 1] + p[:, 2])]  # NaN/inf propagate; faster than all(axis=1) on (N, 3)
    if len(p) == 0:
        return set()
    if margin <= 0.0:
        keys = point_keys(p, size)
    else:
        # A point within ``margin`` of a face also belongs to the neighbour across it: take the
        # keys of the 8 corners of the margin box around each point.
        lo = point_keys(p - margin, size)
        hi = point_keys(p + margin, size)
        d = hi != lo
        near_face = d[:, 0] | d[:, 1] | d[:, 2]  # only these points reach a neighbour
        lo_b, hi_b = lo[near_face], hi[near_face]
        corners = [lo] + [np.stack([(lo_b, hi_b)[a][:, 0], (lo_b, hi_b)[b][:, 1], (lo_b, hi_b)[c][:, 2]], axis=1)
                          for a in (0, 1) for b in (0, 1) for c in (0, 1) if a or b or c]
        keys = np.concatenate(corners, axis=0)
    return {tuple(int(v) for v in row) for row in _unique_rows(keys)}


_DENSE_MAX = 1 << 20  # largest key bounding box (in cubes) marked in a dense occupancy array


def _unique_rows(keys: np.ndarray) -> np.ndarray:
    """Unique rows of ``keys: (N, 3) int64``, sorted. A frustum's keys span a few cubes, so they
    are marked in a dense occupancy array over their bounding box (O(N), no sort); far-flung keys
    fall back to ``np.unique``."""
    if len(keys) == 0:
        return keys.reshape(0, 3)
    kt = np.ascontiguousarray(keys.T)  # column-wise reductions are much faster on (3, N)
    lo = kt.min(axis=1)
    extent = kt.max(axis=1) - lo + 1
    if int(np.prod(extent)) > _DENSE_MAX:
        return np.unique(keys, axis=0)
    kt -= lo[:, None]
    occupied = np.zeros(int(np.prod(extent)), dtype=bool)
    occupied[(kt[0] * extent[1] + kt[1]) * extent[2] + kt[2]] = True
    flat = np.flatnonzero(occupied)
    out = np.stack([flat // (extent[1] * extent[2]), (flat // extent[2]) % extent[1], flat % extent[2]], axis=1)
    return out + lo


def sorted_keys(keys: Iterable[SubspaceKey]) -> list:
    """Keys in a stable order (lexicographic on (i, j, k))."""
    return sorted((tuple(int(v) for v in k) for k in keys))
