"""Finishing the run folder after the processes stopped: merged meshes, ATE, held-out metrics,
metrics.json. Runs in the orchestrator's process; every step copes with what a failed or
interrupted run left (missing files are skipped and said in run.log, never a crash)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Dict, List, Optional, Tuple

import numpy as np

from semslam.keyframes.subspace import parse_key_id, subspace_center
from semslam_app import runfolder
from semslam_app.heldout import HeldoutFrame, clip_to_cube, evaluate_heldout, heldout_indices
from semslam_app.meshes import global_submesh, load_mesh, merge_meshes


def merge_run_meshes(run: Path, size: float, log) -> Dict[str, object]:
    """Merge each map's sub-meshes into global ``maps/<map>/mesh.ply`` (several maps) and the main
    map's (the one with the largest merged surface) into ``mesh.ply`` / ``mesh_semantic.ply``."""
    by_map: Dict[int, Dict[str, list]] = {}
    for map_id, sub, folder in runfolder.subspace_folders(run):
        try:
            key = parse_key_id(sub)
        except ValueError:
            continue
        state = folder / "worker.json"
        c = subspace_center(key, size)
        if state.is_file():
            c = np.asarray(json.loads(state.read_text()).get("center", c), dtype=np.float64)
        for name in (runfolder.MESH, runfolder.MESH_SEMANTIC):
            m = load_mesh(folder / name)
            if m is not None:
                by_map.setdefault(map_id, {}).setdefault(name, []).append(global_submesh(m, c, key, size))
    merged = {m: {n: merge_meshes(parts) for n, parts in d.items()} for m, d in by_map.items()}
    if not merged:
        log("no sub-mesh to merge")
        return {"main_map": None}
    main = max(merged, key=lambda m: merged[m].get(runfolder.MESH).area if runfolder.MESH in merged[m] else 0.0)
    for m, d in merged.items():
        for name, mesh in d.items():
            if len(merged) > 1:
                mesh.export(run / "maps" / str(m) / name)
            if m == main:
                mesh.export(run / name)
    faces = len(merged[main][runfolder.MESH].faces) if runfolder.MESH in merged[main] else 0
    log(f"merged mesh of map {main}: {faces} faces from {len(by_map[main].get(runfolder.MESH, []))} subspace(s)")
    return {"main_map": main, "faces": faces}


def ate_block(run: Path) -> Optional[Dict[str, float]]:
    """ATE of trajectory.txt against reference.txt, each map aligned on its own (SE3), in cm."""
    from semslam.eval.trajectory import ErrorStats, Trajectory, ate, read_tum

    ref_p, est_p = run / runfolder.REFERENCE, run / runfolder.TRAJECTORY
    if not ref_p.is_file() or not est_p.is_file() or est_p.stat().st_size == 0:
        return None
    ref, est = read_tum(ref_p), read_tum(est_p)
    frames = runfolder.read_frames(run)
    map_of = {round(t, 6): m for _, t, m, _, _ in frames}
    maps = np.array([map_of.get(round(float(t), 6), 0) for t in est.timestamps])
    errors = []
    for m in sorted(set(maps.tolist())):
        idx = np.flatnonzero(maps == m)
        if len(idx) < 3:
            continue
        errors.append(ate(ref, est.subset(idx), align="se3").errors)
    if not errors:
        return None
    s = ErrorStats.of(np.concatenate(errors))
    return {"rmse_cm": round(s.rmse * 100, 3), "mean_cm": round(s.mean * 100, 3), "max_cm": round(s.max * 100, 3),
            "frames": int(s.n), "maps_aligned": len(errors)}


def heldout_block(cfg, run: Path, seq, log) -> Optional[Dict[str, object]]:
    """Held-out frames rendered from the networks their frustum touches (see ``semslam_app.heldout``)."""
    from semslam.eval.trajectory import read_tum
    from semslam.keyframes.frustum import frustum_subspaces
    from semslam.mapping.checkpoint import load_checkpoint
    from semslam_app.labels import run_palette

    rt = cfg.runtime
    frames = runfolder.read_frames(run)
    est_p = run / runfolder.TRAJECTORY
    if rt.heldout_max_frames == 0 or not frames or not est_p.is_file() or est_p.stat().st_size == 0:
        return None
    est = read_tum(est_p)
    pose_of = {round(float(t), 6): T for t, T in zip(est.timestamps, est.poses)}
    tracked = [i for i, t, _, _, _ in frames if round(t, 6) in pose_of]
    kf = [i for i, _, _, _, is_kf in frames if is_kf]
    pick = heldout_indices(len(seq), kf, tracked, rt.heldout_every, rt.heldout_max_frames)
    row = {i: (t, m) for i, t, m, _, _ in frames}
    ckpts = {(m, s): f / runfolder.CHECKPOINT for m, s, f in runfolder.subspace_folders(run)
             if (f / runfolder.CHECKPOINT).is_file()}
    if not pick or not ckpts:
        return None
    kcfg = cfg.keyframes
    mappers: Dict[Tuple[int, str], object] = {}
    size = kcfg.subspace_size
    origins, cubes = {}, {}
    for wk, ck in ckpts.items():
        state = ck.parent / "worker.json"
        c = subspace_center(parse_key_id(wk[1]), size)
        if state.is_file():
            c = np.asarray(json.loads(state.read_text()).get("center", c), dtype=np.float64)
        origins[wk] = c - subspace_center(parse_key_id(wk[1]), size)
        # the network answers for its cube grown by the keyframe margin (world frame of its map)
        half = 0.5 * size + kcfg.margin
        cubes[wk] = (c - half, c + half)

    def _touches(fr: HeldoutFrame, wk) -> bool:
        T = np.array(fr.T_world_cam, dtype=np.float64)
        T[:3, 3] -= origins[wk]  # into the grid frame of that subspace's map
        keys = frustum_subspaces(None, T, seq.intrinsics, size=size, near=kcfg.near, far=kcfg.far, stride=kcfg.stride)
        return parse_key_id(wk[1]) in keys

    def renderers(fr: HeldoutFrame):
        fns = []
        for wk in sorted(ckpts):
            if wk[0] != fr.map_id or not _touches(fr, wk):
                continue
            if wk not in mappers:
                mappers[wk] = load_checkpoint(ckpts[wk], device=cfg.device).mapper
            mapper = mappers[wk]
            lo, hi = cubes[wk]
            fns.append(lambda T, intr, _m=mapper, _lo=lo, _hi=hi: clip_to_cube(
                _m.render(T, intr, normals=False, uint8=False), T, intr, _lo, _hi))
        return fns

    hf: List[HeldoutFrame] = []
    for i in pick:
        t, m = row[i]
        f = seq[i]
        hf.append(HeldoutFrame(index=i, map_id=m, T_world_cam=pose_of[round(t, 6)], rgb=f.rgb, depth=f.depth,
                               semantic=f.semantic))
    palette = run_palette(seq)
    block = evaluate_heldout(hf, renderers, seq.intrinsics, rt.heldout_scale, palette)
    log(f"held-out: {block['frames']} frames at {block['resolution'][0]}x{block['resolution'][1]}: "
        f"depth L1 {block['depth_l1_cm']} cm, PSNR {block['psnr_db']} dB")
    return block


def finalize_run(cfg, run: Path, result, log, evaluate: bool = True, seq=None) -> dict:
    """Write what the processes could not: the trajectory fallback, merged meshes, metrics.json.
    ``seq``: the run's dataset, already opened (opened again when not given)."""
    from semslam_app.cli import open_configured_dataset

    run = Path(run)
    traj = run / runfolder.TRAJECTORY
    online = run / runfolder.TRAJECTORY_ONLINE
    if not traj.is_file() and online.is_file():
        shutil.copyfile(online, traj)  # the tracker died before its final poses: the online ones are all there is
        log("trajectory.txt: the tracker ended early; written from trajectory_online.txt")
    meshes = merge_run_meshes(run, cfg.keyframes.subspace_size, log)
    trk = result.summaries.get("tracker", {})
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
    src = result.summaries.get("source", {})
    # realtime: frames the tracker missed (overwritten in the ring); any pace: frames that failed to load
    metrics["run"]["dropped_frames"] = int(trk.get("dropped", 0))
    metrics["run"]["failed_frames"] = int(src.get("failed_frames", 0))
    metrics["run"]["loop_closures"] = int(trk.get("loop_closures", 0))
    if "track_ms_per_frame" in trk:
        metrics["run"]["track_ms_per_frame"] = float(trk["track_ms_per_frame"])
    if result.error:
        metrics["run"]["error"] = result.error
    try:
        a = ate_block(run)
        if a is not None:
            metrics["ate"] = a
    except Exception as e:  # a metric must never cost the run folder
        log(f"ATE not computed: {e}")
    if evaluate and not result.interrupted and not result.error:
        try:
            seq = seq if seq is not None else open_configured_dataset(cfg)
            h = heldout_block(cfg, run, seq, log)
            if h is not None:
                metrics["heldout"] = h
        except KeyboardInterrupt:  # SIGINT/SIGTERM while evaluating: the rest of the folder still gets written
            log("held-out evaluation interrupted: skipped")
            metrics["run"]["interrupted"] = True
        except Exception as e:
            log(f"held-out evaluation failed: {type(e).__name__}: {e}")
    if meshes.get("main_map") is not None:
        metrics["run"]["mesh_faces"] = meshes["faces"]
    runfolder.write_json_atomic(run / runfolder.METRICS, metrics)
    return metrics
