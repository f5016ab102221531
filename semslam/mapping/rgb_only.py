"""Mapping without depth (``mapping.use_depth: false``): the paper's RGB-only extension.

A training batch carries no depth at all (``Mapper.sample_batch`` leaves the key out, and a mapper
in this mode keeps none of its keyframes' depth maps), so nothing here can read one. Each ray is
sampled over its whole range inside the field's box, coarse to fine: a stratified no-grad SDF pass,
then importance samples from that pass's NeuS weights (``hierarchical_samples``), rendered together.
The losses are the depth mode's colour L1 and semantic colour terms, and an eikonal term on points
drawn from the rays' samples: without depth nothing else says the field is a distance.
"""

from __future__ import annotations

import math
from typing import Dict, Optional

import torch
import torch.nn.functional as F

from semslam.field.field import SemanticSDFField
from semslam.mapping.config import MappingConfig
from semslam.render.neus import midpoints, render_rays, render_weights
from semslam.render.sampling import depth_guided_samples, hierarchical_samples, ray_box_exit, stratified


def ray_range(field: SemanticSDFField, origins: torch.Tensor, dirs: torch.Tensor, near: float):
    """``(t0, t1): (N,)`` the part of each ray ``origins, dirs: (N, 3)`` (local frame) inside the
    field's box, starting at least ``near`` m in front of the camera (a ray that misses the box
    gets a 1 mm range at its entry: its samples see the box's edge, nothing else)."""
    t0, t1 = ray_box_exit(origins.detach(), dirs.detach(), field.bounds_min, field.bounds_max)
    t0 = t0.clamp_min(near)
    return t0, torch.maximum(t1, t0 + 1e-3)


def render_band(band: float, s: float) -> float:
    """Half-width (m) of the band rendered around a surface at NeuS sharpness ``s``: at least ``band``
    and ``4 / s``, which holds about 96 % of a surface's weight (the logistic density of ``s x``).
    Without depth the learnt sharpness stays low for long (tens per metre: weights centimetres to
    decimetres wide), and a band narrower than them renders a surface as half transparent."""
    return max(float(band), 4.0 / max(float(s), 1e-6))


def samples_without_depth(
    field: SemanticSDFField,
    origins: torch.Tensor,
    dirs: torch.Tensor,
    s: torch.Tensor | float,
    cfg: MappingConfig,
    generator: Optional[torch.Generator] = None,
) -> torch.Tensor:
    """Sorted samples ``(N, cfg.n_coarse + cfg.n_importance)`` of rays ``origins, dirs: (N, 3)``:
    ``n_coarse`` stratified over each ray's range in the box, whose SDF (no gradient) at sharpness
    ``s`` gives the weights the ``n_importance`` others are drawn from."""
    t0, t1 = ray_range(field, origins, dirs, cfg.near)
    tc = stratified(t0, t1, cfg.n_coarse, True, generator)
    with torch.no_grad():
        pts = origins.detach()[:, None, :] + tc[..., None] * dirs.detach()[:, None, :]
        sdf = field.sdf(pts.reshape(-1, 3)).view(tc.shape)
    return hierarchical_samples(tc, sdf, s, cfg.n_importance, True, generator)


def eikonal_along_rays(
    field: SemanticSDFField,
    origins: torch.Tensor,
    dirs: torch.Tensor,
    t: torch.Tensor,
    n_points: int,
    eps: float,
    generator: Optional[torch.Generator] = None,
) -> torch.Tensor:
    """Mean ``(|grad f| - 1)^2`` (0-d) at ``n_points`` samples drawn uniformly from all of
    ``t: (N, S)`` on rays ``origins, dirs: (N, 3)``: free space and surfaces alike, since without
    depth nothing says where the surface is. The gradient is a central difference of about a
    finest grid cell (the hash lookup gives no gradient to positions)."""
    with torch.no_grad():
        n, n_s = t.shape
        flat = torch.randint(0, n * n_s, (min(n_points, n * n_s),), device=t.device, generator=generator)
        ray = flat // n_s
        pts = origins.detach()[ray] + t.detach().reshape(-1)[flat, None] * dirs.detach()[ray]
    g = field.sdf_gradient(pts, eps)
    return ((g.norm(dim=-1) - 1.0) ** 2).mean()


def camera_clearance_loss(
    field: SemanticSDFField,
    origins: torch.Tensor,
    clearance: float,
    n_points: int,
    generator: Optional[torch.Generator] = None,
) -> torch.Tensor:
    """Mean squared shortfall (0-d, in units of ``clearance``) of the SDF below ``clearance - r`` at
    ``n_points`` points a distance ``r < clearance`` from the camera centres among ``origins: (N, 3)``.

    A keyframe's camera is in free space, at least ``clearance`` m from any surface, and the SDF is
    1-Lipschitz. Without depth nothing else says which side of a surface the cameras are on: the
    colour loss alone can turn the whole box "inside" (negative), where NeuS renders any decrease of
    the SDF as opaque, and paint each view onto a fog in front of its own camera (no zero level
    anywhere). This pins the cameras outside."""
    with torch.no_grad():
        centres = torch.unique(origins.detach(), dim=0)
        pick = torch.randint(0, centres.shape[0], (n_points,), device=origins.device, generator=generator)
        v = torch.randn(n_points, 3, device=origins.device, generator=generator)
        r = clearance * torch.rand(n_points, 1, device=origins.device, generator=generator)
        pts = centres[pick] + r * v / v.norm(dim=-1, keepdim=True).clamp_min(1e-9)
        target = clearance - r[:, 0]
    return (torch.relu(target - field.sdf(pts)) / clearance).pow(2).mean()


def box_interior_sdf(points: torch.Tensor, bmin: torch.Tensor, bmax: torch.Tensor) -> torch.Tensor:
    """Distance ``(N,)`` of ``points: (N, 3)`` inside the box ``[bmin, bmax]`` to its nearest face
    (positive inside, negative outside): the SDF of a room whose walls are the box's faces."""
    return torch.minimum(points - bmin, bmax - points).amin(-1)


def fit_inside_out(
    field: SemanticSDFField, iters: int, points: int, lr: float, inset: float,
    generator: Optional[torch.Generator] = None,
) -> float:
    """Fit the field's SDF to ``box_interior_sdf`` of its own box less ``inset`` (``iters`` Adam steps of
    an L1 loss on ``points`` uniform points each); returns the last mean error (m).

    The geometric initialisation of a mapper without depth (NeuS and MonoSDF start from a sphere,
    inside out for rooms): the cameras start in free space and every ray has one surface, the box's
    face behind everything, that the colour loss then pulls to where the views agree. From a flat
    field (no surface anywhere) the first surfaces grow wherever one view's colour is cheapest to
    explain, mostly right in front of its camera. The surface starts ``inset`` m inside the faces: a
    ray must cross it (turn opaque) before it leaves the box, or the colour loss settles for a
    half-opaque film at the face (the SDF there tends to 0 but never changes sign, which rendering
    from a new view, by the first zero crossing, does not see)."""
    opt = torch.optim.Adam(field.parameters(), lr=lr, betas=(0.9, 0.99), eps=1e-15)
    lo, hi = field.bounds_min, field.bounds_max
    err = torch.zeros(())
    for _ in range(iters):
        p = lo + (hi - lo) * torch.rand(points, 3, device=lo.device, generator=generator)
        err = (field.sdf(p) - (box_interior_sdf(p, lo, hi) - inset)).abs().mean()
        opt.zero_grad(set_to_none=True)
        err.backward()
        opt.step()
    return float(err.detach())


def point_ray_losses(
    field: SemanticSDFField,
    s: torch.Tensor | float,
    origins: torch.Tensor,
    dirs: torch.Tensor,
    z: torch.Tensor,
    cfg: MappingConfig,
    generator: Optional[torch.Generator] = None,
) -> Dict[str, torch.Tensor]:
    """Unweighted terms (0-d) of the rays through sparse surface points: ``origins, dirs: (P, 3)``
    local frame, ``dirs`` scaled so that the point lies at ``t = z: (P,)`` (its camera z-depth).

    Each ray is sampled as a depth ray is (``depth_guided_samples`` with the point as its depth)
    and rendered: ``points``, the mean ``|SDF - (z - t)| / truncation`` of its samples within a
    truncation of the point (the SDF crosses 0 there, from positive in front to negative behind:
    a surface, not a field that only touches 0); ``point_depth``, the mean ``|depth - z| /
    truncation`` of the rendered depth (the ray turns opaque at the point, not on a film behind
    it); ``point_free``, the mean ``relu(-SDF) / truncation`` of its samples more than a
    truncation in front (the line of sight is free space). L1: a few points are off by
    centimetres (triangulation noise, a wrong match), and the surface follows the median. A ray
    whose point lies past the field's box counts for nothing here."""
    near, far = ray_box_exit(origins.detach(), dirs.detach(), field.bounds_min, field.bounds_max)
    near = near.clamp_min(cfg.near)
    far = torch.maximum(far, near + 1e-3)
    inside = (z < far) & (z > near)
    t = depth_guided_samples(torch.where(inside, z, torch.zeros_like(z)), near, far, cfg.n_uniform, cfg.n_band,
                             cfg.band, True, generator)
    # the SDF and weights alone: no colour head runs on these rays
    sdf = field.sdf((origins[:, None, :] + t[..., None] * dirs[:, None, :]).reshape(-1, 3)).view(t.shape)
    depth = (render_weights(sdf, s) * midpoints(t)).sum(-1)
    tr = cfg.truncation
    diff = z[:, None] - t
    band = inside[:, None] & (diff.abs() <= tr)
    free = inside[:, None] & (diff > tr)
    n_in = inside.sum().clamp_min(1)
    return {
        "points": ((sdf - diff).abs() * band).sum() / band.sum().clamp_min(1) / tr,
        "point_depth": ((depth - z).abs() * inside).sum() / n_in / tr,
        "point_free": (torch.relu(-sdf) * free).sum() / free.sum().clamp_min(1) / tr,
    }


def patch_pixels(
    n_patches: int, width: int, height: int, stride: int, device: torch.device,
    generator: Optional[torch.Generator] = None,
) -> torch.Tensor:
    """Flat pixel indices ``(n_patches * 9,)`` (row-major, ``v * width + u``) of random 3x3 patches
    of pixels ``stride`` apart, each patch's nine in row-major order."""
    s = min(int(stride), (width - 1) // 2, (height - 1) // 2)
    u = torch.randint(0, width - 2 * s, (n_patches,), device=device, generator=generator)
    v = torch.randint(0, height - 2 * s, (n_patches,), device=device, generator=generator)
    k = torch.arange(3, device=device) * s
    offsets = (k[:, None] * width + k[None, :]).reshape(-1)
    return ((v * width + u)[:, None] + offsets[None, :]).reshape(-1)


def depth_smoothness(
    depth: torch.Tensor, patch_index: torch.Tensor, robust_scale: float, labels: Optional[torch.Tensor] = None,
) -> torch.Tensor:
    """Mean (0-d) robust second-order smoothness of rendered ``depth: (N,)`` over 3x3 patches of
    rays ``patch_index: (P, 9)`` (into the N rays; each patch row-major).

    Each of a patch's three rows and three columns ``(a, b, c)`` costs ``x^2 / (x^2 + k^2)``
    (Geman-McClure, ``k = robust_scale``) of ``x = d_b (1/d_a - 2/d_b + 1/d_c)``, the second
    difference of the inverse depths relative to the middle one (``d_b`` without gradient). A
    plane's inverse depth is affine in the pixels, so any plane, a floor seen at a grazing angle
    too, costs 0; a patch of wall that settled at its own depth makes steps at its edges, which
    cost quadratically while small. With ``labels: (N, 3)`` (the rays' semantic colours, black
    for none) a row or column counts only where its three pixels carry one label: a chair before
    the floor is another label, and free to stand out of it (without labels a small object is held
    flat while it grows, and never forms). No colour weighting: on a wall of flat-coloured patches
    the steps to undo are exactly at colour edges."""
    inv = 1.0 / depth.clamp_min(1e-3)[patch_index].view(-1, 3, 3)
    lab = None
    if labels is not None:
        lab = labels[patch_index].view(-1, 3, 3, labels.shape[-1])
    k2 = float(robust_scale) ** 2
    total = depth.new_zeros(())
    for axis in (2, 1):  # along the rows, then the columns
        a, b, c = (inv.select(axis, j) for j in range(3))
        x2 = ((a - 2.0 * b + c) / b.detach()) ** 2
        cost = x2 / (x2 + k2)
        if lab is not None:
            la, lb, lc = (lab.select(axis, j) for j in range(3))
            same = (la == lb).all(-1) & (lb == lc).all(-1) & (lb.amax(-1) > 0)
            cost = cost * same
        total = total + cost.mean()
    return total / 2.0


def blurred_gray(rgb: torch.Tensor, height: int, width: int, sigma_px: float) -> torch.Tensor:
    """Grey levels ``(H*W,)`` float32 in [0, 1] of ``rgb: (H*W, 3)`` uint8 (row-major), blurred by a
    Gaussian of ``sigma_px`` (0: none). The blur widens the reach of the multi-view term's gradient
    from one pixel to a few: a surface a few pixels of parallax off still feels where it should be."""
    g = (rgb.float() @ torch.tensor([0.299, 0.587, 0.114], device=rgb.device)).view(1, 1, height, width) / 255.0
    if sigma_px > 0:
        r = max(1, int(math.ceil(3 * sigma_px)))
        x = torch.arange(-r, r + 1, dtype=torch.float32, device=rgb.device)
        k = torch.exp(-0.5 * (x / sigma_px) ** 2)
        k = k / k.sum()
        g = F.conv2d(F.pad(g, (r, r, 0, 0), mode="replicate"), k.view(1, 1, 1, -1))
        g = F.conv2d(F.pad(g, (0, 0, r, r), mode="replicate"), k.view(1, 1, -1, 1))
    return g.reshape(-1).contiguous()


def multiview_ncc(
    points: torch.Tensor,
    ref_gray: torch.Tensor,
    src: torch.Tensor,
    src_gray: torch.Tensor,
    T_cam_local: torch.Tensor,
    intrinsics: torch.Tensor,
    min_std: float,
) -> torch.Tensor:
    """Mean (0-d) multi-view photometric cost of 3x3 patches of surface points.

    ``points: (P, 9, 3)`` local frame, each patch's rendered surface points (``origin + depth *
    dir``, with gradient); ``ref_gray: (P, 9)`` their grey levels in the keyframe they were seen
    from; ``src: (P, S) int64`` for each patch the source views (rows of ``src_gray: (K, H*W)`` and
    ``T_cam_local: (K, 3, 4)``, camera-from-local), -1 for none; ``intrinsics: (6,)`` ``fx, fy, cx, cy,
    W, H``. Each patch is projected into its sources, their grey levels read bilinearly, and the
    cost of a source is ``(1 - NCC) / 2`` over the nine points (0 when the two views agree up to gain
    and offset). A patch costs its best source's (another view may see an occluder in front), and
    counts only where it has a source it projects into wholly and its own grey levels vary (std
    above ``min_std``: on a flat colour NCC says nothing)."""
    fx, fy, cx, cy, w, h = (intrinsics[i] for i in range(6))
    k = src.clamp_min(0)
    T = T_cam_local[k]  # (P, S, 3, 4)
    pc = torch.einsum("psij,pnj->psni", T[..., :3], points) + T[..., None, :, 3]  # (P, S, 9, 3)
    z = pc[..., 2]
    zc = z.clamp_min(1e-3)
    u = fx * pc[..., 0] / zc + cx
    v = fy * pc[..., 1] / zc + cy
    ok = (src >= 0) & ((z > 0.05) & (u >= 0) & (u <= w - 1) & (v >= 0) & (v <= h - 1)).all(-1)
    wi, hi = int(w), int(h)
    u = u.clamp(0, wi - 1 - 1e-4)
    v = v.clamp(0, hi - 1 - 1e-4)
    u0, v0 = u.detach().floor(), v.detach().floor()
    fu, fv = u - u0, v - v0
    base = (k * (hi * wi))[:, :, None] + v0.long() * wi + u0.long()
    flat = src_gray.reshape(-1)

    def at(off: int) -> torch.Tensor:
        return flat[(base + off).clamp(0, flat.numel() - 1)]

    g = ((1 - fu) * (1 - fv) * at(0) + fu * (1 - fv) * at(1)
         + (1 - fu) * fv * at(wi) + fu * fv * at(wi + 1))  # (P, S, 9)
    a = ref_gray - ref_gray.mean(-1, keepdim=True)
    b = g - g.mean(-1, keepdim=True)
    ncc = (a[:, None, :] * b).sum(-1) / torch.sqrt((a * a).sum(-1)[:, None] * (b * b).sum(-1) + 1e-8)
    cost = torch.where(ok, (1.0 - ncc) / 2.0, torch.full_like(ncc, 2.0))
    best = cost.min(-1).values
    use = ok.any(-1) & (ref_gray.std(-1) > min_std)
    return (best * use).sum() / use.sum().clamp_min(1)


def semantic_error(pred: torch.Tensor, target: torch.Tensor, cfg: MappingConfig, robust: bool) -> torch.Tensor:
    """Per-ray semantic colour error ``(N,)`` of ``pred, target: (N, 3)``: squared distance, or its
    Geman-McClure form with ``cfg.semantic_loss == "robust"`` and ``robust`` (the depth mode's term)."""
    err = ((pred - target) ** 2).sum(-1)
    if cfg.semantic_loss == "robust" and robust:
        c2 = cfg.semantic_robust_scale**2
        err = err / (err + c2)
    return err


def compute_losses_without_depth(
    field: SemanticSDFField,
    s: torch.Tensor,
    batch: Dict[str, torch.Tensor],
    cfg: MappingConfig,
    robust_semantics: bool = True,
    generator: Optional[torch.Generator] = None,
    smooth: bool = True,
) -> Dict[str, torch.Tensor]:
    """Weighted loss terms (0-d tensors) of a depth-free ``batch`` and their sum ``total``.

    ``batch``: ``origins, dirs (N, 3)``, ``t (N, S)``, ``rgb, sem (N, 3)`` in [0, 1], ``sem_mask
    (N,)``; a ``depth`` key is refused (this mode must not see one). Terms: ``color`` (L1 over all
    rays), ``semantic`` (non-black pixels; L2 or robust as in the depth mode), ``eikonal``
    (``eikonal_along_rays`` on ``cfg.eikonal_points`` of the batch's samples),
    ``camera_clearance`` (``camera_clearance_loss`` around the batch's camera centres) and, where
    the batch has sparse surface ``points, point_origins (P, 3)``, ``points`` and ``point_free``
    (``point_losses``), and, where the batch has ``patch_index (P, 9)``, ``depth_smooth``
    (``depth_smoothness`` of the rendered depth on those patches, unless ``smooth`` is False: before
    ``cfg.smooth_after``) and, with ``mv_src (P, S)`` too, ``multiview`` (``multiview_ncc`` of the
    patches' rendered surface points against the batch's ``mv_src_gray``, ``mv_T_cam_local``,
    ``mv_intrinsics``; grey levels ``mv_ref_gray (P, 9)``)."""
    if "depth" in batch:
        raise ValueError("a batch without depth must not carry 'depth' (mapping.use_depth is false)")
    has_sem = bool(cfg.w_semantic > 0) and bool(batch["sem_mask"].any())
    r = render_rays(field, batch["origins"], batch["dirs"], batch["t"], s, semantics=has_sem,
                    weight_threshold=cfg.head_weight_threshold)
    terms: Dict[str, torch.Tensor] = {}
    if cfg.w_color > 0:
        terms["color"] = cfg.w_color * (r["rgb"] - batch["rgb"]).abs().mean()
    if has_sem:
        m = batch["sem_mask"]
        err = semantic_error(r["sem"], batch["sem"], cfg, robust_semantics)
        terms["semantic"] = cfg.w_semantic * (err * m).sum() / m.sum().clamp_min(1)
    if cfg.w_eikonal > 0:
        terms["eikonal"] = cfg.w_eikonal * eikonal_along_rays(
            field, batch["origins"], batch["dirs"], batch["t"], cfg.eikonal_points, max(field.finest_cell_m, 1e-3),
            generator)
    if "point_z" in batch:
        pt = point_ray_losses(field, s, batch["point_origins"], batch["point_dirs"], batch["point_z"], cfg, generator)
        for name, w in (("points", cfg.w_points), ("point_depth", cfg.w_points), ("point_free", cfg.w_point_free)):
            if w > 0:
                terms[name] = w * pt[name]
    if smooth and cfg.w_depth_smooth > 0 and "patch_index" in batch and batch["patch_index"].numel():
        # the labels gate it where they are in use (a run of colour alone has none to read)
        labels = batch["sem"] if cfg.smooth_within_labels and cfg.w_semantic > 0 else None
        terms["depth_smooth"] = cfg.w_depth_smooth * depth_smoothness(
            r["depth"], batch["patch_index"], cfg.smooth_robust_scale, labels)
    if cfg.w_multiview > 0 and "mv_src" in batch and batch["patch_index"].numel():
        pi = batch["patch_index"]
        pts = batch["origins"][pi] + r["depth"][pi][..., None] * batch["dirs"][pi]  # (P, 9, 3)
        terms["multiview"] = cfg.w_multiview * multiview_ncc(
            pts, batch["mv_ref_gray"], batch["mv_src"], batch["mv_src_gray"], batch["mv_T_cam_local"],
            batch["mv_intrinsics"], cfg.multiview_min_std)
    if cfg.w_camera_clearance > 0 and cfg.camera_clearance > 0:
        terms["camera_clearance"] = cfg.w_camera_clearance * camera_clearance_loss(
            field, batch["origins"], cfg.camera_clearance, cfg.eikonal_points // 8, generator)
    terms["total"] = sum(terms.values(), r["acc"].sum() * 0.0)
    return terms
