"""Mapping section of the config (the YAML ``mapping:`` section).

The dataclass defaults are the ``cpu`` profile: small enough for tests and the demo on a laptop
CPU. A profile is a named overlay of the size-dependent fields (grid, MLP widths, rays and samples
per step) that differ from those defaults (``paper``: 16 levels x 2^19 entries x 2 features, the
paper's network). ``profile: auto`` means ``paper`` on CUDA and ``cpu`` otherwise.
``resolved(device)`` returns a copy with the profile concrete and its overlay applied, and, with
``use_depth: false``, the ``RGB_ONLY`` overlay too.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Dict, Literal

#: Named overlays: what each profile changes from the dataclass defaults (the ``cpu`` profile).
PROFILES: Dict[str, Dict[str, object]] = {
    "cpu": {},
    "paper": {
        "hash_log2_table_size": 19,
        # 1024 cells over the longest side of the bounds: about 6 mm cells in a 6 m room, and
        # 5.7 M table rows, i.e. about 23 MB in fp16 (the paper's 25 MB budget).
        "hash_finest_resolution": 1024,
        "sdf_hidden": 64,
        "color_hidden": 64,
        "semantic_hidden": 64,
        "rays_per_step": 4096,
        "n_uniform": 32,
        "n_band": 32,
        "n_coarse": 64,
        "n_importance": 64,
    },
}

#: What ``use_depth: false`` (mapping from colour and semantics alone) changes from the dataclass
#: defaults: the terms that need depth are off; the eikonal term, on samples along whole rays, is
#: what keeps the SDF a distance (NeuS uses 0.1); the NeuS sharpness starts lower (NeuS starts at
#: about 20), so the early, blurry weights reach surfaces a few centimetres from the samples.
RGB_ONLY: Dict[str, object] = {
    "w_depth": 0.0,
    "w_sdf": 0.0,
    "w_free_space": 0.0,
    "w_eikonal": 0.1,
    "sharpness": 20.0,
    "edge_ray_fraction": 0.0,  # depth edges: there is no depth
    "mined_samples": 0,  # mined against the measured depth: there is none
    # the settings this mode was tuned and measured with (2026-12-24): ReLU MLPs and no final decay
    # of the rate; the leaky units and the decay were measured with depth only
    "mlp_negative_slope": 0.0,
    "lr_final": 1.0,
}

#: the loss terms that read depth: with ``use_depth: false`` they must be 0
DEPTH_TERMS = ("w_depth", "w_sdf", "w_free_space")


@dataclass
class MappingConfig:
    """Neural field mapper settings. ``profile`` picks the size preset (``auto``: paper on CUDA, cpu on CPU).

    Losses (every weight here; 0 disables a term): L1 colour, L2 depth (valid depth only), L2 (or,
    with ``semantic_loss: robust``, Geman-McClure) semantic colour (non-black pixels only),
    Co-SLAM/ESLAM-style SDF supervision on samples of rays with valid depth (``w_sdf``: SDF = depth - t
    within ``truncation`` of the surface; ``w_free_space``: SDF = ``truncation`` in front of it, both
    in units of the truncation), and a finite-difference eikonal term (``w_eikonal``) on samples near
    the surface. Without depth (``use_depth: false``): colour, semantic colour and the eikonal term on
    samples along the whole rays (``semslam.mapping.rgb_only``), and, where keyframes carry sparse
    surface points, depth-ray terms on the rays through them (``w_points``, ``w_point_free``), a smoothness of
    the rendered depth on 3x3 patches of rays (``w_depth_smooth``) and the same patches' photometric
    consistency with nearby keyframes (``w_multiview``).

    Keyframe choice per iteration: with probability ``recent_fraction`` one of the ``recent_window``
    newest keyframes (uniformly), otherwise any keyframe (uniformly). So keyframe k of n has weight
    ``(1 - f) / n + f * [k among the newest w] / min(w, n)``. ``recent_fraction = 0`` is uniform.
    While a worker spends the iterations owed again on keyframes a loop closure moved, that share
    goes to those keyframes instead of the newest (``Mapper.focus_ids``).
    """

    profile: Literal["auto", "cpu", "paper"] = "auto"

    # --- network (the profile may change the hash grid's size and the MLP widths) ----------------
    hash_levels: int = 16
    hash_log2_table_size: int = 16
    hash_features_per_level: int = 2
    hash_base_resolution: int = 16
    hash_finest_resolution: int = 512
    geo_feature_dim: int = 15
    sdf_hidden: int = 32
    color_hidden: int = 32
    semantic_hidden: int = 32
    #: slope below 0 of the MLPs' hidden activations (0: ReLU). With ReLU, half of the SDF layer's
    #: units and a third of the colour head's were dead on the surface after 3000 iterations, and
    #: how many died was the seed's: offline on synthetic/room0 (29 keyframes at reference poses,
    #: 3000 iterations with the final decay, 10 held-out views at 160x120) seeds 0 and 2 gave PSNR
    #: 30.0 and 28.1 dB with ReLU, 31.0 and 31.2 with 0.05 (colour loss 0.028 against 0.032-0.036).
    mlp_negative_slope: float = 0.05

    # --- sampling (the profile may change rays and samples per step) ------------------------------
    rays_per_step: int = 1024
    n_uniform: int = 12
    n_band: int = 16
    #: half-width (m) of the band of samples around the measured depth
    band: float = 0.06
    #: rays start this far (m) in front of the camera
    near: float = 0.05
    #: keyframes whose pixels share one iteration's rays (the paper: 1)
    keyframes_per_step: int = 1
    recent_window: int = 5
    recent_fraction: float = 0.5
    #: fraction of each keyframe's rays drawn from its depth-edge pixels (valid pixels whose
    #: ``2 edge_radius_px + 1`` square spans more than ``edge_depth_jump`` m), the rest uniformly;
    #: real depth (7-Scenes, ScanNet) has most of its held-out depth error at silhouettes and thin
    #: gaps, a few percent of the pixels that uniform sampling rarely draws. 0: uniform only.
    #: Measured offline on synthetic/room0 (a Quick-start run's 73 keyframes at its ORB-SLAM3 poses,
    #: 5,000 iterations, its 10 held-out frames at 160x120): 0.2 against 0 gives depth L1 0.57 against
    #: 0.68 cm, PSNR 31.5 against 30.4 dB, mIoU 94.6 against 92.3 %, for 1.02x the time per iteration.
    #: Silhouettes are where a map's depth is worst, and uniform rays seldom land on them.
    edge_ray_fraction: float = 0.2
    edge_depth_jump: float = 0.1
    edge_radius_px: int = 3
    #: fraction of each keyframe's rays drawn from the pixels of its rare labels (semantic colours
    #: covering less than ``rare_label_share`` of the keyframe, unknown excluded); a lamp or a ball
    #: holds a few hundred of 300 k pixels, and uniform rays leave its colour blended with the wall's.
    #: Measured offline on synthetic/room0 (4,000 iterations, 54 held-out frames): 0.2 against 0 gives
    #: mIoU 92.6 against 90.0 % (ball 90.8 against 65.7), PSNR 29.5 against 30.3 dB, depth L1 0.64 / 0.62 cm
    rare_label_ray_fraction: float = 0.2
    rare_label_share: float = 0.05
    #: the least share of each keyframe's uniform rays that carry depth: a keyframe whose valid depth
    #: covers less of it (depth made sparse, ``dataset.depth_sparsity``) draws that many of its uniform
    #: rays from its valid pixels, the rest from all, so that sparse depth still gives each step's
    #: geometry about the rays dense depth gives, and the holes keep their colour rays. A keyframe
    #: with more valid depth is drawn as before. 0: off.
    depth_ray_share: float = 0.7
    #: extra samples per ray around the worst free-space violation that a no-grad SDF march of
    #: ``mining_march`` points over ``[near, depth - truncation]`` finds (the point of smallest SDF,
    #: when it is below ``truncation / 2``). Depth-guided samples are sparse in front of the surface,
    #: so a spurious surface there (a thin gap filled in, a silhouette grown) is seldom sampled and
    #: never corrected, though rendering from a new view finds it. 0: off.
    #: Offline on a Quick-start run's keyframes and poses (5,000 iterations, its 10 held-out
    #: frames): 8 on the edge rays gave depth L1 0.42 against 0.55 cm, PSNR 32.4 against 30.5 dB,
    #: for 1.08x the time (1.11x per iteration in a bench; 2.04x with ``mined_rays: all``).
    mined_samples: int = 8
    mining_march: int = 32
    #: which rays get the mined samples: ``all`` (each ray gets ``mined_samples`` more) or ``edges``
    #: (only the depth-edge rays, where grown silhouettes are, and there they take the place of as
    #: many uniform samples, keeping two: the march runs on a fifth of the rays and no ray costs
    #: more to train; ``edges_mined`` is how many)
    mined_rays: Literal["all", "edges"] = "edges"

    # --- rendering ------------------------------------------------------------------------------
    #: NeuS sharpness s: learnable (init ``sharpness``) or scheduled geometrically to ``sharpness_final``
    sharpness_mode: Literal["learnable", "scheduled"] = "learnable"
    sharpness: float = 100.0
    sharpness_final: float = 1000.0
    sharpness_iters: int = 5000
    #: colour heads skip samples whose interval weights are all below this (0: never skip)
    head_weight_threshold: float = 1e-4
    render_coarse_samples: int = 64
    render_fine_samples: int = 16
    render_band: float = 0.04
    #: full SDF march only every n-th pixel; the others search near their neighbours' surfaces (1: off)
    render_guide_stride: int = 4
    #: rays per rendering chunk (memory: about n_fine * levels * 100 bytes per ray)
    render_chunk: int = 2048

    # --- losses ---------------------------------------------------------------------------------
    w_color: float = 1.0
    w_depth: float = 1.0
    w_semantic: float = 1.0
    #: ``l2`` (the paper) fits the mean semantic colour seen across views, so a label that a 2D
    #: segmenter gets wrong in a few views blends into a colour of no class. ``robust`` is the
    #: Geman-McClure loss ``r^2 / (r^2 + c^2)`` of the colour residual r (c =
    #: ``semantic_robust_scale``): quadratic near the fit, flat for a colour of another class, so the
    #: majority of views outvotes the rest (use it for ``inconsistent`` or ``folder:`` labels). It
    #: starts as L2 for ``semantic_robust_after`` iterations: from an untrained head every label is
    #: an outlier and the robust loss alone stalls on the most common colour. (Plain L1 is no
    #: choice: with sigmoid outputs it pushes every channel into saturation and stalls.)
    semantic_loss: Literal["l2", "robust"] = "l2"
    semantic_robust_scale: float = 0.25
    semantic_robust_after: int = 500
    #: a pixel with no depth reading (0: beyond the sensor's range, glass, a black surface):
    #: ``ignore`` gives its ray no loss at all; ``color`` fits its colour and label anyway. Fitted,
    #: that colour needs a surface somewhere along the ray and nothing says where, so the network
    #: grows floaters in front of every view through a door to beyond the range.
    invalid_depth: Literal["ignore", "color"] = "ignore"
    w_sdf: float = 10.0
    w_free_space: float = 1.0
    w_eikonal: float = 0.0
    truncation: float = 0.06

    # --- mapping without depth (use_depth: false) ----------------------------------------------
    #: False: train from colour (and semantic colour) alone, never reading the keyframes' depth;
    #: rays are sampled coarse to fine over the whole ray inside the bounds and ``RGB_ONLY`` applies
    use_depth: bool = True
    #: without depth: stratified SDF-only samples per ray over its range inside the bounds (no gradient)
    n_coarse: int = 32
    #: without depth: samples per ray drawn from the coarse pass's NeuS weights, rendered with the coarse ones
    n_importance: int = 32
    #: without depth: the field's first state. ``box``: ``init_iters`` steps fit its SDF to the inside of its
    #: box less ``init_inset`` (``rgb_only.fit_inside_out``: cameras in free space, one surface per ray);
    #: ``flat``: free space everywhere
    rgb_only_init: Literal["box", "flat"] = "box"
    init_iters: int = 300
    #: the initial surface lies this far (m) inside the box's faces (see ``rgb_only.fit_inside_out``)
    init_inset: float = 0.1
    #: without depth: keyframe cameras are taken to be at least this far (m) from any surface, and the SDF
    #: around them is held above it (``w_camera_clearance``; see ``rgb_only.camera_clearance_loss``)
    camera_clearance: float = 0.1
    w_camera_clearance: float = 1.0
    #: eikonal points per iteration: near the measured surfaces with depth, among the rays' samples without
    eikonal_points: int = 512
    #: without depth, where keyframes come with sparse surface points (a monocular tracker's map
    #: points, or ``semslam.geometry.triangulate`` offline): ``point_samples`` rays a step through
    #: them, each sampled and rendered as a depth ray with the point's depth
    #: (``rgb_only.point_ray_losses``): ``w_points`` weighs the SDF against ``z - t`` near the point
    #: and the rendered depth against ``z`` (a surface that crosses 0 there, opaque from there on),
    #: ``w_point_free`` the SDF below 0 in front of it (that line of sight is free space). Measured on
    #: synthetic/room0 (29 keyframes at reference poses, colour and semantics, 3000 iterations, 4
    #: held-out views at full resolution; ``tools/map_offline.py --mapping use_depth=false``,
    #: 2026-12-22): off, depth L1 14.3 cm, PSNR 25.4 dB, mIoU 73.9 %, mesh completion 0.12; 0.1 / 0.1,
    #: 8.1 cm, 26.9 dB, 92.5 %, 0.78; 1 / 1, 8.7 cm, 24.6 dB, 86.7 %, 0.79. With depth no points are
    #: kept (the depth says more) and neither term applies.
    w_points: float = 0.1
    w_point_free: float = 0.1
    point_samples: int = 1024
    #: without depth: this share of each keyframe's rays comes as 3x3 patches of pixels
    #: ``patch_stride_px`` apart, whose rendered depths ``w_depth_smooth`` holds together
    #: (``rgb_only.depth_smoothness``: a Geman-McClure cost, scale ``smooth_robust_scale``, of the
    #: relative second differences of the inverse depths, 0 on any plane). A flat-coloured patch of
    #: wall says little of its own depth to the colour loss, and settles at its own; the term ties it
    #: to its neighbours, while a step much larger than the scale (an object before a wall) stays free.
    #: With ``smooth_within_labels`` and the semantic loss on (``w_semantic`` > 0), only pixels of one
    #: label are held together (an object of another label is free to stand out of its background);
    #: the term starts at iteration ``smooth_after`` (a surface held smooth from the start cannot grow
    #: an object out of a wall).
    patch_ray_fraction: float = 0.5
    patch_stride_px: int = 6
    w_depth_smooth: float = 0.0
    smooth_robust_scale: float = 0.02
    smooth_within_labels: bool = True
    smooth_after: int = 0
    #: without depth: the same patches' rendered surface points are projected into the
    #: ``multiview_sources`` keyframes nearest to theirs (optical axes within
    #: ``multiview_max_angle_deg``), and ``w_multiview`` weighs the best source's ``(1 - NCC) / 2`` of
    #: the grey levels (``rgb_only.multiview_ncc``; images blurred by ``multiview_blur_px``, patches
    #: whose own grey std is below ``multiview_min_std`` skipped), from iteration ``multiview_after``:
    #: the known poses' parallax says where a textured surface is, which the colour loss of one
    #: view at a time leaves to the network to find. Measured on synthetic/room0 (29 keyframes at
    #: reference poses, 1500 iterations, 4 held-out views at 640x480, colour and semantics, 1024
    #: point rays; 2026-12-24): off, depth L1 9.73 cm, PSNR 25.1 dB, mesh completion 0.72; 0.5,
    #: 4.82 cm, 25.1 dB, 0.87; 2.0, 4.92 cm, 25.0 dB, 0.90. The patches' defaults serve this term;
    #: with depth there are none.
    w_multiview: float = 0.5
    multiview_sources: int = 2
    multiview_max_angle_deg: float = 45.0
    multiview_blur_px: float = 1.0
    multiview_min_std: float = 0.01
    multiview_after: int = 0
    #: what feeds the mapper in ``semslam-app``: the tracker's ``keyframes``, or ``all`` tracked frames
    #: (the paper's RGB-only setting: without depth a view constrains little, so every one counts),
    #: each buying ``runtime.iterations_per_keyframe``, less every ``runtime.heldout_every``-th kept
    #: out for the held-out evaluation
    frames: Literal["keyframes", "all"] = "keyframes"

    # --- optimiser ------------------------------------------------------------------------------
    lr: float = 1e-2
    #: Adam rate of a per-keyframe pose correction (rotation vector and translation in the camera
    #: frame) trained with the map; the first keyframe stays fixed (it holds the gauge). 0 (the
    #: paper, which keeps ORB-SLAM3's poses): keyframe poses are not changed by the mapper.
    pose_lr: float = 0.0
    #: iterations before the pose corrections start to train (an unfitted field would drag them off)
    pose_after: int = 500
    lr_warmup_iters: int = 200
    #: after warm-up the rate decays exponentially: x ``lr_decay_factor`` every ``lr_decay_iters``
    lr_decay_iters: int = 10000
    lr_decay_factor: float = 0.1
    lr_min: float = 1e-4
    #: the rate a final refinement ends at (``Mapper.anneal``: the app's share of
    #: ``runtime.final_iterations``, the second half of ``tools/map_offline.py --max-iterations``),
    #: reached by a geometric decay over its iterations; ``lr`` or more: no such decay
    lr_final: float = 5e-4

    def __post_init__(self) -> None:
        for name in ("rays_per_step", "n_uniform", "n_band", "hash_levels", "hash_log2_table_size",
                     "hash_features_per_level", "hash_base_resolution", "hash_finest_resolution",
                     "sdf_hidden", "color_hidden", "semantic_hidden"):
            v = getattr(self, name)
            if v < 1:
                raise ValueError(f"mapping.{name} must be >= 1, got {v}")
        if self.semantic_loss not in ("l2", "robust"):
            raise ValueError(f"mapping.semantic_loss must be l2 or robust, got {self.semantic_loss!r}")
        if self.keyframes_per_step < 1:
            raise ValueError(f"mapping.keyframes_per_step must be >= 1, got {self.keyframes_per_step}")
        if not 0.0 <= self.recent_fraction <= 1.0:
            raise ValueError(f"mapping.recent_fraction must be in [0, 1], got {self.recent_fraction}")
        if not 0.0 <= self.rare_label_ray_fraction < 1.0 or not 0.0 < self.rare_label_share <= 1.0:
            raise ValueError("mapping.rare_label_ray_fraction must be in [0, 1) and rare_label_share in (0, 1]")
        if self.edge_ray_fraction + self.rare_label_ray_fraction >= 1.0:
            raise ValueError("mapping.edge_ray_fraction + rare_label_ray_fraction must be < 1")
        if not 0.0 <= self.depth_ray_share <= 1.0:
            raise ValueError(f"mapping.depth_ray_share must be in [0, 1], got {self.depth_ray_share}")
        if not 0.0 <= self.edge_ray_fraction < 1.0:
            raise ValueError(f"mapping.edge_ray_fraction must be in [0, 1), got {self.edge_ray_fraction}")
        if self.edge_depth_jump <= 0 or self.edge_radius_px < 1:
            raise ValueError("mapping.edge_depth_jump must be > 0 and edge_radius_px >= 1")
        if self.mined_samples < 0 or self.mining_march < 2:
            raise ValueError("mapping.mined_samples must be >= 0 and mining_march >= 2")
        if self.mined_rays not in ("all", "edges"):
            raise ValueError(f"mapping.mined_rays must be all or edges, got {self.mined_rays!r}")
        if self.recent_window < 1:
            raise ValueError(f"mapping.recent_window must be >= 1, got {self.recent_window}")
        for name in ("band", "near", "truncation", "semantic_robust_scale", "sharpness", "sharpness_final", "lr",
                     "lr_final", "render_band"):
            if getattr(self, name) <= 0:
                raise ValueError(f"mapping.{name} must be > 0, got {getattr(self, name)}")
        for name in ("w_color", "w_depth", "w_semantic", "w_sdf", "w_free_space", "w_eikonal", "lr_min", "pose_lr",
                     "camera_clearance", "w_camera_clearance", "init_inset", "w_points", "w_point_free",
                     "w_depth_smooth", "w_multiview", "multiview_blur_px", "multiview_min_std"):
            if getattr(self, name) < 0:
                raise ValueError(f"mapping.{name} must be >= 0, got {getattr(self, name)}")
        if not 0.0 <= self.mlp_negative_slope < 1.0:
            raise ValueError(f"mapping.mlp_negative_slope must be in [0, 1), got {self.mlp_negative_slope}")
        if not 0.0 < self.lr_decay_factor <= 1.0:
            raise ValueError(f"mapping.lr_decay_factor must be in (0, 1], got {self.lr_decay_factor}")
        if self.pose_after < 0:
            raise ValueError(f"mapping.pose_after must be >= 0, got {self.pose_after}")
        if self.semantic_robust_after < 0:
            raise ValueError(f"mapping.semantic_robust_after must be >= 0, got {self.semantic_robust_after}")
        if self.lr_warmup_iters < 0 or self.lr_decay_iters < 1 or self.sharpness_iters < 1:
            raise ValueError("mapping.lr_warmup_iters must be >= 0 and lr_decay_iters, sharpness_iters >= 1")
        if self.n_coarse < 2 or self.n_importance < 0 or self.eikonal_points < 1 or self.init_iters < 0:
            raise ValueError("mapping.n_coarse must be >= 2, n_importance, init_iters >= 0 and eikonal_points >= 1")
        if (not 0.0 <= self.patch_ray_fraction <= 1.0 or self.patch_stride_px < 1 or self.smooth_robust_scale <= 0
                or self.smooth_after < 0):
            raise ValueError("mapping.patch_ray_fraction must be in [0, 1], patch_stride_px >= 1, "
                             "smooth_robust_scale > 0 and smooth_after >= 0")
        if self.multiview_sources < 1 or not 0 < self.multiview_max_angle_deg <= 180 or self.multiview_after < 0:
            raise ValueError("mapping.multiview_sources must be >= 1, multiview_max_angle_deg in (0, 180] "
                             "and multiview_after >= 0")
        if self.point_samples < 0:
            raise ValueError(f"mapping.point_samples must be >= 0, got {self.point_samples}")
        if self.frames not in ("keyframes", "all"):
            raise ValueError(f"mapping.frames must be keyframes or all, got {self.frames!r}")
        if self.render_coarse_samples < 2 or self.render_fine_samples < 2 or self.render_chunk < 1:
            raise ValueError("mapping.render_coarse_samples and render_fine_samples must be >= 2, render_chunk >= 1")

    @property
    def edges_mined(self) -> int:
        """Mined samples per edge ray with ``mined_rays: edges``: ``mined_samples``, less where fewer
        than two uniform samples would be left (``n_uniform`` 6 gives 4)."""
        return max(0, min(self.mined_samples, self.n_uniform - 2))

    def resolved(self, device: str) -> "MappingConfig":
        """Copy with ``profile`` concrete (``auto``: paper on a CUDA device, else cpu) and its overlay
        applied to the fields still at their dataclass default (a value set to another one wins);
        with ``use_depth: false`` the ``RGB_ONLY`` overlay the same way, after which a depth term
        still on (set explicitly) is a ``ValueError``."""
        profile = self.profile
        if profile == "auto":
            profile = "paper" if str(device).startswith("cuda") else "cpu"
        defaults = MappingConfig()
        overlay = dict(PROFILES[profile])
        if not self.use_depth:
            overlay.update(RGB_ONLY)
        changes = {k: v for k, v in overlay.items() if getattr(self, k) == getattr(defaults, k)}
        out = dataclasses.replace(self, profile=profile, **changes)
        on = [k for k in DEPTH_TERMS if getattr(out, k) > 0]
        if not out.use_depth and on:
            raise ValueError(f"mapping.{on[0]} needs depth: it must be 0 with use_depth false")
        if not out.use_depth and (out.edge_ray_fraction > 0 or out.mined_samples > 0):
            # set explicitly: the overlay turns the defaults off
            raise ValueError("mapping.edge_ray_fraction and mined_samples read depth: "
                             "they must be 0 with use_depth false")
        return out
