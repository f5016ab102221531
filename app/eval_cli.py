"""``semslam-eval RUN_FOLDER``: trajectory errors of a run, as a table, and a top-view plot.

Reads ``trajectory.txt`` (final per-frame poses) and, where present, ``keyframes.txt``,
``trajectory_online.txt`` and ``frames.txt`` (per-frame map ids) of the run folder, and the reference
``reference.txt`` (or ``--reference PATH``, a TUM file). Each Atlas map has its own frame, so each is
aligned to the reference on its own; ``all`` pools their aligned errors. Alignment is SE3, or Sim3
when the run was monocular (``tracking.orbslam3.monocular`` in the run's config.yaml) or ``--align
sim3``. Writes ``trajectory.png`` beside the run (``--plot`` elsewhere) and, with ``--json``, the
figures as JSON. Errors are one line ``semslam-eval: error: ...`` with exit status 2.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, List, Optional

import numpy as np

from semslam.errors import DatasetError, SemslamError
from semslam.eval.trajectory import (
    AteResult,
    ErrorStats,
    Trajectory,
    ate,
    ate_per_map,
    map_ids_at,
    pooled_stats,
    read_tum,
    rpe,
)
from semslam.keyframes.atlas import merged_root
from semslam_app import runfolder

PROG = "semslam-eval"


@dataclass
class Row:
    """One line of the table."""

    name: str
    frames: int
    reference: int
    align: str
    ate: ErrorStats
    rpe_t: Optional[ErrorStats]
    rpe_r: Optional[ErrorStats]
    scale: float


def map_ids(run: Path, traj: Trajectory) -> np.ndarray:
    """Map id ``(N,)`` of each pose of ``traj``: the nearest-in-time frame's in frames.txt (all 0 without
    it), as it is at the end: a map a merge absorbed is the surviving map (merges.json), whose frame
    trajectory.txt holds its poses in."""
    rows = runfolder.read_frames(run)
    merged_into = runfolder.read_merges(run)
    maps = np.array([merged_root(r[2], merged_into) for r in rows], dtype=np.int64)
    return map_ids_at(traj.timestamps, np.array([r[1] for r in rows]), maps)


def _monocular(run: Path) -> bool:
    cfg = run / runfolder.CONFIG
    if not cfg.is_file():
        return False
    import yaml

    try:
        data = yaml.safe_load(cfg.read_text()) or {}
    except yaml.YAMLError:
        return False
    tr = (data.get("tracking") or {}) if isinstance(data, dict) else {}
    return bool(tr.get("backend") == "orbslam3" and (tr.get("orbslam3") or {}).get("monocular", False))


@dataclass
class RunTrajectories:
    """A run's ``reference`` and final ``estimate``, the map id of each estimated pose ``maps: (N,)``
    and the alignment its trajectories are evaluated with."""

    reference: Trajectory
    estimate: Trajectory
    maps: np.ndarray
    align: str


def load_run(run: Path, reference: Optional[Path] = None, align: Optional[str] = None) -> RunTrajectories:
    """Read a run folder's trajectories (``DatasetError`` when one is missing or unreadable)."""
    run = Path(run)
    if not run.is_dir():
        raise DatasetError(f"run folder '{run}' does not exist")
    traj_path = run / runfolder.TRAJECTORY
    if not traj_path.is_file():
        raise DatasetError(f"run folder '{run}' has no {runfolder.TRAJECTORY}")
    ref_path = Path(reference) if reference is not None else run / runfolder.REFERENCE
    if not ref_path.is_file():
        raise DatasetError(f"reference trajectory '{ref_path}' does not exist (give --reference PATH)")
    est = read_tum(traj_path)
    return RunTrajectories(read_tum(ref_path), est, map_ids(run, est), align or ("sim3" if _monocular(run) else "se3"))


def run_ate(run: Path, reference: Optional[Path] = None, align: Optional[str] = None,
            max_diff: float = 0.01) -> Dict[int, AteResult]:
    """Per-map ATE of a run (``semslam.eval.trajectory.ate_per_map``): what ``semslam-eval`` prints
    and what metrics.json holds."""
    t = load_run(run, reference, align)
    return ate_per_map(t.reference, t.estimate, t.maps, t.align, max_diff)  # type: ignore[arg-type]


def _row(name: str, ref: Trajectory, est: Trajectory, res: AteResult, max_diff: float, delta: int) -> Row:
    rt = rr = None
    try:
        r = rpe(ref, est, delta=delta, max_diff=max_diff, align="sim3" if res.align == "sim3" else "none")
        rt, rr = r.translation, r.rotation_deg
    except DatasetError:
        pass  # too few poses for RPE
    return Row(name, len(est), len(ref), res.align, res.stats, rt, rr, res.alignment.scale)


def evaluate_run(run: Path, reference: Optional[Path] = None, align: Optional[str] = None,
                 max_diff: float = 0.01, delta: int = 1) -> tuple[List[Row], Dict[int, AteResult]]:
    """Table rows (per map, all maps pooled, keyframes, online poses) and the per-map ATE results."""
    run = Path(run)
    t = load_run(run, reference, align)
    ref, est, maps = t.reference, t.estimate, t.maps
    per_map = ate_per_map(ref, est, maps, t.align, max_diff)  # type: ignore[arg-type]
    if not per_map:
        raise DatasetError(f"'{run / runfolder.TRAJECTORY}' has fewer than 3 poses per map: nothing to evaluate")
    several = len(np.unique(maps)) > 1
    rows = [_row(f"map {m}" if several else "frames", ref, est.subset(np.flatnonzero(maps == m)), res, max_diff, delta)
            for m, res in per_map.items()]
    if len(rows) > 1:
        s = pooled_stats(per_map)
        rows.append(Row("all maps", s.n, len(ref), t.align, s, None, None, float("nan")))
    # the online poses stay in the frame of the map each frame was tracked in (a merge moves only the
    # final ones): one alignment fits them only when every frame was tracked in one map
    online_maps = {r[2] for r in runfolder.read_frames(run)}
    for name, fname in (("keyframes", runfolder.KEYFRAMES), ("online", runfolder.TRAJECTORY_ONLINE)):
        p = run / fname
        if p.is_file() and not several and (name != "online" or len(online_maps) <= 1):
            other = read_tum(p)
            if len(other) >= 3:
                res = ate(ref, other, align=t.align, max_diff=max_diff)  # type: ignore[arg-type]
                rows.append(_row(name, ref, other, res, max_diff, delta))
    return rows, per_map


def format_table(rows: List[Row]) -> str:
    """The table printed by ``semslam-eval``."""
    head = (f"{'trajectory':<11} {'poses':>6} {'align':>5} {'ATE rmse':>9} {'mean':>7} {'median':>7} {'max':>7} "
            f"{'RPE t':>7} {'RPE r':>7}")
    unit = f"{'':<11} {'':>6} {'':>5} {'[cm]':>9} {'[cm]':>7} {'[cm]':>7} {'[cm]':>7} {'[cm]':>7} {'[deg]':>7}"
    lines = [head, unit]
    for r in rows:
        rpe_t = f"{r.rpe_t.rmse * 100:7.2f}" if r.rpe_t else f"{'-':>7}"
        rpe_r = f"{r.rpe_r.rmse:7.3f}" if r.rpe_r else f"{'-':>7}"
        lines.append(
            f"{r.name:<11} {r.frames:>6} {r.align:>5} {r.ate.rmse * 100:9.2f} {r.ate.mean * 100:7.2f} "
            f"{r.ate.median * 100:7.2f} {r.ate.max * 100:7.2f} {rpe_t} {rpe_r}"
        )
    return "\n".join(lines)


def plot_top_view(path: Path, per_map: Dict[int, AteResult], title: str) -> Path:
    """Top view (x-z of the reference world, or the two widest axes) of reference and aligned estimates."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ref_all = np.concatenate([r.reference[:, :3, 3] for r in per_map.values()])
    spread = ref_all.max(axis=0) - ref_all.min(axis=0)
    a, b = np.sort(np.argsort(spread)[-2:])  # the two widest axes: the floor plane indoors
    fig, ax = plt.subplots(figsize=(6, 6), dpi=100)
    for k, (m, r) in enumerate(sorted(per_map.items())):
        P, Q = r.aligned[:, :3, 3], r.reference[:, :3, 3]
        ax.plot(Q[:, a], Q[:, b], "k-", lw=1.0, label="reference" if k == 0 else None)
        ax.plot(P[:, a], P[:, b], "-", lw=1.2, label=f"map {m} (ATE {r.stats.rmse * 100:.2f} cm)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("xyz"[a] + " [m]")
    ax.set_ylabel("xyz"[b] + " [m]")
    ax.set_title(title)
    ax.legend(loc="best", fontsize=8)
    ax.grid(True, lw=0.3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=PROG, description="Trajectory errors (ATE, RPE) of a semslam run folder.")
    p.add_argument("run", help="the run folder (holds trajectory.txt)")
    p.add_argument("--reference", default=None, help="reference TUM file (default: RUN/reference.txt)")
    p.add_argument(
        "--align", choices=["se3", "sim3", "none"], default=None, help="default: sim3 for monocular runs, else se3"
    )
    p.add_argument("--max-diff", type=float, default=0.01, help="timestamp association tolerance in s (default 0.01)")
    p.add_argument("--delta", type=int, default=1, help="RPE frame step (default 1)")
    p.add_argument("--plot", default=None, help="plot path (default: RUN/trajectory.png)")
    p.add_argument("--json", default=None, help="also write the figures to this JSON file")
    p.add_argument("--map", action="store_true",
                   help="also score the map again from the run's checkpoints: the held-out renders and, where the "
                        "dataset has an exact mesh, the merged mesh, printed as metrics.json's heldout and mesh "
                        "blocks (and written with --json; metrics.json itself is left as the run wrote it)")
    p.add_argument("--frames", default=None, type=frame_list, metavar="I,J,...",
                   help="with --map: render these held-out frames (indices into the sequence, none a keyframe of "
                        "the run) instead of the run's own choice, so that several runs are scored on the same views")
    return p


def frame_list(text: str) -> List[int]:
    """``--frames``: comma-separated frame indices (``4,34,64``), each once, sorted."""
    try:
        out = sorted({int(t) for t in text.split(",") if t.strip()})
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a comma-separated list of frame indices: {text!r}") from None
    if not out:
        raise argparse.ArgumentTypeError("names no frame")
    return out


def main(argv: Optional[List[str]] = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.frames is not None and not args.map:
        parser.error("--frames needs --map (it picks the views the map is rendered at)")
    try:
        run = Path(args.run)
        rows, per_map = evaluate_run(run, args.reference, args.align, args.max_diff, args.delta)
        print(format_table(rows))
        plot = plot_top_view(Path(args.plot) if args.plot else run / runfolder.TRAJECTORY_PLOT, per_map, run.name)
        print(f"plot: {plot}")
        if args.json:
            out = [
                {"name": r.name, "poses": r.frames, "align": r.align, "ate_rmse": r.ate.rmse, "ate_mean": r.ate.mean,
                 "ate_median": r.ate.median, "ate_max": r.ate.max, "scale": r.scale,
                 "rpe_translation_rmse": r.rpe_t.rmse if r.rpe_t else None,
                 "rpe_rotation_deg_rmse": r.rpe_r.rmse if r.rpe_r else None}
                for r in rows
            ]
        blocks = {}
        if args.map:
            from semslam_app.finalize import rescore_map

            blocks = rescore_map(run, per_map, log=lambda line: print(line, file=sys.stderr, flush=True),
                                 frames=args.frames)
            print(json.dumps(blocks, indent=2))
        if args.json:
            # the trajectory rows (a list, as without --map); with --map an object of them and the map's blocks
            Path(args.json).write_text(json.dumps({"trajectory": out, **blocks} if args.map else out, indent=2) + "\n")
    except SemslamError as e:
        parser.exit(2, f"{PROG}: error: {e}\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
