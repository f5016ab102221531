"""The run folder: its layout and the writers of its files (pure functions over arrays and paths).

Layout (``--output``)::

    config.yaml              the resolved config
    processes.json           role -> pid while the run is alive (replaced atomically)
    run.log                  what the orchestrator did (starts, restarts, stops, errors)
    trajectory.txt           final pose of every tracked frame (TUM)
    trajectory_online.txt    pose of every frame when it was tracked (TUM)
    frames.txt               one line per frame: index timestamp map_id state keyframe(0/1)
    keyframes.txt            final keyframe poses (TUM)
    merges.json              {"merged_into": {absorbed map: surviving map}} of the tracker's map merges
    reference.txt            the dataset's reference poses (TUM), when it has them
    maps/<map>/<subspace>/{checkpoint.pt, mesh.ply, mesh_semantic.ply}
                             sub-meshes in the subspace's local frame (t_S = t_G - c)
    maps/<map>/<subspace>/worker.json
                             the worker's cube (centre, edge, margin, grid frame)
    maps/<map>/{mesh.ply, mesh_semantic.ply}
                             a map's merged meshes (runs with several maps)
    mesh.ply, mesh_semantic.ply   merged global meshes of the main map
    spill/                   keyframes spilled past the shared-memory budget
    recording.rrd            the viewer's recording (viewer mode ``save``)
    metrics.json
    trajectory.png           the top view ``semslam-eval`` plots (not part of a run)

Every file name above is a constant here; the app and the tools name them through these.

Every writer here reports a failure (full disk, read-only, permission) as a ``WriteError`` naming
the file, and leaves no temporary file behind; ``remove_temporary`` sweeps those of processes
that were killed mid-write.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from pathlib import Path
from typing import Dict, Iterable, List, Optional, Tuple

import numpy as np

from semslam.geometry import tum_from_T
from semslam.writes import WriteError, failure_reason, writing

CONFIG = "config.yaml"
PROCESSES_JSON = "processes.json"
RUN_LOG = "run.log"
TRAJECTORY = "trajectory.txt"
TRAJECTORY_ONLINE = "trajectory_online.txt"
FRAMES = "frames.txt"
KEYFRAMES = "keyframes.txt"
REFERENCE = "reference.txt"
MERGES = "merges.json"
METRICS = "metrics.json"
RECORDING = "recording.rrd"
MESH = "mesh.ply"
MESH_SEMANTIC = "mesh_semantic.ply"
CHECKPOINT = "checkpoint.pt"
#: a mapper worker's optimiser state beside its checkpoint (``semslam.mapping.checkpoint.save_optimizer_state``)
OPTIMIZER = "optimizer.pt"
#: a mapper worker's state in its subspace folder: its cube, read by the final phase
WORKER_STATE = "worker.json"
#: the tracker's folder of keyframes spilled past the shared-memory budget
SPILL = "spill"
MAPS = "maps"
#: what ``semslam-eval`` plots by default
TRAJECTORY_PLOT = "trajectory.png"


def map_dir(run: Path, map_id: int) -> Path:
    """``maps/<map>`` of a run folder."""
    return Path(run) / MAPS / str(int(map_id))


def subspace_dir(run: Path, map_id: int, subspace: str) -> Path:
    """``maps/<map>/<subspace>`` of a run folder."""
    return map_dir(run, map_id) / subspace


def write_atomic(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` so a reader sees the old or the new content, never a part
    (``WriteError`` naming ``path`` when it cannot be written; the old content stays)."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with writing(path, tmp):
        with open(tmp, "w") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)


def write_json_atomic(path: Path, obj) -> None:
    write_atomic(path, json.dumps(obj, indent=2, sort_keys=False) + "\n")


def tum_line(timestamp: float, T_world_cam: np.ndarray) -> str:
    """One TUM row ``t tx ty tz qx qy qz qw`` of a (4, 4) camera-to-world pose."""
    v = tum_from_T(np.asarray(T_world_cam, dtype=np.float64))
    return f"{timestamp:.6f} " + " ".join(f"{x:.9f}" for x in v)


def write_tum(path: Path, rows: Iterable[Tuple[float, np.ndarray]]) -> int:
    """Write ``(timestamp, T_world_cam (4, 4))`` rows as a TUM file sorted by time (through
    ``semslam.eval.trajectory.write_tum``, written then renamed); returns the count."""
    from semslam.eval.trajectory import Trajectory
    from semslam.eval.trajectory import write_tum as _write

    rows = sorted(rows, key=lambda r: r[0])
    traj = Trajectory(np.array([r[0] for r in rows], dtype=np.float64),
                      np.stack([r[1] for r in rows]) if rows else np.zeros((0, 4, 4)))
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with writing(path, tmp):
        _write(tmp, traj)
        os.replace(tmp, path)
    return len(rows)


def map_megabytes(run: Path) -> float:
    """Size on disk of every checkpoint of the run, in MB (10^6 bytes)."""
    total = sum(p.stat().st_size for p in (Path(run) / MAPS).glob(f"*/*/{CHECKPOINT}"))
    return total / 1e6


def subspace_folders(run: Path) -> List[Tuple[int, str, Path]]:
    """``(map_id, subspace, folder)`` of every worker folder of the run, sorted."""
    out = []
    maps = Path(run) / MAPS
    if not maps.is_dir():
        return out
    for mdir in maps.iterdir():
        if not mdir.is_dir() or not mdir.name.lstrip("-").isdigit():
            continue
        for sdir in mdir.iterdir():
            if sdir.is_dir():
                out.append((int(mdir.name), sdir.name, sdir))
    return sorted(out, key=lambda r: (r[0], r[1]))


def keyframe_bytes(height: int, width: int) -> int:
    """Shared memory one keyframe takes in the keyframe store (rgb, depth, semantic planes + header)."""
    return 1024 + int(height) * int(width) * (3 + 4 + 4)


def shm_bytes(ring_slots: int, height: int, width: int, keyframe_budget_bytes: int,
              num_keyframes: Optional[int] = None) -> int:
    """Shared memory a run needs at most: the frame ring (``FrameRing.nbytes_for``, with label planes)
    plus the keyframe store, which holds ``num_keyframes`` keyframes up to its RAM budget (older
    keyframes spill to files past it); without a count, the whole budget."""
    from semslam.ipc.shm import FrameRing

    ring = FrameRing.nbytes_for(int(ring_slots), int(height), int(width), True)
    store = int(keyframe_budget_bytes)
    if num_keyframes is not None:
        store = min(store, int(num_keyframes) * keyframe_bytes(height, width))
    return ring + store


def run_block(*, frames: int, tracked: int, keyframes: int, maps: int, subspaces: int, restarts: int,
              wall_s: float, map_mb: float) -> Dict[str, object]:
    """The ``run`` block of metrics.json."""
    return {
        "frames": int(frames), "tracked": int(tracked), "keyframes": int(keyframes), "maps": int(maps),
        "subspaces": int(subspaces), "restarts": int(restarts), "wall_s": round(float(wall_s), 3),
        "fps": round(float(frames) / wall_s, 3) if wall_s > 0 else 0.0, "map_mb": round(float(map_mb), 3),
    }


class RunLog:
    """Append-only run.log: one line per event, each flushed (a crash keeps what was logged).

    A line that cannot be written (full disk) is still echoed; the first failure is kept as
    ``write_error`` (a ``WriteError``) for the orchestrator to stop the run on, and nothing more is
    tried on the file."""

    def __init__(self, path: Path, echo=None) -> None:
        self.path = Path(path)
        with writing(self.path):
            self._f = open(self.path, "a", buffering=1)
        self._echo = echo
        self.write_error: Optional[WriteError] = None

    def __call__(self, line: str) -> None:
        if self.write_error is None:
            try:
                self._f.write(f"{time.strftime('%H:%M:%S')} {line}\n")
                self._f.flush()
            except OSError as e:
                self.write_error = WriteError(self.path, failure_reason(e, self.path))
        if self._echo is not None:
            self._echo(line)

    def close(self) -> None:
        if not self._f.closed:
            try:
                self._f.close()
            except OSError:
                pass  # what could not be flushed was reported as write_error already


def read_frames(run: Path) -> List[Tuple[int, float, int, str, bool]]:
    """Rows ``(index, timestamp, map_id, state, is_keyframe)`` of a run's frames.txt."""
    p = Path(run) / FRAMES
    if not p.is_file():
        return []
    out = []
    for line in p.read_text().splitlines():
        if not line.strip() or line.startswith("#"):
            continue
        i, t, m, state, kf = line.split()
        out.append((int(i), float(t), int(m), state, kf == "1"))
    return out


def write_merges(run: Path, merged_into: Dict[int, int]) -> None:
    """Write merges.json: ``merged_into`` maps each map a merge absorbed to the map it is part of
    at the end (frames.txt keeps the map each frame was tracked in; this says what became of it)."""
    write_json_atomic(Path(run) / MERGES, {"merged_into": {str(m): int(d) for m, d in sorted(merged_into.items())}})


def read_merges(run: Path) -> Dict[int, int]:
    """``{absorbed map: surviving map}`` of a run's merges.json (empty without one: no merge, or a
    run from before it was written)."""
    try:
        d = json.loads((Path(run) / MERGES).read_text())
        return {int(k): int(v) for k, v in (d.get("merged_into") or {}).items()}
    except (OSError, ValueError, AttributeError, TypeError):
        return {}


class LineFile:
    """A text file written a line at a time, each line flushed (a crash keeps what was written);
    a failed write is a ``WriteError`` naming the file."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        with writing(self.path):
            self._f = open(self.path, "w", buffering=1)

    def write(self, line: str) -> None:
        with writing(self.path):
            self._f.write(line)

    def close(self) -> None:
        if not self._f.closed:
            try:
                self._f.close()
            except OSError:
                pass  # the write that failed was reported; what it held is lost either way


def remove_temporary(run: Path) -> List[Path]:
    """Remove the temporary files of the run folder's writers (``*.tmp``: a process killed while
    writing leaves one); returns them."""
    removed = []
    for p in sorted(Path(run).rglob("*.tmp")):
        try:
            if p.is_file():
                p.unlink()
                removed.append(p)
        except OSError:
            pass
    return removed


#: files that mark a folder as holding a run (the first ones each run writes)
RUN_MARKERS = (CONFIG, RUN_LOG, PROCESSES_JSON, METRICS)
#: every entry of the run layout: what ``clear_run`` removes (other files in the folder stay)
RUN_ENTRIES = (CONFIG, PROCESSES_JSON, RUN_LOG, TRAJECTORY, TRAJECTORY_ONLINE, FRAMES, KEYFRAMES, REFERENCE,
               MERGES, METRICS, RECORDING, MESH, MESH_SEMANTIC, MAPS, SPILL)


def holds_run(folder: Path) -> bool:
    """Whether ``folder`` holds (part of) a run."""
    folder = Path(folder)
    return any((folder / name).exists() for name in RUN_MARKERS) or (folder / MAPS).is_dir()


def clear_run(folder: Path) -> None:
    """Remove the run that ``folder`` holds (``RUN_ENTRIES`` and temporary files; ``WriteError``
    naming what could not be removed)."""
    folder = Path(folder)
    for name in RUN_ENTRIES:
        p = folder / name
        with writing(p):
            if p.is_dir() and not p.is_symlink():
                shutil.rmtree(p)
            elif p.exists() or p.is_symlink():
                p.unlink()
    remove_temporary(folder)


def create_unique(path: Path) -> Path:
    """Make a new folder ``path``, or ``path-2``, ``path-3``... when that exists: created
    atomically (``mkdir`` fails on an existing name), so two runs started in the same second
    never share one. ``WriteError`` when the parent cannot be written."""
    path = Path(path)
    with writing(path):
        path.parent.mkdir(parents=True, exist_ok=True)
        for n in range(1, 10000):
            candidate = path if n == 1 else path.with_name(f"{path.name}-{n}")
            try:
                candidate.mkdir()
                return candidate
            except FileExistsError:
                continue
    raise WriteError(path, "every suffix up to -9999 is taken")
