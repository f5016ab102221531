"""NeuS discrete volume rendering, as the paper renders its SDF.

For samples ``p_0 .. p_{S-1}`` along a ray, interval ``i`` (between ``p_i`` and ``p_{i+1}``) has
``alpha_i = max((Phi_s(f_i) - Phi_s(f_{i+1})) / Phi_s(f_i), 0)`` with ``Phi_s(x) = sigmoid(s x)``,
transmittance ``T_i = prod_{j<i} (1 - alpha_j)`` and weight ``w_i = T_i alpha_i``. Interval values
(depth, colour) are taken at the interval midpoint (mean of its two end samples), which removes
the half-spacing bias of using the front sample.
"""

from __future__ import annotations

from typing import Dict

import torch

from semslam.field.field import SemanticSDFField
from semslam.geometry.shapes import check_shape


def neus_alpha(sdf: torch.Tensor, s: torch.Tensor | float) -> torch.Tensor:
    """Interval opacities ``(N, S-1)`` from SDF samples ``sdf: (N, S)`` (S >= 2) and sharpness ``s``."""
    check_shape("neus_alpha", "sdf", sdf, ("N", "S>=2"))
    phi = torch.sigmoid(sdf * s)
    alpha = (phi[:, :-1] - phi[:, 1:]) / (phi[:, :-1] + 1e-6)
    return alpha.clamp(0.0, 1.0)


def transmittance(alpha: torch.Tensor) -> torch.Tensor:
    """Exclusive transmittance ``T_i = prod_{j<i} (1 - alpha_j)``, shape of ``alpha: (N, K)``."""
    check_shape("transmittance", "alpha", alpha, ("N", "K"))
    ones = torch.ones_like(alpha[:, :1])
    return torch.cumprod(torch.cat([ones, 1.0 - alpha[:, :-1] + 1e-7], dim=-1), dim=-1)


def render_weights(sdf: torch.Tensor, s: torch.Tensor | float) -> torch.Tensor:
    """Volume-rendering weights ``w_i = T_i alpha_i: (N, S-1)`` of ``sdf: (N, S)`` (S >= 2)."""
    alpha = neus_alpha(sdf, s)
    return transmittance(alpha) * alpha


def midpoints(values: torch.Tensor) -> torch.Tensor:
    """Interval values ``(N, S-1, ...)``: means of consecutive samples of ``values: (N, S, ...)``."""
    check_shape("midpoints", "values", values, ("N", "S", ...))
    return 0.5 * (values[:, :-1] + values[:, 1:])


def render_rays(
    field: SemanticSDFField,
    origins: torch.Tensor,
    dirs: torch.Tensor,
    t: torch.Tensor,
    s: torch.Tensor | float,
    *,
    semantics: bool = True,
    weight_threshold: float = 0.0,
) -> Dict[str, torch.Tensor]:
    """Render rays ``origins, dirs: (N, 3)`` at samples ``t: (N, S)`` (z-depth parameters, S >= 2).

    Returns ``rgb (N, 3)``, ``sem (N, 3)`` (if ``semantics``), ``depth (N,)`` (the weighted sum,
    not normalised), ``acc (N,)``, ``weights (N, S-1)``, ``sdf (N, S)`` and ``t``. Colour heads run
    only on samples next to an interval whose weight exceeds ``weight_threshold`` (their effect on
    the output, and on the gradient, is below that weight otherwise).
    """
    dims = check_shape("render_rays", "origins", origins, ("N", 3))
    check_shape("render_rays", "dirs", dirs, ("N", 3), dims)
    check_shape("render_rays", "t", t, ("N", "S>=2"), dims)
    n, n_s = t.shape
    pts = origins[:, None, :] + t[..., None] * dirs[:, None, :]
    sdf, geo = field.sdf_and_feature(pts.reshape(-1, 3))
    sdf = sdf.view(n, n_s)
    weights = render_weights(sdf, s)
    out: Dict[str, torch.Tensor] = {"sdf": sdf, "weights": weights, "t": t}
    out["depth"] = (weights * midpoints(t)).sum(-1)
    out["acc"] = weights.sum(-1)
    heads = [("rgb", field.color)] + ([("sem", field.semantic)] if semantics else [])
    if weight_threshold > 0:
        with torch.no_grad():
            w = weights.detach()
            keep = torch.zeros_like(sdf, dtype=torch.bool)
            big = w > weight_threshold
            keep[:, :-1] |= big
            keep[:, 1:] |= big
            sel = keep.reshape(-1).nonzero()[:, 0]
        geo_sel = geo.index_select(0, sel)
        for name, head in heads:
            vals = torch.zeros(n * n_s, 3, dtype=geo.dtype, device=geo.device)
            vals = vals.index_copy(0, sel, head(geo_sel))
            out[name] = (weights[..., None] * midpoints(vals.view(n, n_s, 3))).sum(1)
    else:
        for name, head in heads:
            vals = head(geo).view(n, n_s, 3)
            out[name] = (weights[..., None] * midpoints(vals)).sum(1)
    return out
