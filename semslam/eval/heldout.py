"""Held-out evaluation: frames that trained nothing, rendered from a map's networks and scored.

One function, ``evaluate_heldout``, gives the ``heldout`` figures of ``semslam-app``'s metrics.json
and of ``tools/map_offline.py``: a frame is rendered at its pose (never from its measured depth) by
the networks that answer for what it sees, the renders are composited per pixel by the nearest
surface, and the composite is scored against the frame's colour, depth and labels.

- depth L1 is pixel-weighted: the mean absolute error over every valid reference pixel of every
  evaluated frame (a frame with more valid depth counts more); with ``depth_align="scale"`` (a map
  learnt without depth, whose scale nothing fixed) after one least-squares scale of the rendered
  depth over all those pixels (``semslam.eval.image.fit_depth_scale``), reported as ``depth_scale``;
- PSNR, SSIM and LPIPS are means over frames;
- semantics: the rendered colours decode to labels by the nearest palette colour within
  ``max_distance``; one confusion matrix over all frames gives the scores. Reference ids beyond
  the palette count as unknown (0, not scored): no network can have learnt them.

A subspace network answers only for the surface it owns (``cube_renderer``): it renders only the
pixels whose rays cross its cube grown by the overlap margin, marching only the span of each ray
that its cube owns (``semslam.keyframes.cube.owner_of``, the rule the merged mesh is cut by), and a
surface it renders where another cube owns space is dropped (there it extrapolates from the few
keyframes that reached over the border). Every pixel is marched on its own
(``heldout_render_settings``): the figures are the map's, not a preview renderer's shortcuts.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import TYPE_CHECKING, Callable, Dict, Iterable, List, Literal, Optional, Sequence

import numpy as np

from semslam.eval.image import DepthError, depth_error_cm, fit_depth_scale, lpips, psnr, scaled_depth_l1_cm, ssim
from semslam.eval.semantic import SemanticAccumulator
from semslam.geometry import Intrinsics
from semslam.semantics.palette import DEFAULT_MAX_DISTANCE, Palette

if TYPE_CHECKING:
    from semslam.render.image import RenderSettings

#: a network that renders a view: ``(T_world_cam (4, 4), intrinsics) -> {"rgb", "depth", "acc",
#: "semantic_rgb"?}``, or None when it has nothing to say about that view
RenderFn = Callable[..., Optional[Dict[str, np.ndarray]]]

#: accumulated opacity above which a network is said to see a surface at a pixel
SURFACE_ACC = 0.5


def heldout_indices(num_frames: int, keyframe_ids: Sequence[int], tracked: Sequence[int], every: int,
                    max_frames: int) -> List[int]:
    """At most ``max_frames`` tracked non-keyframe frames, fixed by the frame count whatever the
    tracker made keyframes, so that runs of one sequence score the same views.

    The targets are every ``every``-th frame counted from ``every - 1`` (the frames that
    ``mapping.frames: all`` keeps from the mapper), thinned evenly to ``max_frames``. A target that
    is a keyframe or was lost gives way to the nearest free frame of that grid which is neither
    (none free: it is dropped). Returns sorted frame indices.
    """
    if max_frames <= 0:
        return []
    every = max(1, int(every))
    kf = set(int(k) for k in keyframe_ids)
    ok = set(int(t) for t in tracked)
    grid = list(range(every - 1, num_frames, every))
    targets = grid
    if len(grid) > max_frames:
        pick = np.linspace(0, len(grid) - 1, max_frames).round().astype(int)
        targets = [grid[i] for i in sorted(set(pick.tolist()))]
    eligible = [i for i in grid if i not in kf and i in ok]
    taken = {t for t in targets if t not in kf and t in ok}
    for t in targets:  # the second pass: stand-ins for the targets that cannot be scored
        if t not in kf and t in ok:
            continue
        free = [i for i in eligible if i not in taken]
        if free:
            taken.add(min(free, key=lambda i: (abs(i - t), i)))
    return sorted(taken)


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
    Returns float rgb/semantic_rgb in [0, 1] (where a surface is seen the semantic colour divided by
    ``acc``: the label colour of the surface), depth and acc float32, and ``source (H, W)`` int:
    the index of the render chosen.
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
        sem = np.stack([_as_unit_rgb(r["semantic_rgb"]) for r in renders])[source, ii, jj]
        # the surface's label colour, not dimmed by its opacity (a colour of no class at silhouettes)
        a = out["acc"][..., None]
        out["semantic_rgb"] = np.where(a >= SURFACE_ACC, np.clip(sem / np.maximum(a, 1e-6), 0.0, 1.0), sem)
    return out


def clip_to_cube(render: Dict[str, np.ndarray], T_world_cam: np.ndarray, intrinsics: Intrinsics, lo: np.ndarray,
                 hi: np.ndarray, keep: Optional[Callable[[np.ndarray], np.ndarray]] = None) -> Dict[str, np.ndarray]:
    """``render`` with ``acc`` set to 0 where its surface point (the rendered z-depth back-projected
    from ``T_world_cam``) lies outside the box ``[lo, hi]`` (``(3,)`` each, in the frame of
    ``T_world_cam``), or where ``keep(points (N, 3)) -> (N,) bool`` says no."""
    from semslam.geometry import transform_points
    from semslam.geometry.camera import backproject_depth

    depth = np.asarray(render["depth"], np.float32)
    pts = transform_points(np.asarray(T_world_cam, np.float64), backproject_depth(depth, intrinsics).reshape(-1, 3))
    inside = np.all((pts >= np.asarray(lo)) & (pts <= np.asarray(hi)), axis=1)
    if keep is not None:
        inside &= np.asarray(keep(pts), dtype=bool)
    inside = inside.reshape(depth.shape)
    out = dict(render)
    out["acc"] = np.where(inside & (depth > 0), np.asarray(render["acc"], np.float32), 0.0).astype(np.float32)
    return out


#: samples per ray of the first-surface march of a held-out render, every pixel marched on its own
HELDOUT_MARCH_SAMPLES = 128


def heldout_render_settings(settings: RenderSettings, march_samples: int = HELDOUT_MARCH_SAMPLES) -> RenderSettings:
    """``settings`` (a network's own, ``Mapper.render_settings()``) for a held-out render: every pixel
    marched on its own over ``march_samples`` samples (at least the network's). A guided march (a
    viewer's preview) takes a pixel's surface from guide pixels a few pixels apart and steps over a
    shelf's bars or a chair's legs between them, an error of the renderer, not of the map: on the
    apartment's held-out frames it was a quarter of the depth error."""
    return dataclasses.replace(settings, guide_stride=1, n_coarse=max(int(march_samples), settings.n_coarse))


def owned_ray_span(intr: Intrinsics, T_grid_cam: np.ndarray, cubes: Sequence, index: int,
                   samples: int = 64, refine: int = 10, pad: float = 0.02) -> tuple:
    """``(t_lo, t_hi, owned)``, ``(H, W)`` each: the z-depth span of each pixel's ray from
    ``T_grid_cam: (4, 4)`` that lies inside ``cubes[index]`` grown by its margin and where
    ``semslam.keyframes.cube.owner_of`` names that cube, and whether there is any (``owned``).

    ``samples`` points along the grown cube's part of each ray find the owned samples; each end of
    the span is then bisected ``refine`` times between an owned and a foreign point, and widened by
    ``pad`` m, so that a surface on a face between two cubes lies in both spans and its band is not
    cut. One span per ray: the part a cube owns of a straight line is one piece (the cubes of a map
    are boxes, and the owner of a point outside them is the nearest)."""
    import torch

    from semslam.keyframes.cube import owner_of
    from semslam.render.rays import image_directions, rays_from_pose
    from semslam.render.sampling import ray_box_exit

    lo, hi = cubes[index].bounds(grown=True)
    o, d = rays_from_pose(image_directions(intr, "cpu"), torch.as_tensor(np.asarray(T_grid_cam), dtype=torch.float32))
    t0, t1 = ray_box_exit(o, d, torch.as_tensor(lo, dtype=torch.float32), torch.as_tensor(hi, dtype=torch.float32))
    o, d, t0, t1 = (x.numpy().astype(np.float64) for x in (o, d, t0, t1))
    step = np.maximum(t1 - t0, 0.0) / samples  # (HW,)
    t = t0[:, None] + step[:, None] * (np.arange(samples) + 0.5)  # (HW, S)
    mine = (owner_of((o[:, None, :] + t[..., None] * d[:, None, :]).reshape(-1, 3), cubes) == index).reshape(t.shape)
    owned = mine.any(axis=1) & (t1 > t0)
    first = np.argmax(mine, axis=1)
    last = samples - 1 - np.argmax(mine[:, ::-1], axis=1)

    def bisect(inside: np.ndarray, outside: np.ndarray) -> np.ndarray:
        for _ in range(refine):
            mid = 0.5 * (inside + outside)
            own = owner_of(o + mid[:, None] * d, cubes) == index
            inside, outside = np.where(own, mid, inside), np.where(own, outside, mid)
        return 0.5 * (inside + outside)

    t_lo = bisect(t0 + step * (first + 0.5), np.where(first > 0, t0 + step * (first - 0.5), t0)) - pad
    t_hi = bisect(t0 + step * (last + 0.5), np.where(last < samples - 1, t0 + step * (last + 1.5), t1)) + pad
    shape = (intr.height, intr.width)
    return (np.where(owned, t_lo, 0.0).reshape(shape).astype(np.float32),
            np.where(owned, t_hi, 0.0).reshape(shape).astype(np.float32), owned.reshape(shape))


def cube_renderer(mapper, cube, semantics: bool = True, cubes: Optional[Sequence] = None) -> RenderFn:
    """The ``RenderFn`` of a subspace network: ``mapper`` (a ``semslam.mapping.mapper.Mapper`` trained
    in its map's grid frame) answering for ``cube`` (a ``semslam.keyframes.cube.Cube``). A map-frame
    pose is moved into the grid frame and only the pixels whose rays cross the cube grown by its
    margin are rendered (None when there are none). The surface it renders counts where that
    network owns it: inside its grown cube and, given ``cubes`` (all the cubes of its map, ``cube``
    among them), where ``semslam.keyframes.cube.owner_of`` names it, the rule the merged mesh is
    cut by. A network's free space near its faces is seen by few of its keyframes (those looking
    across a face mostly feed the next cube), and a surface it invents there would hide the next
    network's true one from the nearest-surface composite. So with ``cubes`` each network also
    marches only the span of each ray that it owns (``owned_ray_span``): the next network's march
    starts at its own face, past the first one's floaters, and a floater of its own margin cannot
    hide the surface behind it (the pixel would be left with no surface at all)."""
    from semslam.keyframes.cube import owner_of
    from semslam.render.image import pixels_crossing_box

    lo, hi = cube.bounds(grown=True)
    keep = None
    if cubes is not None and len(cubes) > 1:
        cubes = list(cubes)
        index = next(i for i, c in enumerate(cubes) if c.key == cube.key)
        keep = lambda pts: owner_of(pts, cubes) == index  # noqa: E731

    def render(T_world_cam: np.ndarray, intr: Intrinsics) -> Optional[Dict[str, np.ndarray]]:
        T_grid_cam = cube.pose_to_grid(T_world_cam)
        mask = pixels_crossing_box(intr, T_grid_cam, lo, hi, near=mapper.cfg.near)
        span = None
        if keep is not None and mask.any():
            t_lo, t_hi, owned = owned_ray_span(intr, T_grid_cam, cubes, index)
            mask &= owned
            span = (t_lo, t_hi)
        if not mask.any():
            return None
        r = mapper.render(T_grid_cam, intr, semantics=semantics, normals=False, uint8=False, pixels=mask,
                          t_range=span, settings=heldout_render_settings(mapper.render_settings()))
        return clip_to_cube(r, T_grid_cam, intr, lo, hi, keep)

    return render


def _resize(img: np.ndarray, width: int, height: int, nearest: bool) -> np.ndarray:
    import cv2

    if img.shape[1] == width and img.shape[0] == height:
        return img
    # INTER_NEAREST takes each block's top-left pixel, 1.5 pixels (at 1/4) from the centre that the
    # scaled intrinsics render; at every depth or label edge that offset alone counted as error.
    # INTER_NEAREST_EXACT takes the pixel at the block's centre, as the render and INTER_AREA do.
    interp = cv2.INTER_NEAREST_EXACT if nearest else cv2.INTER_AREA
    return cv2.resize(img, (width, height), interpolation=interp)


@dataclass
class HeldoutFrame:
    """A held-out frame: the dataset's images and the pose it is rendered at, ``T_world_cam: (4, 4)``
    in the frame of map ``map_id``."""

    index: int
    map_id: int
    T_world_cam: np.ndarray
    rgb: np.ndarray  # (H, W, 3) uint8
    depth: np.ndarray  # (H, W) float32 m
    semantic: Optional[np.ndarray] = None  # (H, W) int labels


@dataclass
class HeldoutResult:
    """One scored frame, at the evaluated resolution ``(h, w)``: the composite ``render`` (see
    ``composite_nearest``), the reference ``rgb (h, w, 3) uint8``, ``depth (h, w)`` and ``semantic
    (h, w) int32`` (ids beyond the palette set to 0) it was scored against, and the predicted
    ``labels (h, w) int32`` (None without semantics)."""

    frame: HeldoutFrame
    render: Dict[str, np.ndarray]
    rgb: np.ndarray
    depth: np.ndarray
    semantic: Optional[np.ndarray]
    labels: Optional[np.ndarray]
    depth_error: DepthError
    psnr_db: float
    ssim: float
    lpips: Optional[float]


def known_labels(labels: np.ndarray, palette: Palette) -> np.ndarray:
    """``(H, W) int32`` copy of ``labels`` with ids outside ``[0, palette.num_classes)`` set to 0 (unknown)."""
    lab = np.asarray(labels).astype(np.int32)
    return np.where((lab >= 0) & (lab < palette.num_classes), lab, 0).astype(np.int32)


def score_frame(frame: HeldoutFrame, renders: Sequence[Dict[str, np.ndarray]], intr: Intrinsics,
                palette: Optional[Palette] = None, max_distance: float = DEFAULT_MAX_DISTANCE) -> HeldoutResult:
    """Composite ``renders`` (each at ``intr``'s resolution) and score them against ``frame`` resized
    to that resolution."""
    comp = composite_nearest(renders)
    rgb = _resize(frame.rgb, intr.width, intr.height, nearest=False)
    depth = _resize(frame.depth, intr.width, intr.height, nearest=True)
    sem = labels = None
    if palette is not None and frame.semantic is not None and "semantic_rgb" in comp:
        sem = known_labels(_resize(np.asarray(frame.semantic).astype(np.int32), intr.width, intr.height, nearest=True),
                           palette)
        labels = palette.decode(comp["semantic_rgb"], max_distance=max_distance)
    return HeldoutResult(frame=frame, render=comp, rgb=rgb, depth=depth, semantic=sem, labels=labels,
                         depth_error=depth_error_cm(comp["depth"], depth), psnr_db=psnr(comp["rgb"], rgb),
                         ssim=ssim(comp["rgb"], rgb), lpips=lpips(comp["rgb"], rgb))


def _finite_or_none(x: float) -> Optional[float]:
    return float(x) if np.isfinite(x) else None


def evaluate_heldout(frames: Iterable[HeldoutFrame], renderers: Callable[[HeldoutFrame], Sequence[RenderFn]],
                     intrinsics: Intrinsics, scale: float = 1.0, palette: Optional[Palette] = None,
                     max_distance: float = DEFAULT_MAX_DISTANCE,
                     on_frame: Optional[Callable[[HeldoutResult], None]] = None,
                     depth_align: Literal["none", "scale"] = "none") -> Dict[str, object]:
    """The ``heldout`` block: ``frames`` (the count scored), ``resolution [w, h]``, ``depth_l1_cm``
    (pixel-weighted), ``depth_aligned`` (``depth_align``), ``psnr_db``, ``ssim``, ``lpips`` (means
    over frames; None where nothing was measured), ``semantic`` (total/class accuracy, mIoU,
    fwIoU in %, or None) and ``semantic_class_iou`` (``{class id as a string: IoU %}`` of every
    class in the reference, or None). With ``depth_align="scale"`` also ``depth_scale`` (the least-squares
    factor of the rendered depth, over every scored pixel of every frame) and
    ``depth_l1_unaligned_cm``; ``depth_l1_cm`` is then measured after that scale.

    ``frames`` is read once, in order (a generator keeps one frame in memory at a time);
    ``renderers(frame)`` gives the render functions that may see it, a frame none renders is
    skipped. Images are scored at ``scale`` times the camera resolution (the reference resized to
    match). ``on_frame`` gets each frame's ``HeldoutResult`` (progress, image grids).
    """
    if depth_align not in ("none", "scale"):
        raise ValueError(f"depth_align must be 'none' or 'scale', got {depth_align!r}")
    intr = intrinsics.scaled(scale) if scale != 1.0 else intrinsics
    depth_sum, depth_px = 0.0, 0
    # (rendered, reference) depth at every scored pixel, for the one scale fitted after the last frame
    pairs: List[np.ndarray] = []
    psnrs: List[float] = []
    ssims: List[float] = []
    lpipss: List[float] = []
    sem = SemanticAccumulator(palette.num_classes if palette is not None else None)
    used = 0
    for fr in frames:
        renders = [r for r in (fn(fr.T_world_cam, intr) for fn in renderers(fr)) if r is not None]
        if not renders:
            continue
        res = score_frame(fr, renders, intr, palette, max_distance)
        if res.depth_error.pixels:
            depth_sum += res.depth_error.mean_cm * res.depth_error.pixels
            depth_px += res.depth_error.pixels
            if depth_align == "scale":
                ok = res.depth > 0
                pairs.append(np.stack([np.asarray(res.render["depth"], np.float32)[ok], res.depth[ok]]))
        psnrs.append(res.psnr_db)
        ssims.append(res.ssim)
        if res.lpips is not None:
            lpipss.append(res.lpips)
        if res.labels is not None:
            sem.add(res.labels, res.semantic)
        used += 1
        if on_frame is not None:
            on_frame(res)
    mean = lambda v: _finite_or_none(float(np.mean(v))) if v else None  # noqa: E731
    depth_l1 = _finite_or_none(depth_sum / depth_px) if depth_px else None
    aligned: Dict[str, object] = {"depth_aligned": depth_align}
    if depth_align == "scale":
        pr, gt = np.concatenate(pairs, 1) if pairs else np.zeros((2, 0), np.float32)
        s = fit_depth_scale(pr, gt)
        aligned.update(depth_scale=_finite_or_none(s), depth_l1_unaligned_cm=depth_l1)
        depth_l1 = _finite_or_none(scaled_depth_l1_cm(pr, gt, s)) if pairs and np.isfinite(s) else None
    return {
        "frames": used,
        "resolution": [intr.width, intr.height],
        "depth_l1_cm": depth_l1,
        **aligned,
        "psnr_db": mean(psnrs),
        "ssim": mean(ssims),
        "lpips": mean(lpipss),
        "semantic": {k: _finite_or_none(v) for k, v in sem.result().to_dict().items()} if sem.frames else None,
        "semantic_class_iou": {str(c): round(v, 3) for c, v in sem.class_iou().items()} if sem.frames else None,
    }
