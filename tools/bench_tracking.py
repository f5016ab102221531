#!/usr/bin/env python
"""Tracking speed and accuracy: the bare ORB-SLAM3 tracker, then the full app, on the same frames.

  python tools/bench_tracking.py [--dataset ../shared/data/7scenes-redkitchen --format 7scenes]
                                 [--vocabulary PATH] [--json PATH] [--no-app] [--repeat N]
                                 [--no-preload] [--app-set SECTION.KEY=VALUE ...]
                                 [--tracker-set KEY=VALUE ...] [--pace-s S]

Bare: every frame is loaded into memory first, then ``OrbSlam3Tracker.track`` runs on each (the
binding call plus semslam's bookkeeping; the binding call alone is reported as
``binding_ms_per_frame``); ATE of the final trajectory against the reference (SE3, or Sim3 with
``--monocular``), and of the poses as each frame got them (``ate_online_rmse_m``: a loop
correction moves the final ones). ``--tracker-set`` overrides ``tracking.orbslam3`` keys in both
runs (e.g. ``loop_correction=apply``); ``--pace-s`` waits that long after each bare frame, as the app's
lossless mode waits for mapping (ORB-SLAM3's local mapping then keeps up: more keyframes).
App: ``semslam-app --realtime --preload --tracker orbslam3`` on the same frames,
mapping on with its default budget. ``--preload`` decodes the frames before playback, as the bare
run does and as a camera hands them over (``--no-preload`` plays them from disk); ``--app-set``
passes config overrides, e.g. ``runtime.realtime_mapping=yield``. The run folder's metrics.json
gives the tracker's time per frame and the frames it dropped (``run.track_ms_per_frame``,
``run.dropped_frames``). JSON keys: ``bare_ms_per_frame``, ``app_ms_per_frame``, ``ratio``
(bare / app), ``app_dropped_frames``, plus the ATEs and frame counts.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Dict, Optional, Sequence

import numpy as np

REPO = Path(__file__).resolve().parents[1]
DEFAULT_DATA = REPO.parent / "shared" / "data" / "7scenes-redkitchen"


def bare_run(dataset: str, fmt: Optional[str], vocabulary: Optional[str], monocular: bool, max_frames: Optional[int],
             depth_sparsity: float = 0.0, tracker_set: Sequence[str] = (), pace_s: float = 0.0) -> Dict[str, Any]:
    """Run the tracker in this process on preloaded frames; timings and ATE (final and online)."""
    from semslam.config.loader import parse_overrides
    from semslam.config.typed import from_dict
    from semslam.data.registry import open_dataset
    from semslam.eval.trajectory import Trajectory, ate, from_tracker
    from semslam.tracking.base import MapEventKind
    from semslam.tracking.config import OrbSlam3Config
    from semslam.tracking.orbslam3 import OrbSlam3Tracker

    opts = {"max_frames": max_frames} if max_frames else {}
    if depth_sparsity:
        opts["depth_sparsity"] = depth_sparsity
    seq = open_dataset(dataset, format=fmt, **opts)
    frames = list(seq)
    with tempfile.TemporaryDirectory() as work:
        cfg = from_dict(OrbSlam3Config, {"vocabulary": vocabulary, "monocular": monocular,
                                         **dict(parse_overrides(tracker_set))}, prefix="tracking.orbslam3")
        trk = OrbSlam3Tracker(seq.intrinsics, cfg, work_dir=work, fps=seq.fps)
        online: Dict[float, np.ndarray] = {}  # timestamp -> T_world_cam as the frame got it
        binding_s = 0.0
        total_s = 0.0
        tracked = 0
        loops, maps, keyframes = [], set(), 0
        # time the binding call alone by wrapping it
        system = trk._system
        name = "process_mono_enhanced" if monocular else "process_rgbd_enhanced"
        inner = getattr(system, name)

        class _Timed:
            def __getattr__(self, a):
                return getattr(system, a)

        timed = _Timed()

        def call(*a):
            nonlocal binding_s
            t = time.perf_counter()
            r = inner(*a)
            binding_s += time.perf_counter() - t
            return r

        setattr(timed, name, call)
        trk._system = timed
        for f in frames:
            t = time.perf_counter()
            out = trk.track(f)
            total_s += time.perf_counter() - t
            if out.T_world_cam is not None:
                online[out.timestamp] = out.T_world_cam
            if pace_s:
                time.sleep(pace_s)
            tracked += out.tracked
            keyframes += out.is_keyframe
            maps.add(out.map_id)
            loops += [e.detail for e in out.events if e.kind == MapEventKind.LOOP_CLOSURE]
        trk._system = system
        settled = trk.finish()  # a loop closed in the last frames lands after them
        if settled is not None:
            loops += [e.detail for e in settled.events if e.kind == MapEventKind.LOOP_CLOSURE]
        traj = trk.trajectory()
        localized = int(getattr(trk, "localized", 0))
        trk.close()
    res: Dict[str, Any] = {
        "frames": len(frames), "tracked": tracked, "keyframes": keyframes, "maps": len(maps),
        # monocular: untracked frames given a pose afterwards (PnP); the trajectory holds both kinds
        "localized": localized, "trajectory_frames": len(traj),
        "loop_closures": len(loops), "loop_details": loops,
        "bare_ms_per_frame": 1000 * total_s / len(frames), "binding_ms_per_frame": 1000 * binding_s / len(frames),
    }
    ref = seq.reference_poses()
    if ref is not None and traj:
        ref_traj = Trajectory(np.array([f.timestamp for f in frames]), ref)
        main_map = max(maps, key=lambda m: sum(1 for _, _, mm in traj if mm == m))
        r = ate(ref_traj, from_tracker(traj, main_map), align="sim3" if monocular else "se3")
        res.update(ate_rmse_m=r.stats.rmse, ate_max_m=r.stats.max, ate_poses=r.stats.n, ate_map=main_map)
        on = [(t, T, main_map) for t, T, m in traj if m == main_map and t in online]
        if len(on) >= 3:
            r_on = ate(ref_traj, from_tracker([(t, online[t], m) for t, _, m in on]),
                       align="sim3" if monocular else "se3")
            res["ate_online_rmse_m"] = r_on.stats.rmse
    return res


def app_run(dataset: str, fmt: Optional[str], vocabulary: Optional[str], max_frames: Optional[int], out: Path,
            timeout_s: float = 900.0, preload: bool = True, overrides: Optional[list] = None) -> Dict[str, Any]:
    """Run ``semslam-app --realtime [--preload] --tracker orbslam3`` and read its metrics.json."""
    cmd = [sys.executable, "-m", "semslam_app", "--dataset", dataset, "--tracker", "orbslam3", "--realtime",
           "--viewer", "none", "--output", str(out)] + (["--preload"] if preload else [])
    for o in overrides or []:
        cmd += ["--set", o]
    if fmt:
        cmd += ["--format", fmt]
    if max_frames:
        cmd += ["--max-frames", str(max_frames)]
    if vocabulary:
        cmd += ["--set", f"tracking.orbslam3.vocabulary={vocabulary}"]
    t = time.time()
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s)
    except subprocess.TimeoutExpired:
        return {"app_command": " ".join(cmd), "app_error": f"the app did not finish within {timeout_s:.0f} s"}
    res: Dict[str, Any] = {
        "app_command": " ".join(cmd),
        "app_returncode": proc.returncode,
        "app_wall_s": time.time() - t,
    }
    if proc.returncode != 0:
        res["app_error"] = (proc.stderr.strip().splitlines() or ["(no output)"])[-1]
        return res
    from semslam_app import runfolder

    metrics_path = out / runfolder.METRICS
    metrics = json.loads(metrics_path.read_text()) if metrics_path.is_file() else {}
    run = metrics.get("run", {})
    res["app_ms_per_frame"] = run.get("track_ms_per_frame")
    res["app_dropped_frames"] = run.get("dropped_frames")
    res["app_frames"] = run.get("frames")
    res["app_tracked"] = run.get("tracked")
    res["app_loop_closures"] = run.get("loop_closures")
    if (out / runfolder.REFERENCE).is_file() and (out / runfolder.TRAJECTORY).is_file():
        from semslam_app.eval_cli import evaluate_run

        rows, _ = evaluate_run(out)
        res["app_ate_rmse_m"] = rows[0].ate.rmse
    return res


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataset", default=str(DEFAULT_DATA))
    ap.add_argument("--format", default=None, help="loader of a dataset folder (default: 7scenes for the default data)")
    ap.add_argument("--vocabulary", default=None, help="vocabulary (default: the shipped one)")
    ap.add_argument("--monocular", action="store_true")
    ap.add_argument("--max-frames", type=int, default=None)
    ap.add_argument("--depth-sparsity", type=float, default=0.0)
    ap.add_argument("--repeat", type=int, default=1, help="bare runs (ORB-SLAM3 is multi-threaded: results vary)")
    ap.add_argument("--no-app", action="store_true", help="bare tracker only")
    ap.add_argument("--app-set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                    help="config override for the app run, e.g. runtime.realtime_mapping=yield (repeatable)")
    ap.add_argument("--tracker-set", action="append", default=[], metavar="KEY=VALUE",
                    help="tracking.orbslam3 override for both runs, e.g. loop_correction=apply (repeatable)")
    ap.add_argument("--pace-s", type=float, default=0.0, help="seconds to wait after each bare frame (default 0)")
    ap.add_argument("--no-preload", action="store_true", help="the app reads and decodes each frame as it plays it")
    ap.add_argument("--app-timeout", type=float, default=900.0, help="seconds the app may take (default 900)")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    fmt = args.format or ("7scenes" if Path(args.dataset) == DEFAULT_DATA else None)
    if Path(args.dataset) == DEFAULT_DATA and not DEFAULT_DATA.is_dir():
        print(f"bench_tracking: error: {DEFAULT_DATA} is absent", file=sys.stderr)
        return 2
    from semslam.errors import SemslamError

    try:
        runs = [bare_run(args.dataset, fmt, args.vocabulary, args.monocular, args.max_frames, args.depth_sparsity,
                         args.tracker_set, args.pace_s)
                for _ in range(args.repeat)]
        res: Dict[str, Any] = {"dataset": args.dataset, "runs": runs}
        res["bare_ms_per_frame"] = float(np.median([r["bare_ms_per_frame"] for r in runs]))
        res["binding_ms_per_frame"] = float(np.median([r["binding_ms_per_frame"] for r in runs]))
        if all("ate_rmse_m" in r for r in runs):
            res["ate_rmse_m"] = float(np.median([r["ate_rmse_m"] for r in runs]))
        res["app_ms_per_frame"] = None
        res["ratio"] = None
        res["app_dropped_frames"] = None
        if not args.no_app:
            with tempfile.TemporaryDirectory() as tmp:
                res.update(
                    app_run(
                        args.dataset,
                        fmt,
                        args.vocabulary,
                        args.max_frames,
                        Path(tmp) / "run",
                        args.app_timeout,
                        preload=not args.no_preload,
                        overrides=args.app_set + [f"tracking.orbslam3.{o}" for o in args.tracker_set],
                    )
                )
                res["app_preload"] = not args.no_preload
            if res.get("app_ms_per_frame"):
                res["ratio"] = res["bare_ms_per_frame"] / float(res["app_ms_per_frame"])
    except SemslamError as e:
        print(f"bench_tracking: error: {e}", file=sys.stderr)
        return 2
    for r in runs:
        late = (f" (+{r['localized']} localised afterwards: {r['trajectory_frames']} in the trajectory)"
                if r["localized"] else "")
        print(f"bare: {r['frames']} frames, {r['tracked']} tracked{late}, {r['keyframes']} keyframes, "
              f"{r['maps']} map(s), {r['loop_closures']} loop closure(s), {r['bare_ms_per_frame']:.1f} ms/frame "
              f"(binding {r['binding_ms_per_frame']:.1f}), ATE {r.get('ate_rmse_m', float('nan')) * 100:.2f} cm "
              f"(online {r.get('ate_online_rmse_m', float('nan')) * 100:.2f} cm)")
    if not args.no_app:
        if res.get("app_ms_per_frame") is not None:
            print(f"app: {res['app_ms_per_frame']:.1f} ms/frame, ratio bare/app {res['ratio']:.3f}, "
                  f"dropped {res['app_dropped_frames']}")
        else:
            print(f"app: no tracker timing ({res.get('app_error', 'metrics.json lacks track_ms_per_frame')})")
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=2, default=float) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
