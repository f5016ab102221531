"""Full images from any pose, rendered in chunks without gradients and without measured depth."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Dict

import torch

from semslam.field.field import SemanticSDFField
from semslam.geometry import Intrinsics
from semslam.render.neus import render_rays
from semslam.render.rays import image_directions, rays_from_pose
from semslam.render.sampling import ray_box_exit, surface_guided_samples


@dataclass(frozen=True)
class RenderSettings:
    """Sampling for novel views: ``n_coarse`` SDF-only march samples, ``n_fine`` samples in a band
    of half-width ``band`` (m) around the first crossing, rays from ``near`` (m), ``chunk`` rays at once."""

    n_coarse: int = 64
    n_fine: int = 24
    band: float = 0.05
    near: float = 0.05
    chunk: int = 2048
    #: no sign change but a coarse SDF below this (m) still counts as a surface (0: off)
    surface_eps: float = 0.01
    #: acc below this means "no surface": depth 0 (invalid) and normal 0 there
    min_acc: float = 0.5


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
    keys = ["rgb", "depth", "acc"] + (["sem"] if semantics else []) + (["normal"] if normals else [])
    out = {k: [] for k in keys}
    eps = max(field.finest_cell_m, 1e-3)
    for a in range(0, dirs.shape[0], settings.chunk):
        o, d = origins[a : a + settings.chunk], dirs[a : a + settings.chunk]
        near, far = near_all[a : a + settings.chunk], far_all[a : a + settings.chunk]
        far = torch.maximum(far, near + 1e-3)
        t, hit = surface_guided_samples(
            field.sdf, o, d, near, far, settings.n_coarse, settings.n_fine, settings.band, settings.surface_eps
        )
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
