"""Full images from any pose, rendered in chunks without gradients and without measured depth."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Dict

import torch

from semslam.field.field import SemanticSDFField
from semslam.geometry import Intrinsics
from semslam.render.neus import render_rays
from semslam.render.rays import image_directions, rays_from_pose
from semslam.render.sampling import band_samples, march, ray_box_exit


@dataclass(frozen=True)
class RenderSettings:
    """Sampling for novel views (no measured depth is used).

    The first surface of each ray comes from an SDF-only march: ``n_coarse`` samples over the
    whole ray for every ``guide_stride``-th pixel in each direction (1: for every pixel); the other
    pixels march ``n_guided`` samples between the nearest and farthest hits of their 4 surrounding
    guide pixels (+- ``guide_margin`` m), and fall back to the full march where those neighbours
    disagree by more than ``guide_max_span`` m, miss, or no crossing is found. ``n_fine`` samples in
    a band of half-width ``band`` (m) around that surface are then volume rendered. Rays start at
    ``near`` (m); ``chunk`` rays are rendered at once.
    """

    n_coarse: int = 64
    n_fine: int = 16
    band: float = 0.04
    near: float = 0.05
    chunk: int = 2048
    guide_stride: int = 4
    n_guided: int = 12
    guide_margin: float = 0.05
    guide_max_span: float = 0.3
    #: no sign change but an SDF sample below this (m) still counts as a surface (0: off)
    surface_eps: float = 0.01
    #: acc below this means "no surface": depth 0 (invalid) and normal 0 there
    min_acc: float = 0.5


def _guide_axis(n: int, k: int) -> torch.Tensor:
    idx = list(range(0, n, k))
    if idx[-1] != n - 1:
        idx.append(n - 1)
    return torch.tensor(idx)


def find_surfaces(
    field: SemanticSDFField,
    intr: Intrinsics,
    origins: torch.Tensor,
    dirs: torch.Tensor,
    near: torch.Tensor,
    far: torch.Tensor,
    settings: RenderSettings,
) -> tuple:
    """First-surface ``t_hit, hit: (H * W,)`` of every pixel ray (see ``RenderSettings``)."""
    full = lambda o, d, a, b: march(field.sdf, o, d, a, b, settings.n_coarse, settings.surface_eps)  # noqa: E731
    k = settings.guide_stride
    h, w = intr.height, intr.width
    if k <= 1 or h < 2 * k or w < 2 * k:
        return full(origins, dirs, near, far)
    dev = origins.device
    us, vs = _guide_axis(w, k).to(dev), _guide_axis(h, k).to(dev)
    g_idx = (vs[:, None] * w + us[None, :]).reshape(-1)
    t_g, hit_g = full(origins[g_idx], dirs[g_idx], near[g_idx], far[g_idx])
    t_g = t_g.view(len(vs), len(us))
    hit_g = hit_g.view(len(vs), len(us))
    u = torch.arange(w, device=dev)
    v = torch.arange(h, device=dev)
    iu0 = (torch.searchsorted(us, u, right=True) - 1).clamp(0, len(us) - 1)
    iv0 = (torch.searchsorted(vs, v, right=True) - 1).clamp(0, len(vs) - 1)
    iu1 = (iu0 + 1).clamp(max=len(us) - 1)
    iv1 = (iv0 + 1).clamp(max=len(vs) - 1)
    corners_t = torch.stack([t_g[iv0][:, iu0], t_g[iv0][:, iu1], t_g[iv1][:, iu0], t_g[iv1][:, iu1]], -1).reshape(-1, 4)
    corners_h = torch.stack([hit_g[iv0][:, iu0], hit_g[iv0][:, iu1], hit_g[iv1][:, iu0], hit_g[iv1][:, iu1]], -1).reshape(-1, 4)
    lo = (corners_t.amin(-1) - settings.guide_margin).clamp_min(0)
    hi = corners_t.amax(-1) + settings.guide_margin
    lo = torch.maximum(lo, near)
    hi = torch.minimum(hi, far)
    guided = corners_h.all(-1) & (hi - lo <= settings.guide_max_span + 2 * settings.guide_margin) & (hi > lo)
    t_hit = torch.zeros_like(near)
    hit = torch.zeros_like(near, dtype=torch.bool)
    gi = guided.nonzero()[:, 0]
    if gi.numel():
        tg, hg = march(field.sdf, origins[gi], dirs[gi], lo[gi], hi[gi], settings.n_guided, settings.surface_eps)
        t_hit[gi] = tg
        hit[gi] = hg
    rest = (~hit).nonzero()[:, 0]
    if rest.numel():
        tr, hr = full(origins[rest], dirs[rest], near[rest], far[rest])
        t_hit[rest] = tr
        hit[rest] = hr
    return t_hit, hit


@torch.no_grad()
def render_image(
    field: SemanticSDFField,
    s: torch.Tensor | float,
    intr: Intrinsics,
    T_local_cam: torch.Tensor,
    settings: RenderSettings = RenderSettings(),
    *,
    semantics: bool = True,
    normals: bool = True,
) -> Dict[str, torch.Tensor]:
    """Render ``rgb (H, W, 3)``, ``sem (H, W, 3)`` in [0, 1], ``depth (H, W)`` z-depth metres (0 where
    nothing is hit), ``normal (H, W, 3)`` unit SDF gradients in the local frame (0 where nothing is hit)
    and ``acc (H, W)``, all float32 torch tensors on the field's device.

    ``T_local_cam: (4, 4)`` float32 camera-to-local pose on the field's device.
    """
    dev = field.bounds_min.device
    dirs_cam = image_directions(intr, dev)
    origins, dirs = rays_from_pose(dirs_cam, T_local_cam)
    near_all, far_all = ray_box_exit(origins, dirs, field.bounds_min, field.bounds_max)
    near_all = near_all.clamp_min(settings.near)
    far_all = torch.maximum(far_all, near_all + 1e-3)
    t_hit_all, hit_all = find_surfaces(field, intr, origins, dirs, near_all, far_all, settings)
    keys = ["rgb", "depth", "acc"] + (["sem"] if semantics else []) + (["normal"] if normals else [])
    out = {k: [] for k in keys}
    eps = max(field.finest_cell_m, 1e-3)
    for a in range(0, dirs.shape[0], settings.chunk):
        sl = slice(a, a + settings.chunk)
        o, d = origins[sl], dirs[sl]
        hit = hit_all[sl]
        t = band_samples(t_hit_all[sl], hit, near_all[sl], far_all[sl], settings.n_fine, settings.band)
        r = render_rays(field, o, d, t, s, semantics=semantics)
        acc = r["acc"]
        ok = hit & (acc > settings.min_acc)
        depth = torch.where(ok, r["depth"] / acc.clamp_min(1e-6), torch.zeros_like(acc))
        out["rgb"].append(r["rgb"])
        out["depth"].append(depth)
        out["acc"].append(acc)
        if semantics:
            out["sem"].append(r["sem"])
        if normals:
            p = o + depth[:, None] * d
            g = field.sdf_gradient(p, eps)
            nrm = g / g.norm(dim=-1, keepdim=True).clamp_min(1e-9)
            out["normal"].append(torch.where(ok[:, None], nrm, torch.zeros_like(nrm)))
    h, w = intr.height, intr.width
    res = {}
    for k, v in out.items():
        x = torch.cat(v)
        res[k] = x.view(h, w, -1) if x.ndim == 2 else x.view(h, w)
    return res
