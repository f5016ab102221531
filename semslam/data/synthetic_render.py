"""The ray caster of the synthetic scene (numpy, vectorised): one ray per pixel centre gives depth
(z along the optical axis), class and instance labels; colour is the textured albedo times
view-independent Lambert shading under fixed directional lights (no specular), with 2x2
supersampling on pixels where the visible surface changes (silhouettes, creases), so edges are
anti-aliased while depth and labels stay the exact values at the pixel centre."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, Optional, Sequence, Tuple

import numpy as np

from semslam.data.synthetic_primitives import Primitive, intersect, surface_frame
from semslam.data.synthetic_texture import sample_texture
from semslam.geometry import Intrinsics

#: ambient term and (direction, strength) of the fixed lights, world frame (z up)
AMBIENT = 0.42
LIGHTS = (
    (np.array([0.35, 0.55, 1.0]) / np.linalg.norm([0.35, 0.55, 1.0]), 0.42),
    (np.array([-0.7, -0.3, 0.45]) / np.linalg.norm([-0.7, -0.3, 0.45]), 0.22),
)
_SUBPIXEL = ((-0.25, -0.25), (0.25, -0.25), (-0.25, 0.25), (0.25, 0.25))


@dataclass
class Hits:
    """Nearest hits of N rays: ``t: (N,)`` (ray parameter; z-depth for z = 1 directions),
    ``prim: (N,) int32`` (-1 on a miss), ``face: (N,) int8``."""

    t: np.ndarray
    prim: np.ndarray
    face: np.ndarray


def _screen_rect(
    p: Primitive, T_cam_world: np.ndarray, intr: Intrinsics
) -> Optional[Tuple[float, float, float, float]]:
    """Conservative pixel rectangle ``(u0, u1, v0, v1)`` the primitive can cover, ``()`` when it
    is entirely behind the camera, None when it straddles the image plane (no culling)."""
    lo, hi = p.aabb()
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    c = corners @ T_cam_world[:3, :3].T + T_cam_world[:3, 3]
    if np.all(c[:, 2] <= 0):
        return ()
    if np.any(c[:, 2] <= 1e-3):
        return None
    u = intr.fx * c[:, 0] / c[:, 2] + intr.cx
    v = intr.fy * c[:, 1] / c[:, 2] + intr.cy
    return u.min() - 1, u.max() + 1, v.min() - 1, v.max() + 1


def cast_rays(prims: Sequence[Primitive], origin: np.ndarray, dirs: np.ndarray, uv: np.ndarray,
              T_cam_world: np.ndarray, intr: Intrinsics, grid: Optional[Tuple[int, int]] = None) -> Hits:
    """Nearest hits of rays ``origin + t * dirs`` (``dirs: (N, 3)`` world, ``uv: (N, 2)`` their
    pixel coordinates, used to skip primitives outside their projected rectangle). ``grid=(H, W)``
    says the rays are every pixel centre in row-major order (rectangles become index ranges)."""
    n = len(dirs)
    best_t = np.full(n, np.inf)
    best_p = np.full(n, -1, dtype=np.int32)
    best_f = np.zeros(n, dtype=np.int8)
    for k, p in enumerate(prims):
        rect = None if p.inverted else _screen_rect(p, T_cam_world, intr)
        if rect == ():
            continue
        if rect is None:
            idx = None
        elif grid is not None:
            # the full pixel grid in row-major order: the rectangle's rows and columns directly
            u0, u1, v0, v1 = rect
            H, W = grid
            c = np.arange(max(0, int(np.ceil(u0))), min(W - 1, int(np.floor(u1))) + 1)
            r = np.arange(max(0, int(np.ceil(v0))), min(H - 1, int(np.floor(v1))) + 1)
            if len(c) == 0 or len(r) == 0:
                continue
            idx = (r[:, None] * W + c[None, :]).ravel()
        else:
            u0, u1, v0, v1 = rect
            idx = np.flatnonzero((uv[:, 0] >= u0) & (uv[:, 0] <= u1) & (uv[:, 1] >= v0) & (uv[:, 1] <= v1))
            if len(idx) == 0:
                continue
        d = dirs if idx is None else dirs[idx]
        t, f = intersect(p, origin, d)
        cur = best_t if idx is None else best_t[idx]
        better = t < cur
        sel = np.flatnonzero(better) if idx is None else idx[better]
        best_t[sel] = t[better]
        best_p[sel] = k
        best_f[sel] = f[better]
    return Hits(best_t, best_p, best_f)


def shade(
    prims: Sequence[Primitive], origin: np.ndarray, dirs: np.ndarray, hits: Hits, pixel_angle: float
) -> np.ndarray:
    """Linear colour ``(N, 3)`` in [0, 1] of the hits: texture albedo (box-filtered over the
    pixel footprint) times ambient plus Lambert terms. Misses are black."""
    out = np.zeros((len(dirs), 3))
    # group the rays by (primitive, face) with one sort instead of a mask per group
    key = hits.prim.astype(np.int64) * 8 + hits.face
    order = np.argsort(key, kind="stable")
    keys, starts = np.unique(key[order], return_index=True)
    ends = np.append(starts[1:], len(order))
    for kf, a, b in zip(keys, starts, ends):
        k, face = divmod(int(kf), 8)
        if k < 0:
            continue
        p = prims[k]
        idx = order[a:b]
        d = dirs[idx]
        pts = origin + hits.t[idx, None] * d
        normal, tex_uv, u_scale = surface_frame(p, pts, face)
        dn = np.linalg.norm(d, axis=1)
        cos = np.abs(np.einsum("ij,ij->i", normal, d)) / dn
        footprint = hits.t[idx] * dn * pixel_angle / np.maximum(cos, 0.25)
        albedo = sample_texture(p.textures[face], tex_uv, footprint, u_scale)
        light = np.full(len(idx), AMBIENT)
        for direction, strength in LIGHTS:
            light += strength * np.maximum(normal @ direction, 0.0)
        out[idx] = albedo * light[:, None]
    return np.clip(out, 0.0, 1.0)


def camera_rays(intr: Intrinsics, T_world_cam: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """World directions ``(N, 3)`` through pixels ``(u, v)`` with camera-frame z = 1 (so the ray
    parameter of a hit is its z-depth)."""
    R = T_world_cam[:3, :3]
    x = (u - intr.cx) / intr.fx
    y = (v - intr.cy) / intr.fy
    # column by column: a (N, 3) @ (3, 3) matmul is several times slower here
    return np.stack([R[k, 0] * x + R[k, 1] * y + R[k, 2] for k in range(3)], axis=1)


def label_tables(prims: Sequence[Primitive]) -> Tuple[np.ndarray, np.ndarray]:
    """``(P, 6)`` class and instance ids per (primitive, face) for fast label lookup."""
    cls = np.zeros((len(prims), 6), dtype=np.int32)
    inst = np.zeros((len(prims), 6), dtype=np.int32)
    for k, p in enumerate(prims):
        cls[k, : len(p.classes)] = p.classes
        inst[k, : len(p.instances)] = p.instances
    return cls, inst


def render_view(
    prims: Sequence[Primitive], intr: Intrinsics, T_world_cam: np.ndarray, supersample: bool = True
) -> Dict[str, np.ndarray]:
    """Render one view: ``rgb (H, W, 3) uint8``, ``depth (H, W) float32`` z-depth in metres (0 where
    nothing is hit), ``semantic`` and ``instance`` ``(H, W) int32``."""
    H, W = intr.height, intr.width
    T_world_cam = np.asarray(T_world_cam, dtype=np.float64)
    T_cam_world = np.linalg.inv(T_world_cam)
    origin = T_world_cam[:3, 3]
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    u, v = u.ravel(), v.ravel()
    uv = np.stack([u, v], axis=1)
    dirs = camera_rays(intr, T_world_cam, u, v)
    hits = cast_rays(prims, origin, dirs, uv, T_cam_world, intr, grid=(H, W))
    pixel_angle = 1.0 / max(intr.fx, intr.fy)
    colour = shade(prims, origin, dirs, hits, pixel_angle)
    if supersample:
        key = (hits.prim.astype(np.int64) * 8 + hits.face).reshape(H, W)
        edge = np.zeros((H, W), dtype=bool)
        dx = key[:, 1:] != key[:, :-1]
        dy = key[1:, :] != key[:-1, :]
        edge[:, 1:] |= dx
        edge[:, :-1] |= dx
        edge[1:, :] |= dy
        edge[:-1, :] |= dy
        idx = np.flatnonzero(edge.ravel())
        if len(idx):
            # all sub-samples of all edge pixels in one batch (the per-primitive work is paid once)
            su = np.concatenate([u[idx] + ou for ou, _ in _SUBPIXEL])
            sv = np.concatenate([v[idx] + ov for _, ov in _SUBPIXEL])
            sd = camera_rays(intr, T_world_cam, su, sv)
            sh = cast_rays(prims, origin, sd, np.stack([su, sv], axis=1), T_cam_world, intr)
            # the sub-samples are half a pixel apart: their footprint is half a pixel
            sub = shade(prims, origin, sd, sh, 0.5 * pixel_angle).reshape(len(_SUBPIXEL), len(idx), 3)
            colour[idx] = sub.mean(axis=0)
    cls_table, inst_table = label_tables(prims)
    hit = hits.prim >= 0
    pk = np.where(hit, hits.prim, 0)
    semantic = np.where(hit, cls_table[pk, hits.face], 0).reshape(H, W)
    instance = np.where(hit, inst_table[pk, hits.face], 0).reshape(H, W)
    depth = np.where(hit & np.isfinite(hits.t), hits.t, 0.0).reshape(H, W).astype(np.float32)
    rgb = np.round(colour * 255.0).astype(np.uint8).reshape(H, W, 3)
    return {"rgb": rgb, "depth": depth, "semantic": semantic.astype(np.int32), "instance": instance.astype(np.int32)}
