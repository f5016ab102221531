"""Full images from any pose, rendered in chunks without gradients and without measured depth."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, Optional, Tuple

import numpy as np
import torch

from semslam.field.field import SemanticSDFField
from semslam.geometry import Intrinsics
from semslam.geometry.shapes import check_shape
from semslam.render.neus import render_rays
from semslam.render.rays import image_directions, rays_from_pose
from semslam.render.sampling import band_samples, march, ray_box_exit

#: the outputs of ``render_rays`` that ``_past_grazes`` composites
_LAYERED = ("rgb", "sem", "depth", "acc")


@dataclass(frozen=True)
class RenderSettings:
    """Sampling for novel views (no measured depth is used).

    The first surface of each ray comes from an SDF-only march: ``n_coarse`` samples over the
    whole ray for every ``guide_stride``-th pixel in each direction (1: for every pixel); the other
    pixels march ``n_guided`` samples between the nearest and farthest hits of their 4 surrounding
    guide pixels (+- ``guide_margin`` m), and fall back to the full march where those neighbours
    disagree by more than ``guide_max_span`` m, miss, or no crossing is found. ``n_fine`` samples in
    a band of half-width ``band`` (m) around that surface are then volume rendered; a ray that only
    grazed that surface marches on to the next (``past_grazes``). Rays start at ``near`` (m);
    ``chunk`` rays are rendered at once.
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
    #: a ray whose band holds at most ``min_acc`` (it grazed a silhouette, or passed within
    #: ``surface_eps`` of one) marches on past that band up to this many times, and what lies
    #: behind is composited under it (0: such a ray renders nothing)
    past_grazes: int = 2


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
    pixels: Optional[torch.Tensor] = None,
) -> tuple:
    """First-surface ``t_hit, hit: (M,)`` of the pixel rays ``pixels: (M,)`` (flat row-major indices;
    default all ``H * W``) of a full image's ``origins, dirs, near, far: (H * W, ...)`` (see
    ``RenderSettings``). Only the guide pixels around the asked ones are marched, so a pixel gets the
    same answer whether it is rendered alone or with the whole image."""
    f = "find_surfaces"
    dims = check_shape(f, "origins", origins, ("H * W", 3), {"H * W": intr.height * intr.width})
    check_shape(f, "dirs", dirs, ("H * W", 3), dims)
    check_shape(f, "near", near, ("H * W",), dims)
    check_shape(f, "far", far, ("H * W",), dims)
    if pixels is not None:
        check_shape(f, "pixels", pixels, ("M",))
    full = lambda o, d, a, b: march(field.sdf, o, d, a, b, settings.n_coarse, settings.surface_eps)  # noqa: E731
    k = settings.guide_stride
    h, w = intr.height, intr.width
    dev = origins.device
    sel = torch.arange(h * w, device=dev) if pixels is None else pixels.to(dev)
    if sel.numel() == 0:
        return torch.zeros(0, device=dev, dtype=near.dtype), torch.zeros(0, device=dev, dtype=torch.bool)
    if k <= 1 or h < 2 * k or w < 2 * k:
        return full(origins[sel], dirs[sel], near[sel], far[sel])
    us, vs = _guide_axis(w, k).to(dev), _guide_axis(h, k).to(dev)
    nu = len(us)
    iu0 = (torch.searchsorted(us, sel % w, right=True) - 1).clamp(0, nu - 1)
    iv0 = (torch.searchsorted(vs, sel // w, right=True) - 1).clamp(0, len(vs) - 1)
    iu1 = (iu0 + 1).clamp(max=nu - 1)
    iv1 = (iv0 + 1).clamp(max=len(vs) - 1)
    corner = torch.stack([iv0 * nu + iu0, iv0 * nu + iu1, iv1 * nu + iu0, iv1 * nu + iu1], -1)  # (M, 4) guide ids
    needed = torch.unique(corner)
    g_pix = vs[needed // nu] * w + us[needed % nu]
    t_grid = torch.zeros(len(vs) * nu, device=dev, dtype=near.dtype)
    hit_grid = torch.zeros(len(vs) * nu, device=dev, dtype=torch.bool)
    t_grid[needed], hit_grid[needed] = full(origins[g_pix], dirs[g_pix], near[g_pix], far[g_pix])
    corners_t, corners_h = t_grid[corner], hit_grid[corner]
    o, d, a, b = origins[sel], dirs[sel], near[sel], far[sel]
    lo = torch.maximum((corners_t.amin(-1) - settings.guide_margin).clamp_min(0), a)
    hi = torch.minimum(corners_t.amax(-1) + settings.guide_margin, b)
    guided = corners_h.all(-1) & (hi - lo <= settings.guide_max_span + 2 * settings.guide_margin) & (hi > lo)
    t_hit = torch.zeros_like(a)
    hit = torch.zeros_like(a, dtype=torch.bool)
    gi = guided.nonzero()[:, 0]
    if gi.numel():
        tg, hg = march(field.sdf, o[gi], d[gi], lo[gi], hi[gi], settings.n_guided, settings.surface_eps)
        t_hit[gi] = tg
        hit[gi] = hg
    rest = (~hit).nonzero()[:, 0]
    if rest.numel():
        tr, hr = full(o[rest], d[rest], a[rest], b[rest])
        t_hit[rest] = tr
        hit[rest] = hr
    return t_hit, hit


def pixels_crossing_box(intr: Intrinsics, T_box_cam: np.ndarray, lo: np.ndarray, hi: np.ndarray,
                        near: float = 0.0) -> np.ndarray:
    """``(H, W) bool``: the pixels whose ray from ``T_box_cam: (4, 4)`` (camera -> the box's frame)
    crosses the box ``[lo, hi]`` (``(3,)`` each) beyond ``near`` metres of z-depth."""
    f = "pixels_crossing_box"
    T_box_cam, lo, hi = np.asarray(T_box_cam), np.asarray(lo), np.asarray(hi)
    check_shape(f, "T_box_cam", T_box_cam, (4, 4))
    check_shape(f, "lo", lo, (3,))
    check_shape(f, "hi", hi, (3,))
    dirs_cam = image_directions(intr, "cpu")
    T = torch.as_tensor(T_box_cam, dtype=torch.float32)
    origins, dirs = rays_from_pose(dirs_cam, T)
    t0, t1 = ray_box_exit(origins, dirs, torch.as_tensor(lo, dtype=torch.float32),
                          torch.as_tensor(hi, dtype=torch.float32))
    return (t1 > t0.clamp_min(near)).numpy().reshape(intr.height, intr.width)


def _past_grazes(field: SemanticSDFField, s, o: torch.Tensor, d: torch.Tensor, t_hit: torch.Tensor,
                 hit: torch.Tensor, far: torch.Tensor, r: Dict[str, torch.Tensor], settings: RenderSettings,
                 semantics: bool) -> Dict[str, torch.Tensor]:
    """``r`` (``render_rays`` of the band around ``t_hit: (N,)``) with each grazing ray (``hit`` and
    ``acc <= min_acc``) marched on from the band's end to ``far: (N,)`` and the next surface's band
    composited behind it (``rgb``, ``acc`` by transmittance), up to ``settings.past_grazes`` times.
    The depth and semantic colour are those of the layer holding most of the weight: a mean of the
    silhouette's and the background's depths lies on neither surface, and a blend of their label
    colours decodes to neither class."""
    todo = hit & (r["acc"] <= settings.min_acc)
    if not bool(todo.any()):  # most chunks: nothing grazed, nothing to copy
        return r
    out = {k: r[k].clone() for k in _LAYERED if k in r}
    main = out["acc"].clone()  # the weight of the layer whose depth and label the ray reports
    t_end = t_hit + settings.band
    for _ in range(settings.past_grazes):
        gi = (todo & (far > t_end + 1e-3)).nonzero()[:, 0]
        if gi.numel() == 0:
            break
        t2, h2 = march(field.sdf, o[gi], d[gi], t_end[gi], far[gi], settings.n_coarse, settings.surface_eps)
        gi, t2 = gi[h2], t2[h2]
        todo = torch.zeros_like(todo)
        if gi.numel() == 0:
            break
        t = band_samples(t2, torch.ones_like(t2, dtype=torch.bool), t_end[gi], far[gi], settings.n_fine,
                         settings.band).clamp_min(t_end[gi, None])
        r2 = render_rays(field, o[gi], d[gi], t, s, semantics=semantics)
        trans = 1.0 - out["acc"][gi]
        w2 = trans * r2["acc"]
        acc = out["acc"][gi] + w2
        out["rgb"][gi] = out["rgb"][gi] + trans[:, None] * r2["rgb"]
        # the raw (weighted) depth and semantic colour, so that / acc gives the main layer's own
        behind = w2 > main[gi]
        depth2 = r2["depth"] / r2["acc"].clamp_min(1e-6)
        depth1 = out["depth"][gi] / out["acc"][gi].clamp_min(1e-6)
        out["depth"][gi] = torch.where(behind, depth2, depth1) * acc
        if semantics:
            sem2 = r2["sem"] / r2["acc"].clamp_min(1e-6)[:, None]
            sem1 = out["sem"][gi] / out["acc"][gi].clamp_min(1e-6)[:, None]
            out["sem"][gi] = torch.where(behind[:, None], sem2, sem1) * acc[:, None]
        main[gi] = torch.maximum(main[gi], w2)
        out["acc"][gi] = acc
        t_end = t_end.clone()
        t_end[gi] = t2 + settings.band
        todo[gi] = acc <= settings.min_acc
    return {**r, **out}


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
    pixels: Optional[torch.Tensor] = None,
    t_range: Optional[Tuple[torch.Tensor, torch.Tensor]] = None,
) -> Dict[str, torch.Tensor]:
    """Render ``rgb (H, W, 3)``, ``sem (H, W, 3)`` in [0, 1], ``depth (H, W)`` z-depth metres (0 where
    nothing is hit), ``normal (H, W, 3)`` unit SDF gradients in the local frame (0 where nothing is hit)
    and ``acc (H, W)``, all float32 torch tensors on the field's device.

    ``T_local_cam: (4, 4)`` float32 camera-to-local pose on the field's device. ``pixels: (M,)``
    flat row-major indices of the pixels to render (default all); every other pixel is 0.
    ``t_range: (t_lo, t_hi)``, ``(H * W,)`` each: the part of each ray (in z-depth, the camera
    directions have z = 1) to render, within the field's box (default all of it).
    """
    check_shape("render_image", "T_local_cam", T_local_cam, (4, 4))
    if pixels is not None:
        check_shape("render_image", "pixels", pixels, ("M",))
    dev = field.bounds_min.device
    dirs_cam = image_directions(intr, dev)
    origins, dirs = rays_from_pose(dirs_cam, T_local_cam)
    near_all, far_all = ray_box_exit(origins, dirs, field.bounds_min, field.bounds_max)
    near_all = near_all.clamp_min(settings.near)
    if t_range is not None:
        check_shape("render_image", "t_range[0]", t_range[0], ("H * W",), {"H * W": dirs.shape[0]})
        check_shape("render_image", "t_range[1]", t_range[1], ("H * W",), {"H * W": dirs.shape[0]})
        near_all = torch.maximum(near_all, t_range[0].to(dev, near_all.dtype))
        far_all = torch.minimum(far_all, t_range[1].to(dev, far_all.dtype))
    far_all = torch.maximum(far_all, near_all + 1e-3)
    sel = torch.arange(dirs.shape[0], device=dev) if pixels is None else pixels.to(dev)
    t_hit_all, hit_all = find_surfaces(field, intr, origins, dirs, near_all, far_all, settings, sel)
    origins, dirs, near_all, far_all = origins[sel], dirs[sel], near_all[sel], far_all[sel]
    keys = ["rgb", "depth", "acc"] + (["sem"] if semantics else []) + (["normal"] if normals else [])
    out = {k: [] for k in keys}
    eps = max(field.finest_cell_m, 1e-3)
    for a in range(0, dirs.shape[0], settings.chunk):
        sl = slice(a, a + settings.chunk)
        o, d = origins[sl], dirs[sl]
        hit = hit_all[sl]
        t = band_samples(t_hit_all[sl], hit, near_all[sl], far_all[sl], settings.n_fine, settings.band)
        r = render_rays(field, o, d, t, s, semantics=semantics)
        if settings.past_grazes > 0:
            r = _past_grazes(field, s, o, d, t_hit_all[sl], hit, far_all[sl], r, settings, semantics)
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
        x = torch.cat(v) if v else torch.zeros((0, 3) if k in ("rgb", "sem", "normal") else (0,), device=dev)
        full = torch.zeros((h * w,) + tuple(x.shape[1:]), dtype=torch.float32, device=dev)
        full[sel] = x
        res[k] = full.view(h, w, -1) if full.ndim == 2 else full.view(h, w)
    return res
