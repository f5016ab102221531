#!/usr/bin/env python
"""Offline mapping with reference poses, then held-out evaluation.

    python tools/map_offline.py --dataset synthetic/room0 --keyframe-every 10 --minutes 20 --output DIR
        [--format 7scenes] [--labels {dataset,inconsistent,folder:PATH}] [--profile {auto,cpu,paper}]
        [--device auto] [--eval-every 5] [--mesh-voxel 0.02] [--mapping KEY=VALUE ...]
        [--holdout-every H] [--keyframes RUN/keyframes.txt [--keyframe-poses {reference,file}]]

Every ``--keyframe-every``-th frame is a keyframe (with its reference pose); the mapper trains for
``--minutes`` of wall time (evaluation is after and not counted), and at most ``--max-iterations``,
whose second half is a final refinement (the rate decays to ``mapping.lr_final``). Held-out frames are all the other
frames, every ``--eval-every``-th of them (1 = all): rendered from their reference pose without their
depth, compared with their colour, depth and labels. Writes into DIR: ``mesh.ply``,
``mesh_semantic.ply``, ``grid_XXXXXX.png`` (real vs rendered colour, depth, semantics),
``checkpoint.pt`` and ``metrics.json``.

``--mapping use_depth=false`` maps from colour (and labels) alone: the mapper never gets the
keyframes' depth, the mesh is culled by the keyframes' frusta only, and the held-out depth L1 is
measured after a least-squares scale of the rendered depth (``heldout.depth_aligned: scale``, the
factor in ``heldout.depth_scale``; about 1 with the metric reference poses used here). The field's
box is the keyframes' observed bounds (from their depth, the one use of it: the box a user would
give) unless ``--bounds`` gives it.

``--holdout-every H`` holds out every H-th frame (frames H-1, 2H-1, ...): they are never keyframes,
and the keyframes are every ``--keyframe-every``-th of the other frames (1 = all of them), so two
runs with other keyframes are scored on the same views. ``--keyframes FILE`` replays the keyframes
of a run (its ``keyframes.txt``, TUM): the frames at those timestamps are the keyframes, with their
reference poses, or with ``--keyframe-poses file`` with the file's poses (a SLAM map lives in its
tracker's frame: they are moved into the reference frame by the SE(3) alignment of their positions
to the reference ones, and the held-out views are rendered at their reference poses).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path
from typing import Any, Dict, List, NamedTuple, Optional, Tuple

import cv2
import numpy as np
import yaml

from semslam.config.typed import from_dict, to_dict
from semslam.data.registry import open_dataset
from semslam.errors import DatasetError, SemslamError
from semslam.eval.heldout import HeldoutFrame, HeldoutResult, evaluate_heldout, heldout_render_settings
from semslam.eval.mesh import dataset_mesh_scores
from semslam.eval.semantic import SemanticAccumulator
from semslam.geometry import transform_points
from semslam.geometry.triangulate import keyframe_points
from semslam.mapping.checkpoint import load_weights, save_checkpoint
from semslam.mapping.config import MappingConfig
from semslam.mapping.cpu_tuning import configure_cpu
from semslam.mapping.mapper import Mapper
from semslam.mapping.meshing import (
    color_vertices,
    cull_outside_frusta,
    extract_mesh,
    observed_bounds,
    points_bounds,
    semantic_mesh,
)
from semslam.semantics.config import InconsistencyConfig, SemanticsConfig
from semslam.semantics.labels import make_label_source
from semslam.semantics.palette import Palette

PROG = "map_offline"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description=__doc__.split("\n\n")[0])
    p.add_argument("--dataset", required=True, help="name/scene (synthetic/room0, replica/room0) or a dataset folder")
    p.add_argument(
        "--format", default=None, help="loader of a dataset folder (7scenes, replica, tum, scannet, azure, synthetic)"
    )
    p.add_argument("--data-root", default=None, help="root of named datasets (default $SEMSLAM_DATA, then ./data)")
    p.add_argument("--dataset-option", action="append", default=[], metavar="KEY=VALUE",
                   help="loader option (YAML value), e.g. register_color=true; repeatable")
    p.add_argument("--max-frames", type=int, default=None, help="use only the first N frames of the sequence")
    p.add_argument("--keyframe-every", type=int, default=10, help="every N-th frame is a keyframe (default 10)")
    p.add_argument("--minutes", type=float, default=20.0, help="training wall time in minutes (default 20)")
    p.add_argument("--max-iterations", type=int, default=None,
                   help="also stop after this many iterations; the rate decays to mapping.lr_final over their "
                        "second half")
    p.add_argument("--output", required=True, help="output folder")
    p.add_argument("--labels", default="dataset", help="dataset, inconsistent or folder:PATH (default dataset)")
    p.add_argument(
        "--profile", default="auto", choices=["auto", "cpu", "paper"], help="network size (default auto: paper on CUDA)"
    )
    p.add_argument("--device", default="auto", help="auto, cpu or cuda (default auto)")
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1)")
    p.add_argument("--mapping", action="append", default=[], metavar="KEY=VALUE",
                   help="override a mapping config key (YAML value), e.g. rays_per_step=2048; repeatable")
    p.add_argument("--holdout-every", type=int, default=None, metavar="H",
                   help="hold out every H-th frame (never a keyframe); keyframes come from the others")
    p.add_argument("--keyframes", default=None, metavar="FILE",
                   help="a run's keyframes.txt (TUM): the frames at those timestamps are the keyframes")
    p.add_argument("--keyframe-poses", default="reference", choices=["reference", "file"],
                   help="with --keyframes: the dataset's reference poses (default) or the file's, aligned (SE(3)) "
                        "to the reference")
    p.add_argument("--eval-every", type=int, default=5, help="evaluate every N-th held-out frame (default 5; 1 = all)")
    p.add_argument("--eval-scale", type=float, default=1.0,
                   help="render and score the held-out frames at this fraction of the camera's resolution "
                        "(default 1 = full; 0.25 = the app's runtime.heldout_scale)")
    p.add_argument("--grids", type=int, default=3, help="PNG grids for this many evaluated frames (default 3)")
    p.add_argument("--max-distance", type=float, default=SemanticsConfig.max_distance,
                   help="rendered semantic colours farther than this from every palette colour are unknown "
                        "(semantics.max_distance, default %(default)s)")
    p.add_argument("--mesh-voxel", type=float, default=0.02, help="marching-cubes voxel in metres (default 0.02)")
    p.add_argument("--bounds", default=None, metavar="X0,Y0,Z0,X1,Y1,Z1",
                   help="the field's box in world metres (default: the keyframes' observed bounds)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--from-checkpoint", default=None, metavar="PATH",
                   help="skip training: evaluate the map of an earlier run's checkpoint.pt (same dataset and options)")
    return p


def _kv(items: List[str], what: str) -> Dict[str, object]:
    out = {}
    for it in items:
        if "=" not in it:
            raise SemslamError(f"{what} '{it}' must be KEY=VALUE")
        k, v = it.split("=", 1)
        out[k.strip()] = yaml.safe_load(v)
    return out


def mapping_config(args) -> MappingConfig:
    over = _kv(args.mapping, "--mapping")
    # Offline, every keyframe is known from the start: recency means nothing, so pick uniformly
    # (an explicit --mapping recent_fraction=... still wins).
    base = {"profile": args.profile, "recent_fraction": 0.0}
    base.update(over)
    return from_dict(MappingConfig, base, prefix="mapping")


def depth_colour(depth: np.ndarray, vmax: float) -> np.ndarray:
    """Turbo-coloured ``(H, W, 3)`` uint8 RGB of ``depth`` metres; invalid (0) is black."""
    d = np.clip(depth / max(vmax, 1e-6), 0, 1)
    c = cv2.applyColorMap((d * 255).astype(np.uint8), cv2.COLORMAP_TURBO)[..., ::-1]
    c = c.copy()
    c[depth <= 0] = 0
    return c


def write_grid(path: Path, rows: List[List[np.ndarray]]) -> None:
    """PNG of image rows (each image (H, W, 3) uint8 RGB): left real, right rendered."""
    img = np.concatenate([np.concatenate(r, axis=1) for r in rows], axis=0)
    if not cv2.imwrite(str(path), img[..., ::-1]):
        raise SemslamError(f"cannot write '{path}'")


def _finite_or_none(x: Optional[float]) -> Optional[float]:
    return None if x is None or not math.isfinite(x) else float(x)


def heldout_metrics(mapper: Mapper, ds, held: List[int], palette: Palette, source, *, has_sem: bool,
                    has_gt_labels: bool, max_distance: float, grids_dir: Optional[Path] = None, grids: int = 0,
                    progress: bool = False, scale: float = 1.0) -> Dict:
    """The ``heldout`` block: ``held`` frames of ``ds`` rendered by ``mapper`` from their reference
    pose at ``scale`` times the camera's resolution (1: full) and scored by
    ``semslam.eval.heldout.evaluate_heldout`` (the app's evaluation), plus ``semantic_input_labels``:
    the label ``source``'s maps of those frames against the dataset's labels. The first ``grids``
    frames get a PNG grid in ``grids_dir``."""
    sem_in_acc = SemanticAccumulator()

    def frames():
        for i in held:
            f = ds[i]
            if has_sem and f.semantic is not None:
                inp = source.labels(f)
                if inp is not None:
                    sem_in_acc.add(inp, f.semantic)
            yield HeldoutFrame(index=i, map_id=0, T_world_cam=f.T_world_cam, rgb=f.rgb, depth=f.depth,
                               semantic=f.semantic)

    def render(T, intr):  # sampled as the app's held-out renders are
        return mapper.render(T, intr, semantics=has_sem, normals=False, uint8=False,
                             settings=heldout_render_settings(mapper.render_settings()))

    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(held), desc="evaluating", unit="frame", file=sys.stderr)
    written = [0]

    def on_frame(res: HeldoutResult) -> None:
        if bar is not None:
            bar.update(1)
        if grids_dir is None or written[0] >= grids:
            return
        written[0] += 1
        vmax = float(max(res.depth.max(), 1e-3))
        rendered_rgb = (res.render["rgb"] * 255.0 + 0.5).astype(np.uint8)
        rows = [[res.rgb, rendered_rgb], [depth_colour(res.depth, vmax), depth_colour(res.render["depth"], vmax)]]
        if res.labels is not None:
            rows.append([palette.encode(res.semantic), palette.encode(res.labels)])
        write_grid(Path(grids_dir) / f"grid_{res.frame.index:06d}.png", rows)

    block = evaluate_heldout(frames(), lambda fr: [render], ds.intrinsics, scale, palette if has_sem else None,
                             max_distance, on_frame=on_frame,
                             depth_align="none" if mapper.cfg.use_depth else "scale")
    if bar is not None:
        bar.close()
    if not has_gt_labels:
        block["semantic"] = None
    block["semantic_input_labels"] = (
        {k: _finite_or_none(v) for k, v in sem_in_acc.result().to_dict().items()}
        if has_gt_labels and sem_in_acc.frames else None)
    return block


def _log(msg: str) -> None:
    print(f"[{PROG}] {msg}", file=sys.stderr, flush=True)


def open_posed_dataset(args):
    """The dataset of ``args`` (with ``--dataset-option`` and ``--max-frames``), which must have
    reference poses."""
    opts = _kv(args.dataset_option, "--dataset-option")
    if args.max_frames is not None:
        opts["max_frames"] = args.max_frames
    ds = open_dataset(args.dataset, root=args.data_root, format=args.format, **opts)
    if not ds.has_poses:
        raise DatasetError(f"dataset '{args.dataset}' has no reference poses: offline mapping needs them")
    return ds


def require_depth(dataset: str, frame) -> None:
    """A ``DatasetError`` naming ``dataset`` when ``frame`` (its first keyframe) has no valid depth
    pixel: mapping with depth (``mapping.use_depth``, the default) cannot train on it."""
    d = np.asarray(frame.depth)
    if not np.any(np.isfinite(d) & (d > 0)):
        raise DatasetError(f"dataset '{dataset}' has no depth in its first keyframe (frame {frame.index}): "
                           "map it with --mapping use_depth=false")


def parse_bounds(text: str) -> Tuple[np.ndarray, np.ndarray]:
    """``"x0,y0,z0,x1,y1,z1"`` -> ``(bmin, bmax)``, each ``(3,)`` float64, with max > min."""
    try:
        v = np.array([float(x) for x in text.split(",")], dtype=np.float64)
    except ValueError:
        v = np.zeros(0)
    if v.shape != (6,) or not np.all(np.isfinite(v)) or not np.all(v[3:] > v[:3]):
        raise SemslamError(f"--bounds '{text}' must be six numbers X0,Y0,Z0,X1,Y1,Z1 with each max > min")
    return v[:3], v[3:]


def split_frames(n: int, keyframe_every: int, eval_every: int, holdout_every: Optional[int] = None,
                 keyframe_ids: Optional[List[int]] = None) -> Tuple[List[int], List[int]]:
    """Keyframes and held-out frames (indices into ``n`` frames).

    Without ``holdout_every``: keyframes are every ``keyframe_every``-th frame (or ``keyframe_ids``)
    and the held-out frames every ``eval_every``-th of the others. With it: the held-out set is every
    ``holdout_every``-th frame (frames ``H-1, 2H-1, ...``), every ``eval_every``-th of them scored;
    keyframes are ``keyframe_ids`` less the held-out frames, or every ``keyframe_every``-th of the
    frames not held out."""
    if holdout_every is None:
        keyframes = sorted(keyframe_ids) if keyframe_ids is not None else list(range(0, n, keyframe_every))
        kf = set(keyframes)
        held = [i for i in range(n) if i not in kf][::eval_every]
        return keyframes, held
    out = set(range(holdout_every - 1, n, holdout_every))
    if keyframe_ids is not None:
        keyframes = sorted(i for i in keyframe_ids if i not in out)
    else:
        keyframes = [i for i in range(n) if i not in out][::keyframe_every]
    return keyframes, sorted(out)[::eval_every]


def read_keyframe_file(path: str, timestamps: np.ndarray, max_diff: float = 0.01) -> Tuple[List[int], np.ndarray]:
    """The dataset frames (indices into ``timestamps: (N,)`` seconds) at the timestamps of the TUM
    file ``path`` (within ``max_diff`` s) and the file's poses of those frames ``(K, 4, 4)``, in
    frame order; ``DatasetError`` for a file that cannot be read or matches no frame."""
    from semslam.eval.trajectory import associate, read_tum

    traj = read_tum(path)
    i_ref, i_est = associate(np.asarray(timestamps, np.float64), traj.timestamps, max_diff=max_diff)
    if len(i_ref) == 0:
        raise DatasetError(f"--keyframes '{path}': none of its {len(traj)} timestamps is a frame of the dataset")
    order = np.argsort(i_ref)
    return [int(i) for i in i_ref[order]], traj.poses[i_est[order]]


def aligned_to_reference(poses: np.ndarray, reference: np.ndarray) -> Tuple[np.ndarray, Dict[str, float]]:
    """``poses: (K, 4, 4)`` (a SLAM map's frame) moved into the frame of ``reference: (K, 4, 4)`` by
    the SE(3) alignment of their positions, and that alignment's residual (ATE of the poses, cm)."""
    from semslam.eval.trajectory import umeyama

    al = umeyama(poses[:, :3, 3], reference[:, :3, 3])
    moved = al.apply(poses)
    err = np.linalg.norm(moved[:, :3, 3] - reference[:, :3, 3], axis=1)
    return moved, {"ate_rmse_cm": round(float(np.sqrt(np.mean(err ** 2)) * 100), 3),
                   "ate_mean_cm": round(float(err.mean() * 100), 3), "poses": int(len(err))}


class Labels(NamedTuple):
    """What the map learns semantics from: the label ``source`` (``semslam.semantics.labels``), the
    ``palette`` its ids are coloured with, and whether the dataset has labels of its own."""

    source: Any
    palette: Palette
    has_gt_labels: bool


def label_setup(args, ds, kf_frames) -> Labels:
    """The label source of ``--labels`` over the dataset's classes (or the largest keyframe id)."""
    class_names = getattr(ds, "class_names", None)
    has_gt_labels = any(f.semantic is not None for f in kf_frames)
    if class_names is not None:
        num_classes = len(class_names)
    else:
        num_classes = 1 + max([int(f.semantic.max()) for f in kf_frames if f.semantic is not None] or [0])
    source = make_label_source(
        args.labels, inconsistency=InconsistencyConfig(seed=args.seed), num_classes=num_classes,
        raw_indices=getattr(ds, "raw_indices", None),
    )
    return Labels(source, Palette.create(max(num_classes, 2), names=None), has_gt_labels)


class Scene(NamedTuple):
    """The mapper over the keyframes' observed bounds ``bmin, bmax: (3,)``, with the keyframes'
    ``poses: (K, 4, 4)`` and ``depths`` (K of (H, W)); ``has_sem``: it got semantic colour maps."""

    mapper: Mapper
    bmin: np.ndarray
    bmax: np.ndarray
    poses: np.ndarray
    depths: List[np.ndarray]
    has_sem: bool
    #: where the bounds come from: ``--bounds``, ``observed depth`` or ``triangulated points``
    bounds_from: str = "observed depth"


def build_mapper(cfg: MappingConfig, args, intr, kf_idx: List[int], kf_frames, labels: Labels,
                 poses: Optional[np.ndarray] = None) -> Scene:
    """A mapper over the keyframes' observed bounds, holding every keyframe at ``poses: (K, 4, 4)``
    (default: their reference poses)."""
    poses = np.stack([f.T_world_cam for f in kf_frames]) if poses is None else np.asarray(poses, np.float64)
    depths = [f.depth for f in kf_frames]
    points_cam = None
    if not cfg.use_depth and (not args.bounds or cfg.w_points > 0 or cfg.w_point_free > 0):
        # without depth: the keyframes' ORB matches triangulated at their poses bound the map (the
        # depth is never read) and, with mapping.w_points, hold its surface
        points_cam = keyframe_points([f.rgb for f in kf_frames], poses, intr)
        counts = [len(p) for p in points_cam]
        _log(f"without depth: {sum(counts)} surface points triangulated from the keyframes' ORB matches "
             f"(median {int(np.median(counts))} a keyframe)")
    if args.bounds:
        bmin, bmax = parse_bounds(args.bounds)
        bounds_from = "--bounds"
    elif points_cam is not None:
        bmin, bmax = points_bounds([transform_points(T, p) for T, p in zip(poses, points_cam)])
        bounds_from = "triangulated points"
    else:
        bmin, bmax = observed_bounds(depths, poses, intr, margin=max(0.15, 2 * cfg.truncation))
        bounds_from = "observed depth"
    centre = 0.5 * (bmin + bmax)
    mapper = Mapper(cfg, intr, bmin, bmax, centre=centre, device=args.device, seed=args.seed)
    palette = labels.palette
    has_sem = False
    for k, (i, f, T) in enumerate(zip(kf_idx, kf_frames, poses)):
        lab = labels.source.labels(f)
        sem_rgb = palette.encode(np.clip(lab, 0, palette.num_classes - 1)) if lab is not None else None
        has_sem = has_sem or sem_rgb is not None
        mapper.add_keyframe(i, f.rgb, f.depth if cfg.use_depth else None, T, sem_rgb,
                            points_cam=None if points_cam is None else points_cam[k])
    _log(f"bounds {np.round(bmin, 2).tolist()} .. {np.round(bmax, 2).tolist()}, profile {mapper.cfg.profile}, "
         f"{mapper.num_parameters} parameters, device {mapper.device}")
    return Scene(mapper, bmin, bmax, poses, depths, has_sem, bounds_from)


def _shows_progress(args) -> bool:
    return not args.no_progress and not args.from_checkpoint


def train(mapper: Mapper, args) -> float:
    """Train for ``--minutes`` of wall time (and at most ``--max-iterations``), or load
    ``--from-checkpoint`` without training; returns the training seconds (the earlier run's for a
    checkpoint)."""
    budget = args.minutes * 60.0
    trained_s = None
    if args.from_checkpoint:
        # the earlier run's iterations and training seconds; nothing is trained here
        mapper.set_iterations(load_weights(mapper, args.from_checkpoint))
        prior = Path(args.from_checkpoint).with_name("train.json")
        trained_s = json.loads(prior.read_text()).get("seconds", 0.0) if prior.is_file() else 0.0
        budget = 0.0
        _log(f"loaded {args.from_checkpoint} ({mapper.iterations} iterations, {trained_s} s of training)")
    bar = None
    if _shows_progress(args):
        from tqdm import tqdm

        bar = tqdm(total=round(budget), unit="s", desc="training", file=sys.stderr, dynamic_ncols=True)
    t0 = time.perf_counter()
    chunk = 10
    last = None
    # the second half of an iteration budget is its final refinement, as the app's is
    # (Mapper.anneal); a wall-time budget alone has no known end to decay towards
    anneal_at = None if args.max_iterations is None or budget <= 0 else args.max_iterations // 2
    while True:
        elapsed = time.perf_counter() - t0
        if elapsed >= budget or (args.max_iterations is not None and mapper.iterations >= args.max_iterations):
            break
        if mapper.iterations == anneal_at:
            mapper.anneal(args.max_iterations - mapper.iterations)
        k = chunk if args.max_iterations is None else min(chunk, args.max_iterations - mapper.iterations)
        if anneal_at is not None and mapper.iterations < anneal_at:
            k = min(k, anneal_at - mapper.iterations)
        last = mapper.step(k)
        if bar is not None:
            bar.n = min(round(time.perf_counter() - t0), bar.total)
            bar.set_postfix(it=mapper.iterations, loss=f"{last.loss:.4f}", s=f"{last.sharpness:.0f}", refresh=False)
            bar.refresh()
    train_seconds = time.perf_counter() - t0 if trained_s is None else float(trained_s)
    if bar is not None:
        bar.close()
    terms = f" (last loss {last.loss:.4f}: {', '.join(f'{k} {v:.4f}' for k, v in last.terms.items())})" if last else ""
    _log(f"trained {mapper.iterations} iterations in {train_seconds:.0f} s{terms}")
    return train_seconds


def save_map(mapper: Mapper, out_dir: Path, train_seconds: float):
    """``checkpoint.pt`` and ``train.json`` (what ``--from-checkpoint`` reports for this map)."""
    info = save_checkpoint(mapper, out_dir / "checkpoint.pt")
    (out_dir / "train.json").write_text(
        json.dumps({"iterations": mapper.iterations, "seconds": round(train_seconds, 1)}) + "\n"
    )
    return info


def write_meshes(scene: Scene, intr, palette: Palette, voxel: float, out_dir: Path):
    """``mesh.ply`` and ``mesh_semantic.ply`` of the map, cut to the keyframes' frusta; returns the
    uncoloured mesh."""
    _log("extracting meshes...")
    mapper = scene.mapper
    mesh = extract_mesh(mapper.sdf, scene.bmin, scene.bmax, voxel)
    if len(mesh.faces):
        # without depth the map never saw it: cut to the frusta alone, not to the measured surfaces
        depths = np.stack(scene.depths) if mapper.cfg.use_depth else None
        mesh = cull_outside_frusta(mesh, scene.poses, intr, depths=depths)
    if len(mesh.faces):
        mesh_rgb = color_vertices(mesh, mapper.color)
        mesh_rgb.export(out_dir / "mesh.ply")
        if scene.has_sem:
            semantic_mesh(mesh, mapper.semantic_color, palette).export(out_dir / "mesh_semantic.ply")
        else:
            mesh_rgb.export(out_dir / "mesh_semantic.ply")
    else:
        # An untrained map has no zero level set yet; write empty (uncoloured) meshes all the same.
        _log("warning: the SDF has no surface inside the bounds: the meshes are empty")
        for name in ("mesh.ply", "mesh_semantic.ply"):
            mesh.export(out_dir / name)
    return mesh


def metrics_block(args, mapper: Mapper, info, train_seconds: float, keyframes: int, held: List[int],
                  heldout: Dict, mesh_metrics: Optional[Dict], replay: Optional[Dict] = None,
                  class_names: Optional[List[str]] = None, bounds_from: str = "observed depth") -> Dict:
    """What ``metrics.json`` holds."""
    metrics = {
        "heldout": heldout,
        "map": {"parameters": info.parameters, "mb_on_disk": round(info.mb_on_disk, 3)},
        "train": {
            "iterations": mapper.iterations, "seconds": round(train_seconds, 1), "keyframes": keyframes,
            "profile": mapper.cfg.profile, "device": str(mapper.device),
            "from_checkpoint": args.from_checkpoint,
        },
        "run": {
            "dataset": str(args.dataset), "keyframe_every": args.keyframe_every, "eval_every": args.eval_every,
            "labels": args.labels, "threads": args.threads, "mesh_voxel_m": args.mesh_voxel,
            "bounds": [np.round(mapper.bounds_min, 4).tolist(), np.round(mapper.bounds_max, 4).tolist()],
            "bounds_from": bounds_from,
            "heldout_indices": held, "holdout_every": args.holdout_every, "eval_scale": args.eval_scale,
            "mapping": to_dict(mapper.cfg),
            "class_names": list(class_names) if class_names is not None else None,
        },
    }
    if replay is not None:
        metrics["keyframes"] = replay
    if mesh_metrics is not None:
        metrics["mesh"] = mesh_metrics
    return metrics


def run(args) -> Dict:
    out_dir = Path(args.output)
    out_dir.mkdir(parents=True, exist_ok=True)
    if args.keyframe_every < 1 or args.eval_every < 1:
        raise SemslamError("--keyframe-every and --eval-every must be >= 1")
    if not 0.0 < args.eval_scale <= 1.0:
        raise SemslamError(f"--eval-scale must be in (0, 1], got {args.eval_scale}")
    configure_cpu(args.threads)
    cfg = mapping_config(args)  # config errors before any data is read
    ds = open_posed_dataset(args)
    if args.holdout_every is not None and args.holdout_every < 2:
        raise SemslamError("--holdout-every must be >= 2")
    replay = file_poses = None
    if args.keyframes:
        timestamps = np.array([ds[i].timestamp for i in range(len(ds))])
        file_idx, file_poses_all = read_keyframe_file(args.keyframes, timestamps)
        kf_idx, held = split_frames(len(ds), args.keyframe_every, args.eval_every, args.holdout_every, file_idx)
        keep = set(kf_idx)
        file_poses = np.stack([T for i, T in zip(file_idx, file_poses_all) if i in keep])
        replay = {"file": str(args.keyframes), "poses": args.keyframe_poses, "in_file": len(file_idx),
                  "dropped_held_out": len(file_idx) - len(kf_idx), "indices": kf_idx}
    else:
        kf_idx, held = split_frames(len(ds), args.keyframe_every, args.eval_every, args.holdout_every)
    if len(kf_idx) == 0:
        raise SemslamError("no keyframe left to map (check --keyframes, --keyframe-every and --holdout-every)")
    _log(f"{ds!r}: {len(kf_idx)} keyframes, {len(held)} held-out frames to evaluate")
    kf_frames = [ds[i] for i in kf_idx]
    kf_poses = None
    if replay is not None:
        ref = np.stack([f.T_world_cam for f in kf_frames])
        moved, residual = aligned_to_reference(file_poses, ref)
        replay["alignment"] = residual
        if args.keyframe_poses == "file":
            kf_poses = moved
            _log(f"keyframes at the poses of {args.keyframes}: ATE {residual['ate_rmse_cm']} cm against the reference")
    if cfg.use_depth:
        require_depth(args.dataset, kf_frames[0])
    labels = label_setup(args, ds, kf_frames)
    scene = build_mapper(cfg, args, ds.intrinsics, kf_idx, kf_frames, labels, poses=kf_poses)
    train_seconds = train(scene.mapper, args)  # the timed part
    info = save_map(scene.mapper, out_dir, train_seconds)
    heldout = heldout_metrics(scene.mapper, ds, held, labels.palette, labels.source, has_sem=scene.has_sem,
                              has_gt_labels=labels.has_gt_labels, max_distance=args.max_distance,
                              grids_dir=out_dir, grids=args.grids, progress=_shows_progress(args),
                              scale=args.eval_scale)
    mesh = write_meshes(scene, ds.intrinsics, labels.palette, args.mesh_voxel, out_dir)
    if getattr(ds, "mesh_path", None) is not None:
        _log("mesh metrics against the observed part of the reference mesh...")
    mesh_metrics = dataset_mesh_scores(mesh, ds)
    metrics = metrics_block(args, scene.mapper, info, train_seconds, len(kf_idx), held, heldout, mesh_metrics,
                            replay=replay, class_names=getattr(ds, "class_names", None),
                            bounds_from=scene.bounds_from)
    (out_dir / "metrics.json").write_text(json.dumps(metrics, indent=2) + "\n")
    return metrics


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        metrics = run(args)
    except SemslamError as e:
        print(f"{PROG}: error: {e}", file=sys.stderr)
        return 2
    h = metrics["heldout"]
    print(json.dumps({k: h.get(k) for k in ("frames", "depth_l1_cm", "depth_aligned", "depth_scale", "psnr_db",
                                           "ssim")} | {
        "miou": (h["semantic"] or {}).get("miou"), "input_miou": (h["semantic_input_labels"] or {}).get("miou"),
        "mesh": metrics.get("mesh"), "map": metrics["map"], "train": metrics["train"]}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
