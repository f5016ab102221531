"""Keyframe optimisation of the semantic SDF field.

``Mapper`` holds keyframes (RGB, depth, semantic colour, pose), and ``step(n)`` runs n iterations:
pick keyframe(s) by a recency-weighted random choice, sample rays, render them with NeuS, minimise
the configured losses with Adam. The caller owns the time budget. Everything inside works in a
local frame ``t_S = t_G - centre`` (so a subspace network reuses this class unchanged); poses go in
and results come out in world coordinates.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Dict, List, Optional, Sequence, Set, Tuple

import cv2
import numpy as np
import torch

from semslam.errors import SemslamError
from semslam.field.field import FieldSpec, SemanticSDFField
from semslam.field.hashgrid import HashGridSpec
from semslam.geometry import Intrinsics, check_rigid
from semslam.geometry.shapes import check_shape
from semslam.mapping.config import MappingConfig
from semslam.mapping.rgb_only import (
    blurred_gray,
    compute_losses_without_depth,
    fit_inside_out,
    patch_pixels,
    render_band,
    samples_without_depth,
)
from semslam.render.image import RenderSettings, render_image
from semslam.render.neus import render_rays
from semslam.render.rays import image_directions, rays_from_pose
from semslam.render.sampling import depth_guided_samples, ray_box_exit, stratified


class MapperError(SemslamError):
    """Bad input to the mapper (image shapes, dtypes, poses, devices, unknown keyframes)."""


def resolve_device(device: str) -> torch.device:
    """``auto | cpu | cuda[:i]`` -> a torch device; ``cuda`` without a GPU is a ``MapperError``."""
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device == "cpu":
        return torch.device("cpu")
    if str(device).startswith("cuda"):
        if not torch.cuda.is_available():
            raise MapperError(f"device '{device}' requested but torch sees no CUDA GPU")
        return torch.device(device)
    raise MapperError(f"unknown device '{device}' (use auto, cpu or cuda)")


def field_spec_from_config(cfg: MappingConfig) -> FieldSpec:
    """The field sizes of a resolved mapping config."""
    return FieldSpec(
        grid=HashGridSpec(
            levels=cfg.hash_levels,
            log2_table_size=cfg.hash_log2_table_size,
            features_per_level=cfg.hash_features_per_level,
            base_resolution=cfg.hash_base_resolution,
            finest_resolution=cfg.hash_finest_resolution,
        ),
        geo_feature_dim=cfg.geo_feature_dim,
        sdf_hidden=cfg.sdf_hidden,
        color_hidden=cfg.color_hidden,
        semantic_hidden=cfg.semantic_hidden,
        init_sdf=cfg.truncation,
        negative_slope=cfg.mlp_negative_slope,
    )


@dataclass
class StepStats:
    """What ``Mapper.step`` did: iterations run, the last iteration's losses, wall time."""

    iterations: int
    total_iterations: int
    loss: float
    terms: Dict[str, float]
    seconds: float
    rays: int
    samples: int
    lr: float
    sharpness: float


@dataclass
class _Keyframe:
    rgb: torch.Tensor  # (H*W, 3) uint8
    depth: Optional[torch.Tensor]  # (H*W,) float32, None with cfg.use_depth false (never kept then)
    sem: Optional[torch.Tensor]  # (H*W, 3) uint8 or None
    T_world_cam: np.ndarray  # (4, 4) float64
    T_local_cam: torch.Tensor  # (4, 4) float32 on device
    edges: Optional[torch.Tensor] = None  # (K,) int64 flat indices of depth-edge pixels, or None
    rare: Optional[torch.Tensor] = None  # (R,) int64 flat indices of rare-label pixels, or None
    #: sparse depth (``cfg.depth_ray_share``): ``(V,) int64`` flat indices of the valid-depth pixels
    #: and the share of the uniform rays drawn from them; None when the depth is dense enough
    valid: Optional[Tuple[torch.Tensor, float]] = None
    #: learnable pose correction (6,) float32 [rotation vector, translation] in the camera frame and
    #: its optimiser (``cfg.pose_lr > 0``, every keyframe but the first), or None
    xi: Optional[torch.Tensor] = None
    pose_opt: Optional[torch.optim.Optimizer] = None
    #: sparse surface points it saw ``(M, 3) float32`` in its camera frame (mapping without depth), or None
    points: Optional[torch.Tensor] = None
    #: blurred grey levels ``(H*W,) float32`` for the multi-view term (``Mapper._gray``), made when first used
    gray: Optional[torch.Tensor] = None


def even_split(total: int, parts: int) -> List[int]:
    """``total`` shared among ``parts`` as evenly as integers allow, the first ones one larger."""
    return [total // parts + (1 if i < total % parts else 0) for i in range(parts)]


def pose_correction(xi: torch.Tensor) -> torch.Tensor:
    """``(4, 4)`` rigid transform of ``xi: (6,)`` = [rotation vector, translation] (Rodrigues;
    differentiable at 0)."""
    check_shape("pose_correction", "xi", xi, (6,))
    w, tau = xi[:3], xi[3:]
    theta2 = (w * w).sum()
    theta = (theta2 + 1e-12).sqrt()
    zero = torch.zeros((), dtype=xi.dtype, device=xi.device)
    K = torch.stack([
        torch.stack([zero, -w[2], w[1]]), torch.stack([w[2], zero, -w[0]]), torch.stack([-w[1], w[0], zero]),
    ])
    # series for small angles: (1 - cos t) / t^2 loses every digit in float32 near 0
    b = torch.where(theta2 < 1e-6, 0.5 - theta2 / 24.0, (1.0 - torch.cos(theta)) / (theta2 + 1e-12))
    R = torch.eye(3, dtype=xi.dtype, device=xi.device) + (torch.sin(theta) / theta) * K + b * (K @ K)
    top = torch.cat([R, tau[:, None]], 1)
    bottom = torch.tensor([[0.0, 0.0, 0.0, 1.0]], dtype=xi.dtype, device=xi.device)
    return torch.cat([top, bottom], 0)


def depth_edge_pixels(depth: np.ndarray, jump: float, radius: int) -> np.ndarray:
    """Flat indices ``(K,) int64`` of the valid pixels of ``depth: (H, W)`` (metres, 0 invalid) whose
    ``(2 radius + 1)^2`` neighbourhood of valid depths spans more than ``jump`` metres: silhouettes
    and thin gaps, where a field fitted to uniformly drawn pixels stays blurred longest."""
    d = np.asarray(depth, dtype=np.float32)
    check_shape("depth_edge_pixels", "depth", d, ("H", "W"))
    valid = d > 0
    kernel = np.ones((2 * radius + 1, 2 * radius + 1), np.uint8)
    hi = cv2.dilate(np.where(valid, d, 0.0).astype(np.float32), kernel)
    lo = -cv2.dilate(np.where(valid, -d, -1e6).astype(np.float32), kernel)
    return np.flatnonzero(valid & (hi - lo > jump)).astype(np.int64)


def rare_label_pixels(semantic_rgb: np.ndarray, max_share: float) -> np.ndarray:
    """``(R,)`` int64 flat indices of the pixels of ``semantic_rgb: (H, W, 3) uint8`` whose colour
    (label) covers less than ``max_share`` of the image; black (unknown) is never rare."""
    flat = np.asarray(semantic_rgb).reshape(-1, 3).astype(np.int32)
    key = (flat[:, 0] << 16) | (flat[:, 1] << 8) | flat[:, 2]
    values, inverse, counts = np.unique(key, return_inverse=True, return_counts=True)
    rare = (counts < max_share * key.shape[0]) & (values != 0)
    return np.nonzero(rare[inverse.reshape(-1)])[0].astype(np.int64)


def lr_at(cfg: MappingConfig, it: int, anneal: Optional[Tuple[int, int]] = None) -> float:
    """Learning rate at iteration ``it``: linear warm-up, then exponential decay (floored at lr_min).

    ``anneal = (start, n)``: the last ``n`` iterations from ``start`` on (the final refinement)
    decay geometrically from the schedule's rate at ``start`` to ``cfg.lr_final``, which holds after
    them; a schedule already below ``lr_final`` there goes on as it was.
    """
    if it < cfg.lr_warmup_iters:
        return cfg.lr * (it + 1) / cfg.lr_warmup_iters
    decay = cfg.lr_decay_factor ** ((it - cfg.lr_warmup_iters) / cfg.lr_decay_iters)
    lr = max(cfg.lr * decay, cfg.lr_min)
    if anneal is None or it < anneal[0]:
        return lr
    start, n = anneal
    lr_start = lr_at(cfg, start)
    if lr_start <= cfg.lr_final:
        return lr
    done = min(1.0, (it - start) / max(1, n))
    return lr_start * (cfg.lr_final / lr_start) ** done


def keyframe_weights(n: int, recent_window: int, recent_fraction: float,
                     focus: Optional[np.ndarray] = None) -> np.ndarray:
    """Selection probabilities ``(n,)`` of keyframes in insertion order (last = newest):
    ``recent_fraction`` of them on the ``recent_window`` newest, or, given ``focus: (F,) int``
    (indices, F >= 1), on those instead; the rest uniform."""
    w = np.full(n, (1.0 - recent_fraction) / n)
    if focus is not None and len(focus):
        w[np.asarray(focus, dtype=np.int64)] += recent_fraction / len(focus)
    else:
        k = min(recent_window, n)
        w[n - k :] += recent_fraction / k
    return w / w.sum()


class Mapper:
    """Neural implicit semantic map of one (map, subspace).

    ``cfg`` is resolved against the device (profile ``auto`` -> paper on CUDA, cpu otherwise);
    ``intrinsics`` are the keyframes' camera; ``bounds_min, bounds_max`` (3,) the world box the
    field covers; ``centre`` (3,) the local-frame origin in world coordinates.
    """

    def __init__(
        self,
        cfg: MappingConfig,
        intrinsics: Intrinsics,
        bounds_min: Sequence[float],
        bounds_max: Sequence[float],
        centre: Sequence[float] = (0.0, 0.0, 0.0),
        device: str = "cpu",
        seed: int = 0,
    ) -> None:
        self.device = resolve_device(device)
        self.cfg = cfg.resolved(self.device.type)
        self.intrinsics = intrinsics
        self.centre = np.asarray(centre, dtype=np.float64).reshape(3)
        self.bounds_min = np.asarray(bounds_min, dtype=np.float64).reshape(3)
        self.bounds_max = np.asarray(bounds_max, dtype=np.float64).reshape(3)
        if not np.all(np.isfinite(self.bounds_min)) or not np.all(self.bounds_max > self.bounds_min):
            raise MapperError(
                f"mapper bounds must be finite with max > min, got {self.bounds_min} .. {self.bounds_max}")
        self.seed = seed
        torch.manual_seed(seed)
        self.spec = field_spec_from_config(self.cfg)
        self.field = SemanticSDFField(
            self.spec, self.bounds_min - self.centre, self.bounds_max - self.centre).to(self.device)
        self.log_sharpness = torch.nn.Parameter(torch.tensor(math.log(self.cfg.sharpness), device=self.device))
        params = [{"params": list(self.field.parameters())}]
        if self.cfg.sharpness_mode == "learnable":
            params.append({"params": [self.log_sharpness]})
        self.optimizer = self._make_adam(params)
        self._rng = np.random.default_rng(seed)
        self._gen = torch.Generator(device=self.device)
        self._gen.manual_seed(seed)
        self._keyframes: Dict[int, _Keyframe] = {}
        self._dirs_cam = image_directions(intrinsics, self.device)  # (H*W, 3)
        self._picked: List[_Keyframe] = []  # the last batch's keyframes (their pose corrections step)
        self._iterations = 0
        #: share of keyframe picks from the ``cfg.recent_window`` newest (``cfg.recent_fraction``);
        #: a caller sets 0 once no keyframe will come (the final refinement: newest means nothing then)
        self.recent_fraction = self.cfg.recent_fraction
        #: keyframe ids that share of picks goes to instead of the newest, while set (a worker
        #: learning again the keyframes a loop closure moved: the owed iterations are theirs)
        self.focus_ids: Optional[Set[int]] = None
        #: ``(start, n)`` of the final refinement's decay of the rate (``anneal``), or None
        self._anneal: Optional[Tuple[int, int]] = None
        #: a mapper without depth fits its geometric initialisation at its first step
        self._init_pending = not self.cfg.use_depth and self.cfg.rgb_only_init == "box" and self.cfg.init_iters > 0

    def _make_adam(self, params) -> torch.optim.Optimizer:
        # eps as small as Instant-NGP's: hash entries see rare, tiny gradients.
        kwargs = dict(lr=self.cfg.lr, betas=(0.9, 0.99), eps=1e-15)
        try:
            return torch.optim.Adam(params, fused=True, **kwargs)
        except (RuntimeError, TypeError):
            return torch.optim.Adam(params, foreach=True, **kwargs)

    # --- keyframes ------------------------------------------------------------------------------
    @property
    def keyframe_ids(self) -> List[int]:
        """Ids in insertion order (oldest first)."""
        return list(self._keyframes)

    @property
    def iterations(self) -> int:
        return self._iterations

    def set_iterations(self, n: int) -> None:
        """Set the iteration counter (drives the lr and sharpness schedules), e.g. after loading."""
        if n < 0:
            raise ValueError(f"iterations must be >= 0, got {n}")
        self._iterations = int(n)
        self._init_pending = False  # the weights come from elsewhere (a checkpoint): keep them

    def anneal(self, iterations: int) -> None:
        """The next ``iterations`` are the last (a final refinement): over them the learning rate
        decays geometrically to ``cfg.lr_final`` (``lr_at``), and stays there after them.

        Measured offline on synthetic/room0 (29 keyframes, 2000 iterations, the last 1000 annealed to
        5e-4, 4 held-out views at 160x120): PSNR 28.0 against 27.4 dB and depth L1 0.60 against 0.77
        cm (seed 0), 26.5 against 26.0 dB and 0.57 against 0.75 cm (seed 2): Adam at the full rate
        leaves the map as noisy as its last steps.
        """
        if iterations < 0:
            raise ValueError(f"anneal(iterations) needs iterations >= 0, got {iterations}")
        self._anneal = (self._iterations, int(iterations)) if iterations > 0 else None

    @property
    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.field.parameters()) + 1

    def _local_pose(self, T_world_cam: np.ndarray) -> torch.Tensor:
        T = T_world_cam.copy()
        T[:3, 3] -= self.centre
        return torch.as_tensor(T, dtype=torch.float32, device=self.device)

    def add_keyframe(
        self,
        kf_id: int,
        rgb: np.ndarray,
        depth: Optional[np.ndarray],
        T_world_cam: np.ndarray,
        semantic_rgb: Optional[np.ndarray] = None,
        points_cam: Optional[np.ndarray] = None,
    ) -> None:
        """Add keyframe ``kf_id``: ``rgb (H, W, 3) uint8``, ``depth (H, W) float32`` metres (0 invalid),
        ``T_world_cam (4, 4)``, ``semantic_rgb (H, W, 3) uint8`` (black = unknown) or None. With
        ``cfg.use_depth`` false ``depth`` is neither read nor kept (None is fine), and ``points_cam
        (M, 3)``, the sparse surface points the keyframe saw in its camera frame (a tracker's map
        points, or triangulated: ``semslam.geometry.triangulate``), if given, hold the SDF at 0
        there (``cfg.w_points``); with depth they are not kept (the depth says more)."""
        h, w = self.intrinsics.height, self.intrinsics.width
        if kf_id in self._keyframes:
            raise MapperError(f"keyframe {kf_id} is already in the map")
        rgb = np.asarray(rgb)
        if not self.cfg.use_depth:
            depth = np.zeros((h, w), np.float32)  # a stand-in for the checks below; dropped after them
        depth = np.asarray(depth)
        if rgb.shape != (h, w, 3) or rgb.dtype != np.uint8:
            raise MapperError(f"keyframe {kf_id}: rgb must be ({h}, {w}, 3) uint8, got {rgb.shape} {rgb.dtype}")
        if depth.shape != (h, w) or depth.dtype != np.float32:
            raise MapperError(f"keyframe {kf_id}: depth must be ({h}, {w}) float32, got {depth.shape} {depth.dtype}")
        if semantic_rgb is not None:
            semantic_rgb = np.asarray(semantic_rgb)
            if semantic_rgb.shape != (h, w, 3) or semantic_rgb.dtype != np.uint8:
                raise MapperError(
                    f"keyframe {kf_id}: semantic_rgb must be ({h}, {w}, 3) uint8, "
                    f"got {semantic_rgb.shape} {semantic_rgb.dtype}"
                )
        T = check_rigid(T_world_cam, f"keyframe {kf_id} pose")
        pts = None
        if points_cam is not None and not self.cfg.use_depth:
            pts = np.asarray(points_cam, np.float32)
            if pts.ndim != 2 or pts.shape[1] != 3:
                raise MapperError(f"keyframe {kf_id}: points_cam must be (M, 3), got {pts.shape}")
            pts = pts[np.isfinite(pts).all(1) & (pts[:, 2] > 0)]
        d = np.where(np.isfinite(depth) & (depth > 0), depth, 0.0).astype(np.float32)
        dev = self.device
        xi, pose_opt = self._new_pose_correction() if self.cfg.pose_lr > 0 and self._keyframes else (None, None)
        self._keyframes[kf_id] = _Keyframe(
            rgb=torch.from_numpy(np.ascontiguousarray(rgb).reshape(-1, 3)).to(dev),
            depth=torch.from_numpy(d.reshape(-1)).to(dev) if self.cfg.use_depth else None,
            sem=(None if semantic_rgb is None
                 else torch.from_numpy(np.ascontiguousarray(semantic_rgb).reshape(-1, 3)).to(dev)),
            T_world_cam=T.copy(),
            T_local_cam=self._local_pose(T),
            edges=self._edges(d),
            rare=self._rare(semantic_rgb),
            valid=self._valid(d),
            xi=xi,
            pose_opt=pose_opt,
            points=torch.from_numpy(pts).to(dev) if pts is not None and len(pts) else None,
        )

    def _new_pose_correction(self) -> Tuple[torch.Tensor, torch.optim.Optimizer]:
        """A zero pose correction ``(6,)`` and its Adam (``cfg.pose_lr``)."""
        xi = torch.zeros(6, device=self.device, requires_grad=True)
        return xi, torch.optim.Adam([xi], lr=self.cfg.pose_lr)

    def _edges(self, depth: np.ndarray) -> Optional[torch.Tensor]:
        if self.cfg.edge_ray_fraction <= 0:
            return None
        idx = depth_edge_pixels(depth, self.cfg.edge_depth_jump, self.cfg.edge_radius_px)
        return torch.from_numpy(idx).to(self.device) if len(idx) else None

    def _valid(self, depth: np.ndarray) -> Optional[Tuple[torch.Tensor, float]]:
        """``_Keyframe.valid`` of ``depth (H, W)``: with ``v`` the valid share, ``f`` of the uniform
        rays from the valid pixels makes ``f + (1 - f) v = depth_ray_share`` of them carry depth."""
        target = self.cfg.depth_ray_share
        if not self.cfg.use_depth or target <= 0:
            return None
        idx = np.flatnonzero(depth.reshape(-1) > 0)
        v = idx.size / depth.size
        if idx.size == 0 or v >= target:
            return None
        return torch.from_numpy(idx.astype(np.int64)).to(self.device), (target - v) / (1.0 - v)

    def _rare(self, semantic_rgb: Optional[np.ndarray]) -> Optional[torch.Tensor]:
        if self.cfg.rare_label_ray_fraction <= 0 or semantic_rgb is None:
            return None
        idx = rare_label_pixels(semantic_rgb, self.cfg.rare_label_share)
        return torch.from_numpy(idx).to(self.device) if len(idx) else None

    def update_pose(self, kf_id: int, T_world_cam: np.ndarray) -> None:
        """Replace the pose of keyframe ``kf_id`` (after bundle adjustment or a loop closure)."""
        kf = self._get(kf_id)
        T = check_rigid(T_world_cam, f"keyframe {kf_id} pose")
        kf.T_world_cam = T.copy()
        kf.T_local_cam = self._local_pose(T)
        if kf.xi is not None:  # the new pose supersedes the mapper's correction of the old one
            kf.xi, kf.pose_opt = self._new_pose_correction()

    def remove_keyframe(self, kf_id: int) -> None:
        """Drop keyframe ``kf_id`` from the training set."""
        self._get(kf_id)
        del self._keyframes[kf_id]

    def keyframe_pose(self, kf_id: int) -> np.ndarray:
        """``T_world_cam (4, 4)`` of keyframe ``kf_id`` (with the mapper's correction, ``cfg.pose_lr > 0``)."""
        kf = self._get(kf_id)
        if kf.xi is None:
            return kf.T_world_cam.copy()
        with torch.no_grad():
            C = pose_correction(kf.xi.detach().double()).cpu().numpy()
        return kf.T_world_cam @ C

    def _train_pose(self, kf: _Keyframe) -> torch.Tensor:
        """``T_local_cam (4, 4)`` of a keyframe as trained: with its correction once corrections train
        (before ``cfg.pose_after`` the points then need no gradient, which costs nothing)."""
        if kf.xi is None or self._iterations < self.cfg.pose_after:
            return kf.T_local_cam
        return kf.T_local_cam @ pose_correction(kf.xi)

    def _get(self, kf_id: int) -> _Keyframe:
        try:
            return self._keyframes[kf_id]
        except KeyError:
            raise MapperError(f"keyframe {kf_id} is not in the map") from None

    # --- optimisation ---------------------------------------------------------------------------
    def sharpness(self) -> torch.Tensor:
        """The NeuS sharpness s (a 0-d tensor) at the current iteration."""
        if self.cfg.sharpness_mode == "learnable":
            return self.log_sharpness.exp()
        f = min(self._iterations / self.cfg.sharpness_iters, 1.0)
        s = self.cfg.sharpness * (self.cfg.sharpness_final / self.cfg.sharpness) ** f
        return torch.tensor(s, device=self.device)

    def _pick_keyframes(self) -> List[_Keyframe]:
        ids = self.keyframe_ids
        focus = None
        if self.focus_ids:
            focus = np.array([i for i, k in enumerate(ids) if k in self.focus_ids], dtype=np.int64)
        p = keyframe_weights(len(ids), self.cfg.recent_window, self.recent_fraction, focus)
        k = self.cfg.keyframes_per_step
        picks = self._rng.choice(len(ids), size=k, p=p, replace=True)
        return [self._keyframes[ids[i]] for i in picks]

    def _sources(self, kf: _Keyframe) -> List[_Keyframe]:
        """Up to ``cfg.multiview_sources`` other keyframes nearest to ``kf`` (camera centres) among
        those whose optical axis lies within ``cfg.multiview_max_angle_deg`` of its own and whose
        centre is at least 1 cm away (some parallax): the views that see most of what it sees."""
        others = [o for o in self._keyframes.values() if o is not kf]
        if not others:
            return []
        T = np.stack([o.T_world_cam for o in others])
        dist = np.linalg.norm(T[:, :3, 3] - kf.T_world_cam[:3, 3], axis=1)
        cos = T[:, :3, 2] @ kf.T_world_cam[:3, 2]
        ok = (cos >= math.cos(math.radians(self.cfg.multiview_max_angle_deg))) & (dist >= 0.01)
        order = [i for i in np.argsort(dist, kind="stable") if ok[i]]
        return [others[i] for i in order[: self.cfg.multiview_sources]]

    def _gray(self, kf: _Keyframe) -> torch.Tensor:
        """``kf``'s blurred grey levels ``(H*W,)`` (``rgb_only.blurred_gray``), made once."""
        if kf.gray is None:
            kf.gray = blurred_gray(kf.rgb, self.intrinsics.height, self.intrinsics.width, self.cfg.multiview_blur_px)
        return kf.gray

    def _multiview_batch(
        self, kfs: List[_Keyframe], patches: List[Tuple[int, torch.Tensor]],
    ) -> Dict[str, torch.Tensor]:
        """The multi-view term's keys for ``patches``, ``(keyframe slot in kfs, pixel indices (P_k, 9))``:
        ``mv_ref_gray (P, 9)``, ``mv_src (P, S)`` rows of ``mv_src_gray (K, H*W)`` and ``mv_T_cam_local
        (K, 3, 4)`` (-1: none), ``mv_intrinsics (6,)``; empty when no patch has a source."""
        cfg, dev = self.cfg, self.device
        slot: Dict[int, int] = {}
        grays, poses, ref_l, src_l = [], [], [], []
        for i, pix in patches:
            kf = kfs[i]
            row = []
            for o in self._sources(kf):
                if id(o) not in slot:
                    slot[id(o)] = len(grays)
                    grays.append(self._gray(o))
                    poses.append(torch.linalg.inv(self._train_pose(o).detach())[:3])
                row.append(slot[id(o)])
            row += [-1] * (cfg.multiview_sources - len(row))
            ref_l.append(self._gray(kf)[pix])
            src_l.append(torch.tensor(row, dtype=torch.int64, device=dev).expand(pix.shape[0], -1))
        if not grays:
            return {}
        intr = self.intrinsics
        return {
            "mv_ref_gray": torch.cat(ref_l), "mv_src": torch.cat(src_l),
            "mv_src_gray": torch.stack(grays), "mv_T_cam_local": torch.stack(poses),
            "mv_intrinsics": torch.tensor([intr.fx, intr.fy, intr.cx, intr.cy, intr.width, intr.height],
                                          dtype=torch.float32, device=dev),
        }

    def sample_batch(self) -> Dict[str, torch.Tensor]:
        """One iteration's rays: ``origins, dirs (N, 3)`` local frame, ``rgb (N, 3)``, ``depth (N,)``,
        ``sem (N, 3)`` in [0, 1] and ``sem_mask (N,)`` (non-black semantic pixels), ``t (N, S)`` samples,
        ``exits (N,) bool`` (rays whose measured surface lies past the box). With ``cfg.use_depth``
        false there is no ``depth`` (nor ``exits``), ``t`` covers whole rays
        (``semslam.mapping.rgb_only.samples_without_depth``), and with ``cfg.w_depth_smooth`` a
        ``patch_index (P, 9)`` names the rays drawn as 3x3 patches, and with ``cfg.w_multiview`` the
        ``mv_*`` keys of ``_multiview_batch`` come with them."""
        cfg = self.cfg
        kfs = self._pick_keyframes()
        self._picked = kfs
        n_pix = self._dirs_cam.shape[0]
        per = even_split(cfg.rays_per_step, len(kfs))
        o_l, d_l, rgb_l, dep_l, sem_l, msk_l, edge_l, patch_l = [], [], [], [], [], [], [], []
        it = self._iterations
        multiview = not cfg.use_depth and cfg.w_multiview > 0 and it >= cfg.multiview_after
        patches = (not cfg.use_depth and cfg.patch_ray_fraction > 0
                   and (multiview or (cfg.w_depth_smooth > 0 and it >= cfg.smooth_after)))
        mv_pix: List[Tuple[int, torch.Tensor]] = []
        for i_kf, (kf, m) in enumerate(zip(kfs, per)):
            idx = torch.randint(0, n_pix, (m,), device=self.device, generator=self._gen)
            is_edge = torch.zeros(m, dtype=torch.bool, device=self.device)
            m_edge = m_rare = 0
            if kf.edges is not None:
                # the first part of the rays comes from the keyframe's depth-edge pixels
                m_edge = int(round(m * cfg.edge_ray_fraction))
                pick = torch.randint(0, kf.edges.shape[0], (m_edge,), device=self.device, generator=self._gen)
                idx[:m_edge] = kf.edges.index_select(0, pick)
                is_edge[:m_edge] = True
            edge_l.append(is_edge)
            if kf.rare is not None:
                # the next part from the pixels of its rare labels
                m_rare = int(round(m * cfg.rare_label_ray_fraction))
                pick = torch.randint(0, kf.rare.shape[0], (m_rare,), device=self.device, generator=self._gen)
                idx[m_edge:m_edge + m_rare] = kf.rare.index_select(0, pick)
            if kf.valid is not None:
                # sparse depth: the first part of the uniform rays from the valid-depth pixels
                valid, share = kf.valid
                lo = m_edge + m_rare
                n_valid = int(round((m - lo) * share))
                pick = torch.randint(0, valid.shape[0], (n_valid,), device=self.device, generator=self._gen)
                idx[lo:lo + n_valid] = valid.index_select(0, pick)
            if patches:
                # the last part as 3x3 patches, for the depth smoothness (``rgb_only.depth_smoothness``)
                # and the multi-view term (``rgb_only.multiview_ncc``)
                n_patch = int(m * cfg.patch_ray_fraction) // 9
                if n_patch:
                    start = sum(len(x) for x in rgb_l) + m - 9 * n_patch
                    pix = patch_pixels(n_patch, self.intrinsics.width, self.intrinsics.height,
                                       cfg.patch_stride_px, self.device, self._gen)
                    idx[m - 9 * n_patch:] = pix
                    patch_l.append(torch.arange(start, start + 9 * n_patch, device=self.device).view(-1, 9))
                    if multiview:
                        mv_pix.append((i_kf, pix.view(-1, 9)))
            o, d = rays_from_pose(self._dirs_cam.index_select(0, idx), self._train_pose(kf))
            o_l.append(o)
            d_l.append(d)
            rgb_l.append(kf.rgb.index_select(0, idx))
            if cfg.use_depth:
                dep_l.append(kf.depth.index_select(0, idx))
            if kf.sem is not None:
                s = kf.sem.index_select(0, idx)
                sem_l.append(s)
                msk_l.append(s.amax(-1) > 0)
            else:
                sem_l.append(torch.zeros(m, 3, dtype=torch.uint8, device=self.device))
                msk_l.append(torch.zeros(m, dtype=torch.bool, device=self.device))
        origins, dirs = torch.cat(o_l), torch.cat(d_l)
        if not cfg.use_depth:  # no depth key at all: nothing downstream can read one
            batch = {
                "origins": origins, "dirs": dirs, "rgb": torch.cat(rgb_l).float() / 255.0,
                "sem": torch.cat(sem_l).float() / 255.0, "sem_mask": torch.cat(msk_l),
                "t": samples_without_depth(self.field, origins, dirs, self.sharpness().detach(), cfg, self._gen),
            }
            if patch_l:
                batch["patch_index"] = torch.cat(patch_l)
                if mv_pix:  # drawn with every patch group while the term is on
                    batch.update(self._multiview_batch(kfs, mv_pix))
            batch.update(self._point_batch(kfs))
            return batch
        depth = torch.cat(dep_l)
        near, far = ray_box_exit(origins.detach(), dirs.detach(), self.field.bounds_min, self.field.bounds_max)
        near = near.clamp_min(cfg.near)
        far = torch.maximum(far, near + 1e-3)
        t = depth_guided_samples(depth, near, far, cfg.n_uniform, cfg.n_band, cfg.band, True, self._gen)
        if cfg.mined_samples > 0 and cfg.mined_rays == "all":
            t = torch.sort(torch.cat([t, self._mined_samples(origins, dirs, depth, near, far, cfg.mined_samples)],
                                     -1), -1).values
        elif cfg.edges_mined > 0:
            ie = torch.cat(edge_l).nonzero()[:, 0]
            if len(ie):
                # the edge rays trade uniform samples for mined ones: same sample count per ray
                te = depth_guided_samples(depth[ie], near[ie], far[ie], cfg.n_uniform - cfg.edges_mined, cfg.n_band,
                                          cfg.band, True, self._gen)
                mined = self._mined_samples(origins[ie], dirs[ie], depth[ie], near[ie], far[ie], cfg.edges_mined)
                t = t.index_copy(0, ie, torch.sort(torch.cat([te, mined], -1), -1).values)
        return {
            "origins": origins, "dirs": dirs, "t": t, "depth": depth,
            # a ray whose measured surface lies past the box leaves it through free space: it
            # teaches free space only (``compute_losses``), never a surface at the box's face
            "exits": (depth > far) & (depth > 0),
            "rgb": torch.cat(rgb_l).float() / 255.0,
            "sem": torch.cat(sem_l).float() / 255.0,
            "sem_mask": torch.cat(msk_l),
        }

    def _point_batch(self, kfs: List[_Keyframe]) -> Dict[str, torch.Tensor]:
        """The rays through ``cfg.point_samples`` of the sparse surface points of the keyframes
        ``kfs`` (uniformly, with replacement): ``point_origins, point_dirs (P, 3)`` local frame, the
        camera centre and a direction with camera z 1 (so the point lies at ``t = point_z``), and
        ``point_z (P,)`` its camera z-depth; empty (no keys) when none of them has points or
        ``cfg.w_points`` and ``cfg.w_point_free`` are 0."""
        cfg = self.cfg
        have = [kf for kf in kfs if kf.points is not None]
        if not have or cfg.point_samples < 1 or (cfg.w_points <= 0 and cfg.w_point_free <= 0):
            return {}
        o_l, d_l, z_l = [], [], []
        for kf, m in zip(have, even_split(cfg.point_samples, len(have))):
            pick = torch.randint(0, kf.points.shape[0], (m,), device=self.device, generator=self._gen)
            p = kf.points.index_select(0, pick)
            z = p[:, 2]
            o, d = rays_from_pose(p / z[:, None], self._train_pose(kf))
            o_l.append(o)
            d_l.append(d)
            z_l.append(z)
        return {"point_origins": torch.cat(o_l), "point_dirs": torch.cat(d_l), "point_z": torch.cat(z_l)}

    def _mined_samples(self, origins, dirs, depth, near, far, m: int) -> torch.Tensor:
        """``m`` samples ``(N, m)`` per ray around the smallest SDF of a no-grad march
        over the free space in front of the measured depth, where it is below ``truncation / 2``;
        elsewhere (no violation, invalid depth) stratified over the ray's sampled range."""
        cfg = self.cfg
        tr = cfg.truncation
        valid = depth > 0
        free_hi = torch.where(valid, depth - tr, near)
        can = valid & (free_hi > near + 1e-3)
        with torch.no_grad():
            tm = stratified(near, torch.maximum(free_hi, near + 1e-3), cfg.mining_march, True, self._gen)
            pts = origins[:, None, :] + tm[..., None] * dirs[:, None, :]
            sdf = self.field.sdf(pts.reshape(-1, 3)).reshape(tm.shape)
            smin, imin = sdf.min(-1)
            t_star = tm.gather(1, imin[:, None])[:, 0]
        bad = can & (smin < 0.5 * tr)
        # one march bin either side of the violation, kept in the free space
        half = (free_hi - near) / cfg.mining_march
        lo = torch.where(bad, torch.maximum(t_star - half, near), near)
        hi = torch.where(bad, torch.minimum(t_star + half, free_hi),
                         torch.where(valid, torch.minimum(depth + cfg.band, far), far))
        return stratified(lo, torch.maximum(hi, lo + 1e-3), m, True, self._gen)

    def losses(self, batch: Dict[str, torch.Tensor]) -> Dict[str, torch.Tensor]:
        """Loss terms (0-d tensors, already weighted) and their sum under ``total``."""
        robust = self._iterations >= self.cfg.semantic_robust_after  # after the L2 warm start
        if not self.cfg.use_depth:
            return compute_losses_without_depth(self.field, self.sharpness(), batch, self.cfg, robust, self._gen,
                                                smooth=self._iterations >= self.cfg.smooth_after)
        return compute_losses(self.field, self.sharpness(), batch, self.cfg, robust_semantics=robust)

    def step(self, n: int = 1) -> StepStats:
        """Run ``n`` optimisation iterations; needs at least one keyframe."""
        if n < 1:
            raise ValueError(f"step(n) needs n >= 1, got {n}")
        if not self._keyframes:
            raise MapperError("the mapper has no keyframes to train on")
        t0 = time.perf_counter()
        self.field.train()
        if self._init_pending:  # in the first step, so a caller's training time includes it
            c = self.cfg
            fit_inside_out(self.field, c.init_iters, 4 * c.rays_per_step, c.lr, c.init_inset, self._gen)
            self._init_pending = False
        terms: Dict[str, torch.Tensor] = {}
        lr = self.cfg.lr
        samples = 0
        for _ in range(n):
            lr = lr_at(self.cfg, self._iterations, self._anneal)
            for g in self.optimizer.param_groups:
                g["lr"] = lr
            batch = self.sample_batch()
            terms = self.losses(batch)
            pose_opts = list({id(kf): kf.pose_opt for kf in self._picked if kf.pose_opt is not None}.values())
            self.optimizer.zero_grad(set_to_none=True)
            for o in pose_opts:
                o.zero_grad(set_to_none=True)
            terms["total"].backward()
            self.optimizer.step()
            for o in pose_opts:  # no gradient (a no-op) before cfg.pose_after
                o.step()
            self._iterations += 1
            samples += batch["t"].numel()
        # One host sync per call, not per iteration.
        vals = {k: float(v.detach()) for k, v in terms.items()}
        return StepStats(
            iterations=n, total_iterations=self._iterations, loss=vals.pop("total"), terms=vals,
            seconds=time.perf_counter() - t0, rays=n * self.cfg.rays_per_step, samples=samples,
            lr=lr, sharpness=float(self.sharpness().detach()),
        )

    # --- queries --------------------------------------------------------------------------------
    def render_settings(self) -> RenderSettings:
        c = self.cfg
        band = c.render_band if c.use_depth else render_band(c.render_band, float(self.sharpness().detach()))
        return RenderSettings(
            n_coarse=c.render_coarse_samples, n_fine=c.render_fine_samples, band=band,
            near=c.near, chunk=c.render_chunk, guide_stride=c.render_guide_stride,
        )

    def render(
        self,
        T_world_cam: np.ndarray,
        intrinsics: Optional[Intrinsics] = None,
        *,
        semantics: bool = True,
        normals: bool = True,
        uint8: bool = True,
        pixels: Optional[np.ndarray] = None,
        t_range: Optional[Tuple[np.ndarray, np.ndarray]] = None,
        settings: Optional[RenderSettings] = None,
    ) -> Dict[str, np.ndarray]:
        """Render a view from ``T_world_cam (4, 4)`` with ``intrinsics`` (default: the keyframes').

        Returns numpy ``rgb (H, W, 3)`` (uint8, or float32 in [0, 1] with ``uint8=False``),
        ``depth (H, W) float32`` metres (0 where no surface), ``acc (H, W) float32``, and when asked
        ``semantic_rgb (H, W, 3)`` (like rgb) and ``normal (H, W, 3) float32`` world-frame unit vectors.
        Uses no measured depth (coarse SDF march, then a band around the first crossing).
        ``pixels: (H, W) bool`` renders only those pixels (the others are 0 everywhere, acc included).
        ``t_range: (t_lo, t_hi)``, ``(H, W)`` float each: the z-depth span of each pixel's ray to
        render (a moved pose keeps it: the field's frame is the world's, shifted). ``settings``:
        the sampling (default ``render_settings()``, the config's).
        """
        T = check_rigid(T_world_cam, "render pose")
        intr = intrinsics or self.intrinsics
        sel = None
        if pixels is not None:
            mask = np.asarray(pixels, dtype=bool)
            if mask.shape != (intr.height, intr.width):
                raise MapperError(f"render pixels must be a ({intr.height}, {intr.width}) mask, got {mask.shape}")
            sel = torch.from_numpy(np.flatnonzero(mask)).to(self.device)
        span = None
        if t_range is not None:
            span = tuple(torch.as_tensor(np.asarray(a, np.float32).reshape(-1), device=self.device) for a in t_range)
            if any(a.numel() != intr.height * intr.width for a in span):
                raise MapperError(f"render t_range must be two ({intr.height}, {intr.width}) arrays")
        self.field.eval()
        r = render_image(
            self.field, self.sharpness().detach(), intr, self._local_pose(T), settings or self.render_settings(),
            semantics=semantics, normals=normals, pixels=sel, t_range=span,
        )

        def img(x: torch.Tensor) -> np.ndarray:
            a = x.clamp(0, 1).cpu().numpy()
            return (a * 255.0 + 0.5).astype(np.uint8) if uint8 else a.astype(np.float32)

        out = {"rgb": img(r["rgb"]), "depth": r["depth"].cpu().numpy().astype(np.float32),
               "acc": r["acc"].cpu().numpy()}
        if semantics:
            out["semantic_rgb"] = img(r["sem"])
        if normals:
            out["normal"] = r["normal"].cpu().numpy().astype(np.float32)
        return out

    def _query(self, what: str, points_world, fn, chunk: int = 65536):
        is_np = isinstance(points_world, np.ndarray)
        p = torch.as_tensor(np.asarray(points_world) if is_np else points_world)
        check_shape(f"Mapper.{what}", "points_world", p, ("N", 3), error=MapperError)
        if not p.is_floating_point():
            raise MapperError(f"query points must be floating point, got {p.dtype}")
        src_device = p.device
        centre = torch.as_tensor(self.centre, dtype=torch.float64, device=src_device)
        p_local = (p.to(torch.float64) - centre).to(torch.float32).to(self.device)
        self.field.eval()
        outs = []
        with torch.no_grad():
            for a in range(0, p_local.shape[0], chunk):
                outs.append(fn(p_local[a : a + chunk]))
        out = torch.cat(outs) if outs else torch.zeros((0,), device=self.device)
        return out.cpu().numpy() if is_np else out.to(src_device)

    def sdf(self, points_world):
        """SDF ``(N,)`` metres at world ``points_world: (N, 3)`` (numpy in -> numpy out, torch -> torch)."""
        return self._query("sdf", points_world, self.field.sdf)

    def color(self, points_world):
        """RGB ``(N, 3)`` in [0, 1] at world ``points_world: (N, 3)``."""
        return self._query("color", points_world, lambda p: self.field.color(self.field.sdf_and_feature(p)[1]))

    def semantic_color(self, points_world):
        """Semantic colour ``(N, 3)`` in [0, 1] at world ``points_world: (N, 3)``."""
        return self._query(
            "semantic_color", points_world, lambda p: self.field.semantic(self.field.sdf_and_feature(p)[1]))


#: the arrays of a training batch (``Mapper.sample_batch``), as ``compute_losses`` checks them
_BATCH_SHAPES = tuple((key, f"batch['{key}']", shape) for key, shape in (
    ("origins", ("N", 3)), ("dirs", ("N", 3)), ("t", ("N", "S>=2")), ("depth", ("N",)), ("rgb", ("N", 3)),
    ("sem", ("N", 3)), ("sem_mask", ("N",)), ("exits", ("N",)),
))


def compute_losses(
    field: SemanticSDFField,
    s: torch.Tensor,
    batch: Dict[str, torch.Tensor],
    cfg: MappingConfig,
    robust_semantics: bool = True,
) -> Dict[str, torch.Tensor]:
    """Weighted loss terms of one batch (see ``MappingConfig``) and their sum ``total``.

    ``batch`` as ``Mapper.sample_batch`` makes it: ``origins, dirs (N, 3)``, ``t (N, S)``, ``depth (N,)``,
    ``sem_mask (N,) bool`` and, where the terms use them, ``rgb, sem (N, 3)`` and ``exits (N,) bool``.
    ``robust_semantics`` False keeps the semantic term L2 even when ``cfg.semantic_loss`` is
    ``robust`` (the mapper's warm start, before ``semantic_robust_after`` iterations)."""
    dims: Dict[str, int] = {}
    for key, name, shape in _BATCH_SHAPES:
        if key in batch:
            check_shape("compute_losses", name, batch[key], shape, dims)
    has_sem = bool(cfg.w_semantic > 0) and batch["sem_mask"].numel() > 0
    r = render_rays(
        field, batch["origins"], batch["dirs"], batch["t"], s,
        semantics=has_sem, weight_threshold=cfg.head_weight_threshold,
    )
    zero = r["depth"].sum() * 0.0
    terms: Dict[str, torch.Tensor] = {}
    depth = batch["depth"]
    # rays that leave the box before their measured surface (a subspace network's rays towards a
    # wall of the next cube) carry no colour, depth or label for this network: their pixel is
    # another cube's surface; fitted here, it would paint that wall onto this box's face
    hits = ~batch["exits"] if "exits" in batch else torch.ones_like(depth, dtype=torch.bool)
    valid = (depth > 0) & hits
    if cfg.invalid_depth == "ignore":
        hits = valid  # a pixel without depth carries no colour or label either (see MappingConfig)
    n_valid = valid.sum().clamp_min(1)
    if cfg.w_color > 0:
        terms["color"] = cfg.w_color * ((r["rgb"] - batch["rgb"]).abs().mean(-1) * hits).sum() / hits.sum().clamp_min(1)
    if cfg.w_depth > 0:
        terms["depth"] = cfg.w_depth * (((r["depth"] - depth) ** 2) * valid).sum() / n_valid
    if has_sem:
        m = batch["sem_mask"] & hits
        err = ((r["sem"] - batch["sem"]) ** 2).sum(-1)
        if cfg.semantic_loss == "robust" and robust_semantics:
            c2 = cfg.semantic_robust_scale**2
            err = err / (err + c2)
        terms["semantic"] = cfg.w_semantic * (err * m).sum() / m.sum().clamp_min(1)
    if cfg.w_sdf > 0 or cfg.w_free_space > 0:
        tr = cfg.truncation
        t = batch["t"]
        diff = depth[:, None] - t  # z-distance to the measured surface along the ray
        v = (depth > 0)[:, None]  # the exiting rays too: their samples are all free space
        near_s = v & (diff.abs() <= tr)
        free = v & (diff > tr)
        sdf = r["sdf"]
        if cfg.w_sdf > 0:
            terms["sdf"] = cfg.w_sdf * ((((sdf - diff) / tr) ** 2) * near_s).sum() / near_s.sum().clamp_min(1)
        if cfg.w_free_space > 0:
            terms["free_space"] = cfg.w_free_space * ((((sdf - tr) / tr) ** 2) * free).sum() / free.sum().clamp_min(1)
    if cfg.w_eikonal > 0:
        # Points within the truncation band of a few hundred measured surfaces: enough for a regulariser.
        with torch.no_grad():
            sel = valid.nonzero()[: cfg.eikonal_points, 0]
            jitter = (torch.rand(sel.shape[0], device=depth.device) * 2.0 - 1.0) * cfg.truncation
            pts = batch["origins"][sel] + (depth[sel] + jitter)[:, None] * batch["dirs"][sel]
        if pts.shape[0] > 0:
            g = field.sdf_gradient(pts, max(field.finest_cell_m, 1e-3))
            terms["eikonal"] = cfg.w_eikonal * ((g.norm(dim=-1) - 1.0) ** 2).mean()
    terms["total"] = sum(terms.values(), zero)
    return terms
