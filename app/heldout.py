"""Held-out evaluation of a run: frames that are not keyframes, rendered from the map's networks.

A held-out frame is rendered, at its tracked pose, by every subspace network of its map whose
cube its frustum touches; each network answers only for its own cube (a surface it renders outside
the cube grown by the keyframe margin is dropped: there it extrapolates from the few keyframes
that reached over the border), and the renders are composited per pixel by the nearest surface (the
smallest rendered depth among the networks that see a surface there). Its measured depth is
never used to render (only to score). Pure functions over arrays and callables.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Dict, List, Optional, Sequence

import numpy as np

#: a network that renders a view: ``(T_world_cam (4, 4), intrinsics) -> {"rgb", "depth", "acc", "semantic_rgb"?}``
RenderFn = Callable[..., Dict[str, np.ndarray]]

#: accumulated opacity above which a network is said to see a surface at a pixel
SURFACE_ACC = 0.5


def heldout_indices(num_frames: int, keyframe_ids: Sequence[int], tracked: Sequence[int], every: int,
                    max_frames: int) -> List[int]:
    """Every ``every``-th tracked non-keyframe frame, spread evenly down to at most ``max_frames``."""
    kf = set(int(k) for k in keyframe_ids)
    ok = set(int(t) for t in tracked)
    cand = [i for i in range(num_frames) if i not in kf and i in ok][::max(1, every)]
    if max_frames <= 0:
        return []
    if len(cand) > max_frames:
        pick = np.linspace(0, len(cand) - 1, max_frames).round().astype(int)
        cand = [cand[i] for i in sorted(set(pick.tolist()))]
    return cand


def _as_unit_rgb(img: np.ndarray) -> np.ndarray:
    img = np.asarray(img)
    if img.dtype == np.uint8:
        return img.astype(np.float32) / 255.0
    return np.clip(img.astype(np.float32), 0.0, 1.0)


def composite_nearest(renders: Sequence[Dict[str, np.ndarray]]) -> Dict[str, np.ndarray]:
    """Per pixel, the render whose surface is nearest.

    Each render: ``rgb (H, W, 3)`` (uint8 or float [0, 1]), ``depth (H, W)`` metres, ``acc (H, W)`` in
    [0, 1], optional ``semantic_rgb (H, W, 3)``. A pixel takes the render with the smallest depth among
    those with ``acc >= SURFACE_ACC``; where none sees a surface, the one with the largest ``acc``.
    Returns float rgb/semantic_rgb in [0, 1], depth and acc float32, and ``source (H, W)`` int: the
    index of the render chosen.
    """
    if not renders:
        raise ValueError("composite_nearest needs at least one render")
    depth = np.stack([np.asarray(r["depth"], np.float32) for r in renders])  # (R, H, W)
    acc = np.stack([np.asarray(r.get("acc", np.ones_like(r["depth"])), np.float32) for r in renders])
    sees = acc >= SURFACE_ACC
    key = np.where(sees, depth, np.inf)
    nearest = np.argmin(key, axis=0)
    fallback = np.argmax(acc, axis=0)
    source = np.where(sees.any(axis=0), nearest, fallback)
    h, w = source.shape
    ii, jj = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    out = {
        "depth": depth[source, ii, jj],
        "acc": acc[source, ii, jj],
        "rgb": np.stack([_as_unit_rgb(r["rgb"]) for r in renders])[source, ii, jj],
        "source": source.astype(np.int32),
    }
    if all("semantic_rgb" in r and r["semantic_rgb"] is not None for r in renders):
        out["semantic_rgb"] = np.stack([_as_unit_rgb(r["semantic_rgb"]) for r in renders])[source, ii, jj]
    return out


def clip_to_cube(render: Dict[str, np.ndarray], T_world_cam: np.ndarray, intrinsics, lo: np.ndarray,
                 hi: np.ndarray) -> Dict[str, np.ndarray]:
    """``render`` with ``acc`` set to 0 where its surface point (the rendered z-depth back-projected
    from ``T_world_cam``) lies outside the box ``[lo, hi]`` (world metres, ``(3,)`` each)."""
    from semslam.geometry import transform_points
    from semslam.geometry.camera import backproject_depth

    depth = np.asarray(render["depth"], np.float32)
    pts = transform_points(np.asarray(T_world_cam, np.float64), backproject_depth(depth, intrinsics).reshape(-1, 3))
    inside = np.all((pts >= np.asarray(lo)) & (pts <= np.asarray(hi)), axis=1).reshape(depth.shape)
    out = dict(render)
    out["acc"] = np.where(inside & (depth > 0), np.asarray(render["acc"], np.float32), 0.0).astype(np.float32)
    return out


def _resize(img: np.ndarray, width: int, height: int, nearest: bool) -> np.ndarray:
    import cv2

    if img.shape[1] == width and img.shape[0] == height:
        return img
    interp = cv2.INTER_NEAREST if nearest else cv2.INTER_AREA
    return cv2.resize(img, (width, height), interpolation=interp)


@dataclass
class HeldoutFrame:
    """A held-out frame: the dataset's images and the pose it was tracked at (in map ``map_id``)."""

    index: int
    map_id: int
    T_world_cam: np.ndarray
    rgb: np.ndarray  # (H, W, 3) uint8
    depth: np.ndarray  # (H, W) float32 m
    semantic: Optional[np.ndarray] = None  # (H, W) int32 labels


def evaluate_heldout(frames: Sequence[HeldoutFrame], renderers: Callable[[HeldoutFrame], List[RenderFn]],
                     intrinsics, scale: float, palette=None) -> Dict[str, object]:
    """The ``heldout`` block of metrics.json (the keys of the mapper's offline tool).

    ``renderers(frame)`` gives the render functions of the networks the frame's frustum touches;
    images are scored at ``scale`` times the camera resolution (the reference resized to match).
    """
    from semslam.eval.image import depth_l1_cm, lpips, psnr, ssim
    from semslam.eval.semantic import SemanticAccumulator

    intr = intrinsics.scaled(scale) if scale != 1.0 else intrinsics
    d_l1, psnrs, ssims, lpipss = [], [], [], []
    sem = SemanticAccumulator(palette.num_classes if palette is not None else None)
    used = 0
    for fr in frames:
        fns = renderers(fr)
        if not fns:
            continue
        comp = composite_nearest([fn(fr.T_world_cam, intr) for fn in fns])
        rgb_gt = _resize(fr.rgb, intr.width, intr.height, nearest=False)
        depth_gt = _resize(fr.depth, intr.width, intr.height, nearest=True)
        d = depth_l1_cm(comp["depth"], depth_gt)
        if np.isfinite(d):
            d_l1.append(d)
        psnrs.append(psnr(comp["rgb"], rgb_gt))
        ssims.append(ssim(comp["rgb"], rgb_gt))
        lp = lpips(comp["rgb"], rgb_gt)
        if lp is not None:
            lpipss.append(lp)
        if palette is not None and fr.semantic is not None and "semantic_rgb" in comp:
            gt_lab = _resize(fr.semantic.astype(np.int32), intr.width, intr.height, nearest=True)
            sem.add(palette.decode(comp["semantic_rgb"]), gt_lab)
        used += 1
    mean = lambda v: round(float(np.mean(v)), 4) if v else None  # noqa: E731
    block: Dict[str, object] = {
        "frames": used,
        "resolution": [intr.width, intr.height],
        "depth_l1_cm": mean(d_l1),
        "psnr_db": mean(psnrs),
        "ssim": mean(ssims),
        "lpips": mean(lpipss),
    }
    if sem.frames:
        block["semantic"] = {k: round(float(v), 3) for k, v in sem.result().to_dict().items()}
    return block
