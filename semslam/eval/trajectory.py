"""Trajectory evaluation: TUM files, timestamp association, Umeyama alignment, ATE and RPE.

The figures follow evo's definitions (``evo_ape`` / ``evo_rpe`` with their defaults), so they can be
compared with published numbers:

- association: each pose of the shorter trajectory is matched to the nearest-in-time pose of the
  other within ``max_diff`` seconds (evo's ``associate_trajectories``);
- ATE: the estimate is aligned to the reference by Umeyama (rotation + translation, and a scale
  for ``sim3``, the monocular case), the error of pose i is ``||t_ref_i - t_est_i||``;
- RPE: for pose pairs ``(i, i + delta)`` stepping by ``delta`` (evo's default, not all pairs), the
  error is ``E = inv(inv(Q_i) Q_j) inv(P_i) P_j`` (Q reference, P estimate): its translation norm in
  metres and its rotation angle in degrees.

Poses are ``T_world_cam`` (4, 4) float64; TUM rows are ``t tx ty tz qx qy qz qw``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, Literal, Optional, Sequence, Tuple

import numpy as np

from semslam.errors import DatasetError
from semslam.geometry import T_from_tum, rotation_angle_deg, tum_from_T

Align = Literal["se3", "sim3", "none"]


@dataclass
class Trajectory:
    """``timestamps: (N,) float64`` seconds and ``poses: (N, 4, 4) float64`` T_world_cam."""

    timestamps: np.ndarray
    poses: np.ndarray

    def __post_init__(self) -> None:
        self.timestamps = np.asarray(self.timestamps, dtype=np.float64).reshape(-1)
        self.poses = np.asarray(self.poses, dtype=np.float64).reshape(-1, 4, 4)
        if len(self.timestamps) != len(self.poses):
            raise ValueError(f"{len(self.timestamps)} timestamps but {len(self.poses)} poses")

    def __len__(self) -> int:
        return len(self.timestamps)

    @property
    def positions(self) -> np.ndarray:
        """``(N, 3)`` camera centres."""
        return self.poses[:, :3, 3]

    def subset(self, idx: Sequence[int]) -> "Trajectory":
        idx = np.asarray(idx, dtype=np.int64)
        return Trajectory(self.timestamps[idx], self.poses[idx])

    def path_length(self) -> float:
        """Length in metres of the polyline through the positions."""
        return float(np.linalg.norm(np.diff(self.positions, axis=0), axis=1).sum()) if len(self) > 1 else 0.0


def read_tum(path: str | Path) -> Trajectory:
    """Read a TUM trajectory file (``#`` comments and blank lines skipped)."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"trajectory file '{path}' does not exist")
    rows = []
    for n, line in enumerate(path.read_text().splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.replace(",", " ").split()
        if len(parts) != 8:
            raise DatasetError(
                f"trajectory file '{path}' line {n}: expected 8 numbers 't tx ty tz qx qy qz qw', got {len(parts)}"
            )
        try:
            rows.append([float(p) for p in parts])
        except ValueError:
            raise DatasetError(f"trajectory file '{path}' line {n}: not a number in {line!r}") from None
    if not rows:
        raise DatasetError(f"trajectory file '{path}' has no poses")
    arr = np.asarray(rows)
    if not np.all(np.isfinite(arr)) or np.any(np.linalg.norm(arr[:, 4:8], axis=1) < 1e-9):
        raise DatasetError(f"trajectory file '{path}' has non-finite values or zero quaternions")
    return Trajectory(arr[:, 0], np.stack([T_from_tum(r[1:]) for r in arr]))


def write_tum(path: str | Path, traj: Trajectory) -> Path:
    """Write ``traj`` as a TUM file (timestamps with 6 decimals, poses with 9 significant digits)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    lines = ["# timestamp tx ty tz qx qy qz qw"]
    for t, T in zip(traj.timestamps, traj.poses):
        lines.append(f"{t:.6f} " + " ".join(f"{v:.9g}" for v in tum_from_T(T)))
    path.write_text("\n".join(lines) + "\n")
    return path


def associate(
    ref_t: np.ndarray, est_t: np.ndarray, max_diff: float = 0.01, offset: float = 0.0
) -> Tuple[np.ndarray, np.ndarray]:
    """Index pairs ``(i_ref, i_est)`` of nearest timestamps within ``max_diff`` (``offset`` added to
    the estimate's times), matched from the shorter list as evo does."""
    ref_t = np.asarray(ref_t, np.float64)
    est_t = np.asarray(est_t, np.float64)
    swap = len(est_t) > len(ref_t)  # start from the shorter one so none of its poses is lost
    a, b = (ref_t, est_t + offset) if swap else (est_t, ref_t - offset)
    ia, ib = [], []
    order = np.argsort(b, kind="stable")
    bs = b[order]
    for i, t in enumerate(a):
        if t < bs[0] - max_diff or t > bs[-1] + max_diff:
            continue
        j = min(int(np.searchsorted(bs, t, side="right")), len(bs) - 1)
        d_ub = bs[j] - t
        d_lb = t - bs[j - 1] if j > 0 else np.inf
        if d_ub <= max_diff and d_ub < d_lb:
            best = j
        elif d_lb <= max_diff and d_lb <= d_ub:
            best = j - 1
        else:
            continue
        ia.append(i)
        ib.append(int(order[best]))
    ia_arr, ib_arr = np.asarray(ia, np.int64), np.asarray(ib, np.int64)
    return (ia_arr, ib_arr) if swap else (ib_arr, ia_arr)


@dataclass
class Alignment:
    """``p_ref ~ scale * R @ p_est + t``."""

    R: np.ndarray = field(default_factory=lambda: np.eye(3))
    t: np.ndarray = field(default_factory=lambda: np.zeros(3))
    scale: float = 1.0

    def apply(self, poses: np.ndarray) -> np.ndarray:
        """Aligned copies of ``poses: (N, 4, 4)`` (positions scaled, rotations rotated)."""
        out = np.array(poses, dtype=np.float64, copy=True)
        out[:, :3, :3] = self.R @ out[:, :3, :3]
        out[:, :3, 3] = self.scale * out[:, :3, 3] @ self.R.T + self.t
        return out

    def apply_points(self, points: np.ndarray) -> np.ndarray:
        """Aligned copies ``(N, 3)`` of ``points: (N, 3)`` (e.g. a map's mesh into the reference frame)."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        return self.scale * p @ self.R.T + self.t


def umeyama(src: np.ndarray, dst: np.ndarray, with_scale: bool = False) -> Alignment:
    """Least-squares ``dst ~ s R src + t`` for ``src, dst: (N, 3)`` (Umeyama 1991; Horn without scale)."""
    src = np.asarray(src, np.float64)
    dst = np.asarray(dst, np.float64)
    if len(src) < 3:
        raise DatasetError(f"alignment needs at least 3 associated poses, got {len(src)}")
    mu_s, mu_d = src.mean(axis=0), dst.mean(axis=0)
    xs, xd = src - mu_s, dst - mu_d
    cov = xd.T @ xs / len(src)
    U, d, Vt = np.linalg.svd(cov)
    if np.count_nonzero(d > np.finfo(np.float64).eps) < 2:
        raise DatasetError("alignment is degenerate (the positions are all on a line or a point)")
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1.0
    R = U @ S @ Vt
    s = float(np.trace(np.diag(d) @ S) / ((xs**2).sum() / len(src))) if with_scale else 1.0
    t = mu_d - s * R @ mu_s
    return Alignment(R, t, s)


@dataclass
class ErrorStats:
    """Summary of per-pose errors (as evo's ``get_all_statistics``)."""

    rmse: float
    mean: float
    median: float
    std: float
    min: float
    max: float
    sse: float
    n: int

    @classmethod
    def of(cls, e: np.ndarray) -> "ErrorStats":
        e = np.asarray(e, np.float64)
        if e.size == 0:
            raise DatasetError("no errors to summarise (no associated poses)")
        return cls(
            rmse=float(np.sqrt(np.mean(e**2))), mean=float(np.mean(e)), median=float(np.median(e)),
            std=float(np.std(e)), min=float(np.min(e)), max=float(np.max(e)), sse=float(np.sum(e**2)), n=int(e.size),
        )


@dataclass
class AteResult:
    """Absolute trajectory error (metres) after ``alignment``; ``errors: (N,)`` at ``timestamps: (N,)``
    (the estimate's); ``aligned: (N, 4, 4)`` the aligned estimate; ``reference: (N, 4, 4)``."""

    stats: ErrorStats
    align: str
    alignment: Alignment
    errors: np.ndarray
    timestamps: np.ndarray
    aligned: np.ndarray
    reference: np.ndarray
    num_estimate: int
    num_reference: int


@dataclass
class RpeResult:
    """Relative pose error over ``delta`` frames: translation (m) and rotation (deg)."""

    translation: ErrorStats
    rotation_deg: ErrorStats
    delta: int


def _associated(ref: Trajectory, est: Trajectory, max_diff: float) -> Tuple[Trajectory, Trajectory]:
    ir, ie = associate(ref.timestamps, est.timestamps, max_diff)
    if len(ir) == 0:
        raise DatasetError(
            f"no estimated pose matches a reference timestamp within {max_diff} s "
            f"(estimate {est.timestamps[0]:.3f}..{est.timestamps[-1]:.3f}, reference "
            f"{ref.timestamps[0]:.3f}..{ref.timestamps[-1]:.3f})"
        )
    return ref.subset(ir), est.subset(ie)


def ate(ref: Trajectory, est: Trajectory, align: Align = "se3", max_diff: float = 0.01) -> AteResult:
    """ATE of ``est`` against ``ref`` (translation part), aligned by ``se3``, ``sim3`` or not at all."""
    r, e = _associated(ref, est, max_diff)
    if align == "none":
        al = Alignment()
    elif align in ("se3", "sim3"):
        al = umeyama(e.positions, r.positions, with_scale=(align == "sim3"))
    else:
        raise ValueError(f"align must be se3, sim3 or none, got {align!r}")
    aligned = al.apply(e.poses)
    err = np.linalg.norm(aligned[:, :3, 3] - r.positions, axis=1)
    return AteResult(ErrorStats.of(err), align, al, err, e.timestamps, aligned, r.poses, len(est), len(ref))


def map_ids_at(timestamps: np.ndarray, frame_timestamps: np.ndarray, frame_maps: np.ndarray) -> np.ndarray:
    """``(N,) int64`` map id of each of ``timestamps: (N,)``: the one of the nearest-in-time frame of
    ``frame_timestamps, frame_maps: (F,)`` (all 0 when there are no frames)."""
    ts = np.asarray(timestamps, dtype=np.float64).reshape(-1)
    ft = np.asarray(frame_timestamps, dtype=np.float64).reshape(-1)
    fm = np.asarray(frame_maps, dtype=np.int64).reshape(-1)
    if len(ft) == 0:
        return np.zeros(len(ts), dtype=np.int64)
    order = np.argsort(ft, kind="stable")
    ft, fm = ft[order], fm[order]
    j = np.clip(np.searchsorted(ft, ts), 0, len(ft) - 1)
    jm = np.clip(j - 1, 0, len(ft) - 1)
    best = np.where(np.abs(ft[jm] - ts) < np.abs(ft[j] - ts), jm, j)
    return fm[best]


def ate_per_map(ref: Trajectory, est: Trajectory, maps: np.ndarray, align: Align = "se3", max_diff: float = 0.01,
                min_poses: int = 3) -> Dict[int, AteResult]:
    """ATE of each map of ``est`` (``maps: (N,)`` the map id of each pose) against ``ref``, each map
    aligned on its own (every map of a SLAM run has its own frame). Maps with fewer than
    ``min_poses`` poses are left out. Pool the maps with ``pooled_stats``."""
    maps = np.asarray(maps, dtype=np.int64).reshape(-1)
    if len(maps) != len(est):
        raise ValueError(f"{len(maps)} map ids for {len(est)} poses")
    out: Dict[int, AteResult] = {}
    for m in np.unique(maps):
        idx = np.flatnonzero(maps == m)
        if len(idx) >= min_poses:
            out[int(m)] = ate(ref, est.subset(idx), align=align, max_diff=max_diff)
    return out


def pooled_stats(results: Dict[int, AteResult]) -> ErrorStats:
    """Statistics of the aligned errors of every map together."""
    if not results:
        raise DatasetError("no map has enough poses to evaluate")
    return ErrorStats.of(np.concatenate([r.errors for r in results.values()]))


def rpe(ref: Trajectory, est: Trajectory, delta: int = 1, max_diff: float = 0.01, align: Align = "none") -> RpeResult:
    """RPE over pose pairs ``(i, i + delta)`` of the associated poses; ``sim3`` rescales the estimate
    first (rigid alignment does not change relative errors)."""
    if delta < 1:
        raise ValueError(f"delta must be >= 1, got {delta}")
    r, e = _associated(ref, est, max_diff)
    P = e.poses
    if align == "sim3":
        P = umeyama(e.positions, r.positions, with_scale=True).apply(P)
    ids = np.arange(0, len(P), delta)
    i, j = ids[:-1], ids[1:]
    if len(i) == 0:
        raise DatasetError(f"RPE needs more than {delta} associated poses, got {len(P)}")
    Q = r.poses
    Q_rel = np.linalg.inv(Q[i]) @ Q[j]
    P_rel = np.linalg.inv(P[i]) @ P[j]
    E = np.linalg.inv(Q_rel) @ P_rel
    return RpeResult(
        ErrorStats.of(np.linalg.norm(E[:, :3, 3], axis=1)), ErrorStats.of(rotation_angle_deg(E[:, :3, :3])), delta
    )


def from_tracker(entries: Sequence[Tuple[float, np.ndarray, int]], map_id: Optional[int] = None) -> Trajectory:
    """A Trajectory from a tracker's ``trajectory()``/keyframe list ``[(t, T_world_cam, map_id), ...]``,
    keeping one map when ``map_id`` is given."""
    rows = [(t, T) for t, T, m in entries if map_id is None or m == map_id]
    if not rows:
        return Trajectory(np.zeros(0), np.zeros((0, 4, 4)))
    return Trajectory(np.array([t for t, _ in rows]), np.stack([T for _, T in rows]))
