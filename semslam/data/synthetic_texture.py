"""Procedural, band-limited surface textures of the synthetic scene.

A texture is a mosaic of rectangular tiles (optionally offset every other row, like bricks) whose
colours come from a seeded hash of the tile index: non-repeating, rich in L-, T- and X-junctions
(corners ORB finds), and piecewise constant, so a neural field can learn it. Every lookup is
box-filtered over the pixel footprint (at least ``MIN_SOFTNESS``): edges are anti-aliased
exactly, with no per-pixel noise.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Tuple

import numpy as np

#: smallest edge width in metres: keeps the texture band-limited even for very close views
MIN_SOFTNESS = 0.004


@dataclass(frozen=True)
class Texture:
    """A tile mosaic on a surface parameterised by ``uv`` in metres.

    ``palette``: colours (K, 3) in [0, 1]; ``tile``: tile size (u, v) in metres; ``bricks``:
    offset odd rows by half a tile; ``wrap_u``: number of tiles around a closed surface (cylinder,
    sphere) so the seam is a tile edge; ``seed``: the hash seed.
    """

    palette: Tuple[Tuple[float, float, float], ...]
    tile: Tuple[float, float]
    seed: int
    bricks: bool = False
    wrap_u: Optional[int] = None

    def to_dict(self) -> dict:
        return {"palette": [list(c) for c in self.palette], "tile": list(self.tile), "seed": self.seed,
                "bricks": self.bricks, "wrap_u": self.wrap_u}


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


def _tile_colour(tex: Texture, i: np.ndarray, j: np.ndarray, palette: np.ndarray) -> np.ndarray:
    if tex.wrap_u:
        i = np.mod(i, tex.wrap_u)
    h = _hash(i, j, tex.seed)
    idx = (h % np.uint64(len(palette))).astype(np.int64)
    # a small brightness jitter per tile, so neighbouring tiles of one palette colour still differ
    jitter = ((h >> np.uint64(8)) % np.uint64(256)).astype(np.float64) / 255.0 - 0.5
    return palette[idx] * (1.0 + 0.16 * jitter)[:, None]


def _edge_blend(x: np.ndarray, size: float, width: np.ndarray) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Cell index, side of the nearer edge (-1 / +1) and that neighbour's box-filter weight."""
    s = x / size
    cell = np.floor(s)
    f = s - cell
    side = np.where(f < 0.5, -1, 1)
    dist = np.minimum(f, 1.0 - f) * size
    weight = np.clip(0.5 - dist / width, 0.0, 0.5)
    return cell.astype(np.int64), side, weight


def sample_texture(tex: Texture, uv: np.ndarray, footprint: np.ndarray, u_scale: Optional[np.ndarray] = None) -> np.ndarray:
    """Albedo ``(N, 3)`` float64 of ``tex`` at ``uv: (N, 2)`` metres, box-filtered over
    ``footprint: (N,)`` metres. ``u_scale: (N,)`` (> 0) widens the filter along u where the
    parameterisation compresses u (a sphere towards its poles)."""
    palette = np.asarray(tex.palette, dtype=np.float64)
    su, sv = tex.tile
    width = np.maximum(footprint, MIN_SOFTNESS)
    j, sy, ay = _edge_blend(uv[:, 1], sv, width)
    width_u = width if u_scale is None else width / u_scale
    out = np.zeros((len(uv), 3))
    for row, wrow in ((j, 1.0 - ay), (j + sy, ay)):
        shift = 0.5 * su * np.mod(row, 2) if tex.bricks else 0.0
        i, sx, ax = _edge_blend(uv[:, 0] + shift, su, width_u)
        c = (1.0 - ax)[:, None] * _tile_colour(tex, i, row, palette) + ax[:, None] * _tile_colour(tex, i + sx, row, palette)
        out += wrow[:, None] * c
    return out


def make_texture(rng: np.random.Generator, base_rgb: Tuple[float, float, float], tile_range=(0.08, 0.2),
                 bricks: Optional[bool] = None, wrap_circumference: Optional[float] = None) -> Texture:
    """A seeded texture around ``base_rgb``: four tones of the base colour plus one accent."""
    base = np.asarray(base_rgb, dtype=np.float64)
    tones = [base * f for f in (0.62, 0.82, 1.0, 1.18)]
    accent = np.clip(base * 0.5 + rng.uniform(0.2, 0.8, 3) * 0.5, 0, 1)
    palette = tuple(tuple(float(v) for v in np.clip(c + rng.normal(0, 0.03, 3), 0.02, 0.98)) for c in tones + [accent])
    su, sv = (float(round(rng.uniform(*tile_range), 3)) for _ in range(2))
    wrap = None
    if wrap_circumference is not None:
        wrap = max(3, int(round(wrap_circumference / su)))
        su = wrap_circumference / wrap
    return Texture(palette=palette, tile=(su, sv), seed=int(rng.integers(0, 2**31 - 1)),
                   bricks=bool(rng.random() < 0.4) if bricks is None else bricks, wrap_u=wrap)
