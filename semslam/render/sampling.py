"""Where to put samples along rays.

Training uses depth-guided sampling (uniform samples plus a band around the measured depth;
uniform only where the depth is invalid). Rendering from an arbitrary pose must not use any
measured depth: ``surface_guided_samples`` finds the first zero crossing of the SDF on a coarse
uniform march and then samples a band around it.
"""

from __future__ import annotations

from typing import Callable, Optional, Tuple

import torch


def ray_box_exit(origins: torch.Tensor, dirs: torch.Tensor, bmin: torch.Tensor, bmax: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
    """Ray parameters ``(t_enter, t_exit): (N,)`` of the box ``[bmin, bmax]`` (t_enter >= 0).

    Rays that miss the box get ``t_exit <= t_enter``.
    """
    inv = 1.0 / torch.where(dirs.abs() < 1e-9, torch.full_like(dirs, 1e-9), dirs)
    t0 = (bmin - origins) * inv
    t1 = (bmax - origins) * inv
    t_enter = torch.minimum(t0, t1).amax(-1).clamp_min(0.0)
    t_exit = torch.maximum(t0, t1).amin(-1)
    return t_enter, t_exit


def stratified(t0: torch.Tensor, t1: torch.Tensor, n: int, perturb: bool, generator: Optional[torch.Generator] = None) -> torch.Tensor:
    """``n`` samples ``(N, n)`` per ray in ``[t0, t1]``: bin centres, or one random point per bin."""
    base = torch.arange(n, dtype=t0.dtype, device=t0.device)
    if perturb:
        u = torch.rand(t0.shape[0], n, dtype=t0.dtype, device=t0.device, generator=generator)
    else:
        u = torch.full((t0.shape[0], n), 0.5, dtype=t0.dtype, device=t0.device)
    frac = (base + u) / n
    return t0[:, None] + (t1 - t0)[:, None] * frac


def depth_guided_samples(
    depth: torch.Tensor,
    near: torch.Tensor,
    far: torch.Tensor,
    n_uniform: int,
    n_band: int,
    band: float,
    perturb: bool = True,
    generator: Optional[torch.Generator] = None,
) -> torch.Tensor:
    """Sorted samples ``(N, n_uniform + n_band)`` for training rays.

    ``depth: (N,)`` measured z-depth (0 = invalid); ``near, far: (N,)`` the usable ray range.
    Valid rays: ``n_uniform`` stratified samples in ``[near, depth + band]`` plus ``n_band`` in
    ``[depth - band, depth + band]``; invalid rays: all samples stratified over ``[near, far]``.
    """
    valid = depth > 0
    far_v = torch.where(valid, torch.minimum(depth + band, far), far)
    far_v = torch.maximum(far_v, near + 1e-3)
    uni = stratified(near, far_v, n_uniform, perturb, generator)
    band_lo = torch.where(valid, (depth - band).clamp_min(0.0), near)
    band_hi = torch.where(valid, depth + band, far_v)
    extra = stratified(band_lo, torch.maximum(band_hi, band_lo + 1e-3), n_band, perturb, generator)
    t = torch.cat([uni, extra], dim=-1)
    return torch.sort(t, dim=-1).values


def first_zero_crossing(t: torch.Tensor, sdf: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
    """Linear interpolation of the first + to - crossing of ``sdf: (N, S)`` at samples ``t: (N, S)``.

    Returns ``t_hit: (N,)`` and ``hit: (N,) bool`` (False where the SDF never crosses).
    """
    cross = (sdf[:, :-1] > 0) & (sdf[:, 1:] <= 0)
    hit = cross.any(-1)
    # argmax of a bool picks the first True.
    i = cross.to(torch.uint8).argmax(-1, keepdim=True)
    s0 = sdf.gather(1, i)[:, 0]
    s1 = sdf.gather(1, i + 1)[:, 0]
    t0 = t.gather(1, i)[:, 0]
    t1 = t.gather(1, i + 1)[:, 0]
    frac = (s0 / (s0 - s1).clamp_min(1e-12)).clamp(0.0, 1.0)
    return t0 + (t1 - t0) * frac, hit


def surface_guided_samples(
    sdf_fn: Callable[[torch.Tensor], torch.Tensor],
    origins: torch.Tensor,
    dirs: torch.Tensor,
    near: torch.Tensor,
    far: torch.Tensor,
    n_coarse: int,
    n_fine: int,
    band: float,
    surface_eps: float = 0.0,
    max_points: int = 65536,
) -> Tuple[torch.Tensor, torch.Tensor]:
    """Samples ``(N, n_fine)`` for rendering without measured depth, and ``hit: (N,)``.

    A coarse uniform march of ``n_coarse`` SDF-only evaluations finds the first surface crossing;
    ``n_fine`` samples then cover ``[t_hit - band, t_hit + band]``. A ray without a sign change
    whose smallest coarse SDF is below ``surface_eps`` (a surface the march grazed, or whose far
    side is not yet carved negative) is centred on that minimum instead. Other rays get ``n_fine``
    uniform samples over ``[near, far]``. Call under ``torch.no_grad``; the SDF is evaluated
    ``max_points`` at a time (the encoding's temporaries are ~100 bytes per point and level).
    """
    tc = stratified(near, far, n_coarse, perturb=False)
    pts = (origins[:, None, :] + tc[..., None] * dirs[:, None, :]).reshape(-1, 3)
    sdf = torch.cat([sdf_fn(pts[a : a + max_points]) for a in range(0, pts.shape[0], max_points)]).reshape(tc.shape)
    t_hit, hit = first_zero_crossing(tc, sdf)
    if surface_eps > 0:
        smin, imin = sdf.min(-1, keepdim=True)
        near_miss = ~hit & (smin[:, 0] < surface_eps)
        t_hit = torch.where(near_miss, tc.gather(1, imin)[:, 0], t_hit)
        hit = hit | near_miss
    lo = torch.where(hit, (t_hit - band).clamp_min(0.0), near)
    hi = torch.where(hit, t_hit + band, far)
    return stratified(lo, torch.maximum(hi, lo + 1e-3), n_fine, perturb=False), hit
