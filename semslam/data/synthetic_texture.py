"""Procedural, band-limited surface textures of the synthetic scene.

A texture is a Voronoi mosaic: the plane is cut into cells around seeded, jittered points of a
grid of pitch ``cell`` metres, each cell painted one colour of a palette chosen by a hash of its
grid index. The cell corners are Y-junctions at random angles and the layout never repeats, so ORB
finds many distinctive corners and cannot match a pattern shifted by one cell (the failure of
regular tile grids); the colours are piecewise constant, so a neural field can learn them. Every
lookup is box-filtered across the cell boundary over the pixel footprint (at least
``MIN_SOFTNESS``): anti-aliased edges, no per-pixel noise.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Tuple

import numpy as np

#: smallest edge width in metres: keeps the texture band-limited even for very close views
MIN_SOFTNESS = 0.004


@dataclass(frozen=True)
class Texture:
    """A Voronoi mosaic on a surface parameterised by ``uv`` in metres.

    ``palette``: colours (K, 3) in [0, 1]; ``cell``: grid pitch of the cell centres (m);
    ``wrap_u``: number of cells around a closed surface (cylinder, sphere) so the seam matches;
    ``seed``: the hash seed.
    """

    palette: Tuple[Tuple[float, float, float], ...]
    cell: float
    seed: int
    wrap_u: Optional[int] = None

    def to_dict(self) -> dict:
        return {"palette": [list(c) for c in self.palette], "cell": self.cell, "seed": self.seed, "wrap_u": self.wrap_u}


def _hash(i: np.ndarray, j: np.ndarray, seed: int) -> np.ndarray:
    """A well-mixed 32-bit hash ``(N,) uint64`` of integer tile indices."""
    with np.errstate(over="ignore"):
        h = i.astype(np.int64).astype(np.uint64) * np.uint64(0x9E3779B1)
        h ^= j.astype(np.int64).astype(np.uint64) * np.uint64(0x85EBCA77)
        h ^= np.uint64((seed * 0xC2B2AE3D + 0x27D4EB2F) & 0xFFFFFFFF)
        h &= np.uint64(0xFFFFFFFF)
        h ^= h >> np.uint64(15)
        h = (h * np.uint64(0x2C1B3C6D)) & np.uint64(0xFFFFFFFF)
        h ^= h >> np.uint64(12)
        h = (h * np.uint64(0x297A2D39)) & np.uint64(0xFFFFFFFF)
        h ^= h >> np.uint64(15)
    return h


def sample_texture(
    tex: Texture, uv: np.ndarray, footprint: np.ndarray, u_scale: Optional[np.ndarray] = None
) -> np.ndarray:
    """Albedo ``(N, 3)`` float64 of ``tex`` at ``uv: (N, 2)`` metres, box-filtered over
    ``footprint: (N,)`` metres. ``u_scale: (N,)`` (> 0) widens the filter where the
    parameterisation compresses u (a sphere towards its poles)."""
    palette = np.asarray(tex.palette, dtype=np.float64)
    s = tex.cell
    width = np.maximum(footprint, MIN_SOFTNESS)
    if u_scale is not None:
        width = width / u_scale
    n = len(uv)
    if n == 0:
        return np.zeros((0, 3))
    g = np.floor(uv / s).astype(np.int64)
    # the cell centres and hashes of the grid block the lookups touch, computed once per cell
    lo = g.min(axis=0) - 1
    span = g.max(axis=0) + 2 - lo
    if span[0] * span[1] > 4_000_000:
        raise ValueError(f"texture lookup spans {span[0]} x {span[1]} cells (uv out of range?)")
    ti, tj = np.meshgrid(np.arange(lo[0], lo[0] + span[0]), np.arange(lo[1], lo[1] + span[1]), indexing="ij")
    ti, tj = ti.ravel(), tj.ravel()
    th = _hash(np.mod(ti, tex.wrap_u) if tex.wrap_u else ti, tj, tex.seed)
    # centres relative to the block's corner, in float32 (micrometre precision over a block of
    # metres): the (N, 9) gathers and distances below are the hot loop of the renderer
    o = lo.astype(np.float64) * s
    tpx = ((ti + 0.1 + 0.8 * _unit(th, 0)) * s - o[0]).astype(np.float32)
    tpy = ((tj + 0.1 + 0.8 * _unit(th, 10)) * s - o[1]).astype(np.float32)
    colours = _cell_colour(th, palette)  # (cells, 3): one colour per cell of the block
    base = (g[:, 0] - lo[0]) * span[1] + (g[:, 1] - lo[1])
    # nearest and second-nearest cell centres among the 3 x 3 neighbouring grid cells: all nine
    # squared distances at once, then two arg-minima (the first of equal distances wins)
    offsets = np.array([di * span[1] + dj for di in (-1, 0, 1) for dj in (-1, 0, 1)])
    k9 = base[:, None] + offsets[None, :]  # (N, 9) block indices
    lu = (uv[:, 0] - o[0]).astype(np.float32)[:, None]
    lv = (uv[:, 1] - o[1]).astype(np.float32)[:, None]
    d = np.square(lu - tpx[k9])
    d += np.square(lv - tpy[k9])
    rows = np.arange(n)
    i1 = np.argmin(d, axis=1)
    d1 = d[rows, i1].astype(np.float64)
    d[rows, i1] = np.inf
    i2 = np.argmin(d, axis=1)
    d2 = d[rows, i2].astype(np.float64)
    k1, k2 = k9[rows, i1], k9[rows, i2]
    # distance to the bisector of the two nearest centres: the cell edge
    sep = np.maximum(np.hypot(tpx[k2] - tpx[k1], tpy[k2] - tpy[k1]).astype(np.float64), 1e-9)
    edge = (d2 - d1) / (2.0 * sep)
    blend = np.clip(0.5 - edge / width, 0.0, 0.5)
    c1, c2 = colours[k1], colours[k2]
    return c1 + blend[:, None] * (c2 - c1)


def _unit(h: np.ndarray, shift: int) -> np.ndarray:
    """10 bits of ``h`` from ``shift`` as a float in [0, 1]."""
    return ((h >> np.uint64(shift)) & np.uint64(1023)).astype(np.float64) / 1023.0


def _cell_colour(h: np.ndarray, palette: np.ndarray) -> np.ndarray:
    idx = ((h >> np.uint64(20)) % np.uint64(len(palette))).astype(np.int64)
    # a small brightness jitter per cell, so neighbouring cells of one palette colour still differ
    jitter = ((h >> np.uint64(24)) & np.uint64(255)).astype(np.float64) / 255.0 - 0.5
    return palette[idx] * (1.0 + 0.2 * jitter)[:, None]


def make_texture(rng: np.random.Generator, base_rgb: Tuple[float, float, float], cell_range=(0.08, 0.2),
                 wrap_circumference: Optional[float] = None) -> Texture:
    """A seeded texture around ``base_rgb``: five tones of the base colour plus two accents."""
    base = np.asarray(base_rgb, dtype=np.float64)
    # five tones of the base colour (distinct grey levels for ORB) and two accents of other hues
    tones = [base * f for f in (0.55, 0.75, 0.92, 1.08, 1.25)]
    accents = [np.clip(base * 0.4 + rng.uniform(0.15, 0.85, 3) * 0.6, 0, 1) for _ in range(2)]
    palette = tuple(tuple(float(v) for v in np.clip(c + rng.normal(0, 0.03, 3), 0.02, 0.98)) for c in tones + accents)
    cell = float(round(rng.uniform(*cell_range), 3))
    wrap = None
    if wrap_circumference is not None:
        wrap = max(3, int(round(wrap_circumference / cell)))
        cell = wrap_circumference / wrap
    return Texture(palette=palette, cell=cell, seed=int(rng.integers(0, 2**31 - 1)), wrap_u=wrap)
