"""Where to put samples along rays.

Training uses depth-guided sampling (uniform samples plus a band around the measured depth;
uniform only where the depth is invalid). Rendering from an arbitrary pose must not use any
measured depth: ``surface_guided_samples`` finds the first zero crossing of the SDF on a coarse
uniform march and then samples a band around it. Training without depth (``mapping.use_depth:
false``) samples coarse to fine: ``hierarchical_samples`` draws importance samples from the NeuS
weights of a stratified coarse pass (``sample_pdf``).
"""

from __future__ import annotations

from typing import Callable, Optional, Tuple

import torch

from semslam.geometry.shapes import check_shape
from semslam.render.neus import render_weights


def ray_box_exit(
    origins: torch.Tensor, dirs: torch.Tensor, bmin: torch.Tensor, bmax: torch.Tensor
) -> Tuple[torch.Tensor, torch.Tensor]:
    """Ray parameters ``(t_enter, t_exit): (N,)`` of the box ``[bmin, bmax]`` (t_enter >= 0).

    ``origins, dirs: (N, 3)``; ``bmin, bmax: (3,)``. Rays that miss the box get ``t_exit <= t_enter``.
    """
    f = "ray_box_exit"
    dims = check_shape(f, "origins", origins, ("N", 3))
    check_shape(f, "dirs", dirs, ("N", 3), dims)
    check_shape(f, "bmin", bmin, (3,))
    check_shape(f, "bmax", bmax, (3,))
    inv = 1.0 / torch.where(dirs.abs() < 1e-9, torch.full_like(dirs, 1e-9), dirs)
    t0 = (bmin - origins) * inv
    t1 = (bmax - origins) * inv
    t_enter = torch.minimum(t0, t1).amax(-1).clamp_min(0.0)
    t_exit = torch.maximum(t0, t1).amin(-1)
    return t_enter, t_exit


def stratified(
    t0: torch.Tensor, t1: torch.Tensor, n: int, perturb: bool, generator: Optional[torch.Generator] = None
) -> torch.Tensor:
    """``n`` samples ``(N, n)`` per ray in ``[t0, t1]`` (``t0, t1: (N,)``): bin centres, or one random
    point per bin."""
    dims = check_shape("stratified", "t0", t0, ("N",))
    check_shape("stratified", "t1", t1, ("N",), dims)
    return _stratified(t0, t1, n, perturb, generator)


def _stratified(
    t0: torch.Tensor, t1: torch.Tensor, n: int, perturb: bool, generator: Optional[torch.Generator] = None
) -> torch.Tensor:
    # ``stratified`` without the shape check, for callers that checked their own arguments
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
    f = "depth_guided_samples"
    dims = check_shape(f, "depth", depth, ("N",))
    check_shape(f, "near", near, ("N",), dims)
    check_shape(f, "far", far, ("N",), dims)
    valid = depth > 0
    far_v = torch.where(valid, torch.minimum(depth + band, far), far)
    far_v = torch.maximum(far_v, near + 1e-3)
    uni = _stratified(near, far_v, n_uniform, perturb, generator)
    band_lo = torch.where(valid, (depth - band).clamp_min(0.0), near)
    band_hi = torch.where(valid, depth + band, far_v)
    extra = _stratified(band_lo, torch.maximum(band_hi, band_lo + 1e-3), n_band, perturb, generator)
    t = torch.cat([uni, extra], dim=-1)
    return torch.sort(t, dim=-1).values


def first_zero_crossing(t: torch.Tensor, sdf: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
    """Linear interpolation of the first + to - crossing of ``sdf: (N, S)`` at samples ``t: (N, S)``.

    Returns ``t_hit: (N,)`` and ``hit: (N,) bool`` (False where the SDF never crosses). S >= 2.
    """
    dims = check_shape("first_zero_crossing", "t", t, ("N", "S>=2"))
    check_shape("first_zero_crossing", "sdf", sdf, ("N", "S"), dims)
    return _first_zero_crossing(t, sdf)


def _first_zero_crossing(t: torch.Tensor, sdf: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
    # ``first_zero_crossing`` without the shape check (``march`` calls it once per chunk)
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


def march(
    sdf_fn: Callable[[torch.Tensor], torch.Tensor],
    origins: torch.Tensor,
    dirs: torch.Tensor,
    t0: torch.Tensor,
    t1: torch.Tensor,
    n: int,
    surface_eps: float = 0.0,
    max_points: int = 65536,
) -> Tuple[torch.Tensor, torch.Tensor]:
    """First surface along each ray in ``[t0, t1]`` from ``n`` evenly spaced SDF evaluations.

    ``origins, dirs: (N, 3)``, ``t0, t1: (N,)``; ``sdf_fn(points (M, 3)) -> (M,)``. Returns
    ``t_hit: (N,)`` (linear interpolation of the first + to - crossing) and ``hit: (N,)``.
    A ray without a sign change whose smallest SDF is below ``surface_eps`` (a surface the march
    grazed, or whose far side is not yet carved negative) is placed at that minimum. The SDF is
    evaluated ``max_points`` at a time (the encoding's temporaries are ~100 bytes per point and
    level). Call under ``torch.no_grad``.
    """
    f = "march"
    dims = check_shape(f, "origins", origins, ("N", 3))
    check_shape(f, "dirs", dirs, ("N", 3), dims)
    check_shape(f, "t0", t0, ("N",), dims)
    check_shape(f, "t1", t1, ("N",), dims)
    rays = max(1, max_points // n)
    t_out, h_out = [], []
    for a in range(0, origins.shape[0], rays):
        o, d = origins[a : a + rays], dirs[a : a + rays]
        tc = _stratified(t0[a : a + rays], t1[a : a + rays], n, perturb=False)
        pts = (o[:, None, :] + tc[..., None] * d[:, None, :]).reshape(-1, 3)
        sdf = sdf_fn(pts).reshape(tc.shape)
        t_hit, hit = _first_zero_crossing(tc, sdf)
        if surface_eps > 0:
            smin, imin = sdf.min(-1, keepdim=True)
            near_miss = ~hit & (smin[:, 0] < surface_eps)
            t_hit = torch.where(near_miss, tc.gather(1, imin)[:, 0], t_hit)
            hit = hit | near_miss
        t_out.append(t_hit)
        h_out.append(hit)
    if not t_out:
        return origins.new_zeros(0), torch.zeros(0, dtype=torch.bool, device=origins.device)
    return torch.cat(t_out), torch.cat(h_out)


def band_samples(
    t_hit: torch.Tensor, hit: torch.Tensor, near: torch.Tensor, far: torch.Tensor, n: int, band: float
) -> torch.Tensor:
    """``n`` evenly spaced samples ``(N, n)`` in ``[t_hit - band, t_hit + band]``, or over
    ``[near, far]`` where ``hit`` is False; ``t_hit, hit, near, far: (N,)``."""
    f = "band_samples"
    dims = check_shape(f, "t_hit", t_hit, ("N",))
    check_shape(f, "hit", hit, ("N",), dims)
    check_shape(f, "near", near, ("N",), dims)
    check_shape(f, "far", far, ("N",), dims)
    lo = torch.where(hit, (t_hit - band).clamp_min(0.0), near)
    hi = torch.where(hit, t_hit + band, far)
    return _stratified(lo, torch.maximum(hi, lo + 1e-3), n, perturb=False)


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
    """Samples ``(N, n_fine)`` for rendering without measured depth, and ``hit: (N,)``, of the rays
    ``origins, dirs: (N, 3)`` over ``near, far: (N,)``.

    A coarse ``march`` of ``n_coarse`` SDF-only evaluations over ``[near, far]`` finds the first
    surface; ``n_fine`` samples then cover ``[t_hit - band, t_hit + band]`` (``[near, far]`` for
    rays that hit nothing). Call under ``torch.no_grad``.
    """
    f = "surface_guided_samples"
    dims = check_shape(f, "origins", origins, ("N", 3))
    check_shape(f, "dirs", dirs, ("N", 3), dims)
    check_shape(f, "near", near, ("N",), dims)
    check_shape(f, "far", far, ("N",), dims)
    t_hit, hit = march(sdf_fn, origins, dirs, near, far, n_coarse, surface_eps, max_points)
    return band_samples(t_hit, hit, near, far, n_fine, band), hit


def sample_pdf(
    bins: torch.Tensor,
    weights: torch.Tensor,
    n: int,
    perturb: bool = True,
    generator: Optional[torch.Generator] = None,
    eps: float = 1e-5,
) -> torch.Tensor:
    """``n`` samples ``(N, n)`` per ray by inverse transform sampling of a piecewise-constant pdf.

    ``bins: (N, K+1)`` sorted bin edges along each ray, ``weights: (N, K)`` >= 0 the (unnormalised)
    mass of each bin. Each bin gets ``eps`` more mass, so a ray whose weights are all 0 (a field
    with no surface yet) samples its range uniformly. ``u`` is stratified (one random draw per
    ``1/n`` of the CDF with ``perturb``, their centres without), so the samples come out sorted.
    No gradient flows to ``weights`` or ``bins`` (the samples are positions, not parameters).
    """
    bins, weights = bins.detach(), weights.detach()
    rays, k = weights.shape
    w = weights.clamp_min(0.0) + eps
    cdf = torch.cumsum(w / w.sum(-1, keepdim=True), -1)
    cdf = torch.cat([torch.zeros_like(cdf[:, :1]), cdf], -1)  # (N, K+1), 0 .. 1
    cdf[:, -1] = 1.0  # exactly: a draw near 1 must not fall past the last edge by rounding
    base = torch.arange(n, dtype=bins.dtype, device=bins.device)
    if perturb:
        jitter = torch.rand(rays, n, dtype=bins.dtype, device=bins.device, generator=generator)
    else:
        jitter = torch.full((rays, n), 0.5, dtype=bins.dtype, device=bins.device)
    u = ((base + jitter) / n).contiguous()
    hi = torch.searchsorted(cdf, u, right=True).clamp(1, k)  # the bin [hi - 1, hi] holding u
    lo = hi - 1
    c0, c1 = cdf.gather(1, lo), cdf.gather(1, hi)
    b0, b1 = bins.gather(1, lo), bins.gather(1, hi)
    frac = ((u - c0) / (c1 - c0).clamp_min(1e-12)).clamp(0.0, 1.0)
    return b0 + frac * (b1 - b0)


def hierarchical_samples(
    t_coarse: torch.Tensor,
    sdf_coarse: torch.Tensor,
    s: torch.Tensor | float,
    n_importance: int,
    perturb: bool = True,
    generator: Optional[torch.Generator] = None,
) -> torch.Tensor:
    """Coarse-to-fine samples ``(N, S + n_importance)``, sorted, for rays without measured depth.

    ``t_coarse: (N, S)`` sorted coarse samples (stratified over each ray's range) and
    ``sdf_coarse: (N, S)`` the SDF there (a no-grad pass); ``s`` the NeuS sharpness. The NeuS
    weights of the coarse intervals ``[t_i, t_{i+1}]`` are the pdf that ``n_importance`` more samples
    are drawn from (``sample_pdf``), so they gather where the coarse pass sees the first surface;
    the union is returned (the coarse samples keep the rest of the ray, and its free space, seen).
    Everything is detached: the samples are positions to render at.
    """
    if t_coarse.ndim != 2 or t_coarse.shape != sdf_coarse.shape or t_coarse.shape[1] < 2:
        raise ValueError(f"hierarchical_samples expects t_coarse and sdf_coarse of one shape (N, S>=2), got "
                         f"{tuple(t_coarse.shape)} and {tuple(sdf_coarse.shape)}")
    t_coarse = t_coarse.detach()
    if n_importance < 1:
        return t_coarse
    s = s.detach() if isinstance(s, torch.Tensor) else s
    w = render_weights(sdf_coarse.detach(), s)  # (N, S-1)
    fine = sample_pdf(t_coarse, w, n_importance, perturb, generator)
    return torch.sort(torch.cat([t_coarse, fine], -1), -1).values
