"""Finishing the run folder after the processes stopped: merged meshes, ATE, held-out metrics,
metrics.json. Runs in the orchestrator's process; every step copes with what a failed or
interrupted run left (missing files are skipped and said in run.log, never a crash)."""

from __future__ import annotations

import json
import math
import shutil
import time
from pathlib import Path
from typing import Dict, List, NamedTuple, Optional, Sequence, Tuple

import numpy as np

from semslam.eval.heldout import HeldoutFrame, HeldoutResult, cube_renderer, evaluate_heldout, heldout_indices
from semslam.keyframes.atlas import merged_root
from semslam.keyframes.cube import Cube
from semslam_app import runfolder
from semslam_app.meshes import load_mesh, merge_meshes, merged_map_mesh, submesh_in_map


def _fmt(value: Optional[float], spec: str) -> str:
    return "-" if value is None else format(value, spec)


def map_cubes(run: Path, log) -> Dict[int, List[Tuple[Cube, Path]]]:
    """Each map's subspaces ``(cube, folder)``, in folder order, from the ``worker.json`` of every
    subspace folder (the one place a subspace's geometry is read from); a folder without one is
    said in run.log and left out."""
    out: Dict[int, List[Tuple[Cube, Path]]] = {}
    for map_id, sub, folder in runfolder.subspace_folders(run):
        state = folder / runfolder.WORKER_STATE
        try:
            cube = Cube.from_dict(json.loads(state.read_text()))
        except (OSError, ValueError, KeyError, TypeError) as e:
            log(f"subspace {map_id}/{sub}: no usable {runfolder.WORKER_STATE} ({type(e).__name__}: {e}): left out")
            continue
        out.setdefault(map_id, []).append((cube, folder))
    return out


def merge_run_meshes(
    run: Path, cubes: Dict[int, List[Tuple[Cube, Path]]], log, export: bool = True,
    merged_into: Optional[Dict[int, int]] = None,
) -> Dict[str, object]:
    """Merge each map's sub-meshes into map-frame ``maps/<map>/mesh.ply`` (several maps) and the main
    map's (the one with the largest merged surface) into ``mesh.ply`` / ``mesh_semantic.ply``
    (``export`` False: in memory only). Maps a merge welded together (``merged_into``: absorbed map
    -> surviving map) are one map at the end: the absorbed map's networks were re-anchored into the
    survivor's frame, so their meshes join the survivor's in ``mesh.ply`` (each map's sub-meshes are
    cut by its own grid first: two maps' grids do not partition space together). Returns
    ``main_map`` (None without any sub-mesh), ``faces``, ``mesh`` (its merged mesh) and ``maps``
    (the maps in it)."""
    merged: Dict[int, Dict[str, object]] = {}
    parts_of: Dict[int, int] = {}
    for m, entries in sorted(cubes.items()):
        t0 = time.perf_counter()
        map_cubes_ = [c for c, _ in entries]
        for name in (runfolder.MESH, runfolder.MESH_SEMANTIC):
            parts = [(mesh, i) for i, (_, folder) in enumerate(entries)
                     if (mesh := load_mesh(folder / name)) is not None]
            if parts:
                merged.setdefault(m, {})[name] = merged_map_mesh(parts, map_cubes_)
                if name == runfolder.MESH:
                    parts_of[m] = len(parts)
        if runfolder.MESH in merged.get(m, {}):
            log(f"meshes: map {m}: {parts_of[m]} of {len(entries)} sub-meshes merged, "
                f"{len(merged[m][runfolder.MESH].faces)} faces, {time.perf_counter() - t0:.1f} s")
    if not merged:
        log("no sub-mesh to merge")
        return {"main_map": None}
    final = {m: merged_root(m, merged_into or {}) for m in merged}
    groups: Dict[int, List[int]] = {}
    for m in sorted(merged, key=lambda m: (m != final[m], m)):  # the surviving map first
        groups.setdefault(final[m], []).append(m)
    joined: Dict[int, Dict[str, object]] = {}
    for f, members in groups.items():
        for name in (runfolder.MESH, runfolder.MESH_SEMANTIC):
            parts = [merged[m][name] for m in members if name in merged[m]]
            if parts:
                joined.setdefault(f, {})[name] = merge_meshes(parts)
        if len(members) > 1:
            log(f"meshes: maps {', '.join(map(str, members))} were merged into map {f}: one mesh in map {f}'s frame")
    main = max(joined, key=lambda f: joined[f][runfolder.MESH].area if runfolder.MESH in joined[f] else 0.0)
    for m, d in merged.items() if export else ():
        for name, mesh in d.items():
            if len(merged) > 1:
                mesh.export(runfolder.map_dir(run, m) / name)
    for name, mesh in joined[main].items() if export else ():
        mesh.export(run / name)
    mesh = joined[main].get(runfolder.MESH)
    faces = len(mesh.faces) if mesh is not None else 0
    n_sub = sum(parts_of.get(m, 0) for m in groups[main])
    log(f"merged mesh of map {main}: {faces} faces from {n_sub} subspace(s)"
        + (f" of maps {', '.join(map(str, groups[main]))}" if len(groups[main]) > 1 else ""))
    return {"main_map": main, "faces": faces, "mesh": mesh, "maps": list(groups[main])}


def ate_block(per_map) -> Optional[Dict[str, float]]:
    """The ``ate`` block (cm) of per-map ATE results (``semslam_app.eval_cli.run_ate``: the figures
    ``semslam-eval`` prints), the maps' aligned errors pooled."""
    from semslam.eval.trajectory import pooled_stats

    if not per_map:
        return None
    s = pooled_stats(per_map)
    return {"rmse_cm": round(s.rmse * 100, 3), "mean_cm": round(s.mean * 100, 3), "max_cm": round(s.max * 100, 3),
            "frames": int(s.n), "maps_aligned": len(per_map)}


class HeldoutPlan(NamedTuple):
    """The frames the held-out evaluation renders (``pick``), each frame's ``rows[index] =
    (timestamp, map id)`` and the tracked poses ``pose_of[timestamp rounded to 1 us]``."""

    pick: List[int]
    rows: Dict[int, Tuple[float, int]]
    pose_of: Dict[float, np.ndarray]


def heldout_plan(rt, run: Path, n_frames: int, frames: Optional[Sequence[int]] = None) -> Optional[HeldoutPlan]:
    """Which of the ``n_frames`` the run's held-out evaluation renders (``runtime.heldout_*``), from
    its frames.txt and trajectory.txt; None when it renders none or the run tracked nothing.

    ``frames``: these frame indices instead (``semslam-eval RUN --map --frames``: several runs scored
    on the same views); a frame that is a keyframe of this run, was not tracked or is not in the
    sequence is a ``DatasetError`` naming it."""
    from semslam.errors import DatasetError
    from semslam.eval.trajectory import read_tum

    rows = runfolder.read_frames(run)
    est_p = run / runfolder.TRAJECTORY
    if (rt.heldout_max_frames == 0 and frames is None) or not rows or not est_p.is_file() \
            or est_p.stat().st_size == 0:
        return None
    est = read_tum(est_p)
    pose_of = {round(float(t), 6): T for t, T in zip(est.timestamps, est.poses)}
    tracked = [i for i, t, _, _, _ in rows if round(t, 6) in pose_of]
    kf = [i for i, _, _, _, is_kf in rows if is_kf]
    if frames is None:
        pick = heldout_indices(n_frames, kf, tracked, rt.heldout_every, rt.heldout_max_frames)
    else:
        pick = sorted({int(i) for i in frames})
        ok, kfs = set(tracked), set(kf)
        for i in pick:
            why = ("is not in the sequence" if not 0 <= i < n_frames else "is a keyframe: it trained the map"
                   if i in kfs else "was not tracked: it has no pose" if i not in ok else None)
            if why:
                raise DatasetError(f"held-out frame {i} of run '{run}' {why}")
    return HeldoutPlan(pick, {i: (t, m) for i, t, m, _, _ in rows}, pose_of)


def trained_networks(cubes: Dict[int, List[Tuple[Cube, Path]]]) -> Dict[int, List[Tuple[Cube, Path]]]:
    """Each map's ``(cube, checkpoint)`` of the subspaces that wrote a checkpoint."""
    return {m: [(c, f / runfolder.CHECKPOINT) for c, f in entries if (f / runfolder.CHECKPOINT).is_file()]
            for m, entries in cubes.items()}


class MapRenderers:
    """``renderers(frame)``: the ``cube_renderer`` of every network of the frame's map, each map's
    loaded when its first frame comes."""

    def __init__(self, cubes: Dict[int, List[Tuple[Cube, Path]]], nets: Dict[int, List[Tuple[Cube, Path]]],
                 device: str) -> None:
        self.cubes, self.nets, self.device = cubes, nets, device
        self._fns: Dict[int, list] = {}

    def __call__(self, fr: HeldoutFrame) -> list:
        from semslam.mapping.checkpoint import load_checkpoint

        if fr.map_id not in self._fns:
            all_cubes = [c for c, _ in self.cubes.get(fr.map_id, [])]
            self._fns[fr.map_id] = [
                cube_renderer(load_checkpoint(ck, device=self.device).mapper, cube, cubes=all_cubes)
                for cube, ck in self.nets.get(fr.map_id, [])]
        return self._fns[fr.map_id]


def _heldout_frames(seq, plan: HeldoutPlan):
    for i in plan.pick:
        t, m = plan.rows[i]
        f = seq[i]
        yield HeldoutFrame(index=i, map_id=m, T_world_cam=plan.pose_of[round(t, 6)], rgb=f.rgb, depth=f.depth,
                           semantic=f.semantic)


def _progress(log, total: int):
    """``on_frame`` of ``evaluate_heldout``: one run.log line per frame done."""
    t0 = time.perf_counter()
    done = [0]

    def on_frame(res: HeldoutResult) -> None:
        done[0] += 1
        log(f"held-out {done[0]}/{total} frames, {time.perf_counter() - t0:.0f} s")

    return on_frame


def heldout_depth_align(cfg) -> str:
    """How held-out depth is compared: ``scale`` (one least-squares factor) for a map learnt without
    depth or posed by a monocular tracker (nothing fixed its scale), else ``none``."""
    tr = cfg.tracking
    monocular = tr.backend == "orbslam3" and tr.orbslam3.monocular
    return "scale" if (not cfg.mapping.use_depth or monocular) else "none"


def heldout_block(cfg, run: Path, seq, log, cubes: Dict[int, List[Tuple[Cube, Path]]],
                  frames: Optional[Sequence[int]] = None) -> Optional[Dict[str, object]]:
    """Held-out frames rendered from the networks of their map (``semslam.eval.heldout``): each
    network renders only the pixels whose rays cross its grown cube, at the frame's tracked pose
    moved into its map's grid frame. ``frames``: these frames, not the run's own choice
    (``heldout_plan``)."""
    from semslam_app.labels import run_palette

    rt = cfg.runtime
    plan = heldout_plan(rt, run, len(seq), frames)
    if plan is None:
        return None
    nets = trained_networks(cubes)
    if not plan.pick or not any(nets.values()):
        return None
    block = evaluate_heldout(_heldout_frames(seq, plan), MapRenderers(cubes, nets, cfg.device), seq.intrinsics,
                             rt.heldout_scale, run_palette(seq, cfg.semantics), cfg.semantics.max_distance,
                             on_frame=_progress(log, len(plan.pick)),
                             # a map learnt without depth (or at a monocular tracker's scale): one
                             # least-squares scale of its rendered depth first
                             depth_align=heldout_depth_align(cfg))
    block["frame_indices"] = [int(i) for i in plan.pick]  # which views: runs of one sequence share them
    aligned = (f" after a scale fit (x{block['depth_scale']:.4f})"
               if block.get("depth_aligned") == "scale" and block.get("depth_scale") is not None else "")
    log(f"held-out: {block['frames']} frames at {block['resolution'][0]}x{block['resolution'][1]}: "
        f"depth L1 {_fmt(block['depth_l1_cm'], '.3f')} cm{aligned}, PSNR {_fmt(block['psnr_db'], '.2f')} dB"
        + (f", mIoU {_fmt(block['semantic']['miou'], '.1f')} %" if block["semantic"] else ""))
    return block


def mesh_block(seq, mesh, per_map, main_map, log, ref_pts=None) -> Optional[Dict[str, Optional[float]]]:
    """The ``mesh`` block: the main map's merged mesh against the observed part of the dataset's
    exact mesh (None without one), moved into the dataset's frame by the alignment of that map's
    trajectory to the reference (a SLAM map lives in the tracker's frame). ``ref_pts``: that
    observed part already sampled (``dataset_reference_points``), else sampled here."""
    from semslam.eval.mesh import dataset_mesh_scores, scores_against

    if getattr(seq, "mesh_path", None) is None or mesh is None:
        return None
    if not per_map or main_map not in per_map:
        log(f"mesh metrics skipped: map {main_map} has no trajectory alignment to the reference")
        return None
    t0 = time.perf_counter()
    aligned = mesh.copy()
    aligned.vertices = per_map[main_map].alignment.apply_points(mesh.vertices)
    scores = dataset_mesh_scores(aligned, seq) if ref_pts is None else scores_against(aligned, ref_pts)
    if scores is not None:
        log(f"mesh: accuracy {_fmt(scores['accuracy_cm'], '.2f')} cm, completion ratio "
            f"{_fmt(scores['completion_ratio'], '.3f')}, {time.perf_counter() - t0:.0f} s")
    return scores


def seams_block(seq, entries: List[Tuple[Cube, Path]], per_map, main_map, merged: Dict[str, Optional[float]],
                log, ref_pts=None) -> Optional[Dict[str, object]]:
    """How the main map's sub-meshes join (``semslam-eval RUN --map``): each network's mesh against
    the observed exact mesh, whole (its grown cube) and cut to what its cube owns, beside the merged
    mesh's scores ``merged`` (the mesh block): ``seam_cm``, the merged accuracy less the mean of the
    owned parts' (what merging adds: a double surface, a torn one at a cube face), and
    ``margin_cm``, the mean of the whole meshes' less that of the owned parts (what the margins that
    merging cuts away would have added). None without an exact mesh, an alignment or sub-meshes."""
    from semslam.eval.mesh import dataset_reference_points, scores_against

    if getattr(seq, "mesh_path", None) is None or not per_map or main_map not in per_map:
        return None
    cubes = [c for c, _ in entries]
    parts = [(i, mesh) for i, (_, folder) in enumerate(entries)
             if (mesh := load_mesh(folder / runfolder.MESH)) is not None]
    if not parts:
        return None
    ref = dataset_reference_points(seq) if ref_pts is None else ref_pts
    if ref is None:
        return None
    align = per_map[main_map].alignment

    def score(mesh_map) -> Dict[str, Optional[float]]:
        aligned = mesh_map.copy()
        aligned.vertices = align.apply_points(np.asarray(mesh_map.vertices))
        return scores_against(aligned, ref)

    subs: Dict[str, Dict[str, object]] = {}
    for i, local in parts:
        whole = local.copy()
        whole.vertices = cubes[i].local_to_map(np.asarray(local.vertices))
        owned = submesh_in_map(local, cubes, i)
        subs[cubes[i].id] = {"whole": score(whole), "owned": score(owned), "faces_owned": len(owned.faces)}
        log(f"seams: {cubes[i].id}: accuracy {_fmt(subs[cubes[i].id]['whole']['accuracy_cm'], '.2f')} cm whole, "
            f"{_fmt(subs[cubes[i].id]['owned']['accuracy_cm'], '.2f')} cm owned")
    def mean_of(part: str) -> Optional[float]:
        acc = [v[part]["accuracy_cm"] for v in subs.values() if v[part]["accuracy_cm"] is not None]
        return float(np.mean(acc)) if acc else None

    owned, whole, acc = mean_of("owned"), mean_of("whole"), merged.get("accuracy_cm")
    log(f"seams: merged accuracy {_fmt(acc, '.2f')} cm; mean of the networks' {_fmt(owned, '.2f')} cm owned, "
        f"{_fmt(whole, '.2f')} cm whole")
    return {"subspaces": subs, "merged_accuracy_cm": acc, "mean_owned_accuracy_cm": owned,
            "mean_whole_accuracy_cm": whole,
            "seam_cm": None if acc is None or owned is None else acc - owned,
            "margin_cm": None if whole is None or owned is None else whole - owned}


def scale_block(cfg, tracker_summary: dict) -> Optional[Dict[str, object]]:
    """``run.scale`` of a monocular or depth-free run (None otherwise: metric RGB-D tracking): the
    scale its map was built at, ``source`` and ``value`` (metres per tracker unit) of its first
    map, and ``maps`` (each map's, from the tracker's summary: ``semslam.tracking.scale``). A
    reference-pose run is metric (``reference poses``, 1)."""
    tr = cfg.tracking
    monocular = tr.backend == "orbslam3" and tr.orbslam3.monocular
    if not monocular and cfg.mapping.use_depth:
        return None
    if not monocular:
        return {"source": "reference poses" if tr.backend == "gt" else "rgbd tracker", "value": 1.0}
    maps = list(tracker_summary.get("scale") or [])
    first = maps[0] if maps else {"source": "unknown", "value": None}
    return {"source": first.get("source"), "value": first.get("value"), "maps": maps,
            "evaluated": "ATE and mesh after a Sim(3) alignment, held-out depth after a scale fit"}


def workers_block(summaries: Dict[str, dict]) -> Dict[str, Dict[str, object]]:
    """``{role: {keyframes, iterations, train_s, lr}}`` of the mapper workers' final summaries (the
    keys each summary has; ``lr``: the rate of the last iteration, a number)."""
    keys = ("keyframes", "iterations", "train_s", "lr")

    def kept(k, v) -> bool:  # a worker that never trained has no rate (NaN is not JSON)
        return k != "lr" or (isinstance(v, (int, float)) and math.isfinite(v))

    return {role: {k: s[k] for k in keys if k in s and kept(k, s[k])} for role, s in sorted(summaries.items())
            if role.startswith("mapper") and isinstance(s, dict)}


def rescore_map(run: Path, per_map, log, frames: Optional[Sequence[int]] = None,
                mesh: bool = True) -> Dict[str, object]:
    """The ``heldout`` and ``mesh`` blocks of a finished run, computed again from its folder (its
    config, checkpoints and sub-meshes; nothing in it is written): ``semslam-eval RUN --map``.
    ``per_map``: the run's per-map ATE (``semslam_app.eval_cli.run_ate``); ``frames``: the held-out
    frames to render instead of the run's own; ``mesh=False``: the held-out block alone."""
    from semslam.config.loader import load_config
    from semslam_app.cli import open_configured_dataset

    run = Path(run)
    cfg = load_config(run / runfolder.CONFIG)
    seq = open_configured_dataset(cfg)
    cubes = map_cubes(run, log)
    out: Dict[str, object] = {}
    h = heldout_block(cfg, run, seq, log, cubes, frames)
    if h is not None:
        out["heldout"] = h
    if not mesh:
        return out
    meshes = merge_run_meshes(run, cubes, log, export=False, merged_into=runfolder.read_merges(run))
    # the observed part of the exact mesh, sampled once for the mesh block and the seams
    from semslam.eval.mesh import dataset_reference_points

    ref = dataset_reference_points(seq) if meshes.get("mesh") is not None else None
    m = mesh_block(seq, meshes.get("mesh"), per_map, meshes.get("main_map"), log, ref_pts=ref)
    if m is not None:
        out["mesh"] = m
    seams = None if m is None else seams_block(seq, cubes.get(meshes.get("main_map"), []), per_map,
                                                meshes.get("main_map"), m, log, ref_pts=ref)
    if seams is not None:
        out["seams"] = seams
    return out


def finalize_run(cfg, run: Path, result, log, evaluate: bool = True, seq=None) -> dict:
    """Write what the processes could not: the trajectory fallback, merged meshes, metrics.json.
    ``seq``: the run's dataset, already opened (opened again when not given)."""
    from semslam.errors import DatasetError
    from semslam_app.cli import open_configured_dataset
    from semslam_app.eval_cli import run_ate

    run = Path(run)
    traj = run / runfolder.TRAJECTORY
    online = run / runfolder.TRAJECTORY_ONLINE
    if not traj.is_file() and online.is_file():
        shutil.copyfile(online, traj)  # the tracker died before its final poses: the online ones are all there is
        log("trajectory.txt: the tracker ended early; written from trajectory_online.txt")
    trk = result.summaries.get("tracker", {})
    cubes = map_cubes(run, log)
    meshes = merge_run_meshes(run, cubes, log, merged_into=runfolder.read_merges(run))
    frames = runfolder.read_frames(run)
    n_frames = int(trk.get("frames", len(frames)))
    tracked = int(trk.get("tracked", sum(1 for r in frames if r[3] == "ok")))
    keyframes = int(trk.get("keyframes", sum(1 for r in frames if r[4])))
    maps = int(trk.get("maps", len({r[2] for r in frames}) or 1))
    subspaces = [(m, s) for m, s, f in runfolder.subspace_folders(run) if (f / runfolder.CHECKPOINT).is_file()]
    metrics: Dict[str, object] = {"run": runfolder.run_block(
        frames=n_frames, tracked=tracked, keyframes=keyframes, maps=maps, subspaces=len(subspaces),
        restarts=result.restarts, wall_s=result.wall_s, map_mb=runfolder.map_megabytes(run))}
    metrics["run"]["interrupted"] = bool(result.interrupted)
    # monocular: frames before the map existed, given a pose afterwards by PnP (trajectory.txt has them)
    metrics["run"]["localized"] = int(trk.get("localized", 0))
    src = result.summaries.get("source", {})
    # realtime: frames the tracker missed (overwritten in the ring); any pace: frames that failed to load
    metrics["run"]["dropped_frames"] = int(trk.get("dropped", 0))
    metrics["run"]["failed_frames"] = int(src.get("failed_frames", 0))
    metrics["run"]["loop_closures"] = int(trk.get("loop_closures", 0))
    # maps: left at the end (a merged map counts once); maps_started: every map the tracker began
    metrics["run"]["maps_started"] = int(trk.get("maps_started", maps))
    metrics["run"]["merges"] = int(trk.get("merges", 0))
    if "track_ms_per_frame" in trk:
        metrics["run"]["track_ms_per_frame"] = float(trk["track_ms_per_frame"])
    metrics["run"]["workers"] = workers_block(result.summaries)
    scale = scale_block(cfg, trk)
    if scale is not None:
        metrics["run"]["scale"] = scale
    if result.error:
        metrics["run"]["error"] = result.error
    per_map = {}
    try:
        per_map = run_ate(run)
        a = ate_block(per_map)
        if a is not None:
            metrics["ate"] = a
    except DatasetError as e:  # no trajectory or reference: no ATE, said once
        log(f"ATE not computed: {e}")
    except Exception as e:  # a metric must never cost the run folder
        log(f"ATE not computed: {type(e).__name__}: {e}")
    if evaluate and not result.interrupted and not result.error:
        try:
            seq = seq if seq is not None else open_configured_dataset(cfg)
        except Exception as e:
            log(f"evaluation skipped: the dataset did not open: {type(e).__name__}: {e}")
            seq = None
        steps = (("heldout", lambda: heldout_block(cfg, run, seq, log, cubes)),
                 ("mesh", lambda: mesh_block(seq, meshes.get("mesh"), per_map, meshes.get("main_map"), log)))
        for key, step in steps if seq is not None else ():
            try:
                block = step()
                if block is not None:
                    metrics[key] = block
            except KeyboardInterrupt:  # SIGINT/SIGTERM while evaluating: the rest of the folder still gets written
                log(f"{key} evaluation interrupted: skipped")
                metrics["run"]["interrupted"] = True
                break
            except Exception as e:  # one metric failing keeps the others
                log(f"{key} evaluation failed: {type(e).__name__}: {e}")
    if meshes.get("main_map") is not None:
        metrics["run"]["mesh_faces"] = meshes["faces"]
    runfolder.write_json_atomic(run / runfolder.METRICS, metrics)
    return metrics
