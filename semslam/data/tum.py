"""TUM RGB-D loader: ``rgb.txt``, ``depth.txt``, optional ``groundtruth.txt``; depth PNG / 5000.

Frame list: every ``rgb.txt`` entry paired one-to-one with the ``depth.txt`` entry nearest in time
(within ``max_dt``, default 0.02 s; greedy by smallest time difference, like TUM's ``associate.py``).
Reference poses: the ground truth interpolated at the colour timestamp (linear in translation,
slerp in rotation) from the two samples that bracket it when both lie within ``max_pose_dt``
(default 0.02 s; TUM's motion capture runs at 100 Hz), else the nearest sample within
``max_pose_dt``. With ``groundtruth.txt`` present, frames that get no pose this way are DROPPED, so
every frame of the sequence has a pose (``has_poses`` True); without it the sequence has no poses.

Intrinsics: TUM's published colour-camera calibration of freiburg1/2/3 (640x480), picked from the
folder name (``freiburg1`` / ``fr1`` ...) or the ``camera`` option, scaled to the stored image size
when that is a same-aspect downsample, overridable with ``intrinsics={fx, fy, cx, cy[, width,
height, distortion]}`` (width/height default to the image size). TUM depth is already registered
to colour by the driver. By default images are used as given and the distortion coefficients are
reported in ``Intrinsics.distortion``; ``undistort=True`` remaps colour (bilinear) and depth
(nearest) to the same K without distortion and returns intrinsics without distortion.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional, Tuple

import cv2
import numpy as np

from semslam.data.base import FrameSequence, SequenceOptions
from semslam.data.frame import RGBDFrame
from semslam.data.loader_utils import dataset_folder, image_size, read_rgbd
from semslam.data.registry import register_format
from semslam.errors import DatasetError
from semslam.geometry import Intrinsics, T_from_tum, check_rigid

DEPTH_SCALE = 5000.0


@dataclass
class TumOptions(SequenceOptions):
    """``dataset.options`` of the ``tum`` format (see the module docstring)."""

    #: rgb <-> depth association bound (s)
    max_dt: float = 0.02
    #: frame <-> ground-truth bound (s)
    max_pose_dt: float = 0.02
    #: ``fr1`` / ``fr2`` / ``fr3``; None: from the folder name
    camera: Optional[str] = None
    #: overrides of ``fx, fy, cx, cy[, width, height, distortion]``
    intrinsics: Optional[Dict[str, Any]] = None
    undistort: bool = False

#: TUM colour-camera calibration (fx, fy, cx, cy, distortion k1 k2 p1 p2 k3), 640x480
TUM_CAMERAS: Dict[str, Tuple[float, float, float, float, Tuple[float, ...]]] = {
    "fr1": (517.3, 516.5, 318.6, 255.3, (0.2624, -0.9531, -0.0054, 0.0026, 1.1633)),
    "fr2": (520.9, 521.0, 325.1, 249.7, (0.2312, -0.7849, -0.0033, -0.0001, 0.9172)),
    # freiburg3 images were undistorted before publication
    "fr3": (535.4, 539.2, 320.1, 247.6, (0.0, 0.0, 0.0, 0.0, 0.0)),
}


def read_tum_list(path: Path) -> Tuple[np.ndarray, List[str]]:
    """``rgb.txt`` / ``depth.txt``: ``timestamps: (N,) float64`` and the relative file names."""
    stamps: List[float] = []
    names: List[str] = []
    for lineno, fields in _data_lines(path):
        if len(fields) < 2:
            raise DatasetError(f"{path}:{lineno}: expected 'timestamp filename', got {' '.join(fields)!r}")
        stamps.append(_float(fields[0], path, lineno))
        names.append(fields[1])
    return np.asarray(stamps, dtype=np.float64), names


def read_tum_trajectory(path: Path) -> Tuple[np.ndarray, np.ndarray]:
    """A TUM trajectory file (``t tx ty tz qx qy qz qw`` per line): ``t: (M,)``, ``rows: (M, 7)``."""
    stamps: List[float] = []
    rows: List[List[float]] = []
    for lineno, fields in _data_lines(path):
        if len(fields) != 8:
            raise DatasetError(f"{path}:{lineno}: expected 8 numbers 't tx ty tz qx qy qz qw', got {len(fields)}")
        vals = [_float(f, path, lineno) for f in fields]
        if not np.all(np.isfinite(vals)):
            raise DatasetError(f"{path}:{lineno}: pose is not finite")
        qn = np.linalg.norm(vals[4:8])
        if abs(qn - 1.0) > 1e-2:
            raise DatasetError(f"{path}:{lineno}: quaternion norm is {qn:.4f}, not 1 (not a rotation)")
        stamps.append(vals[0])
        rows.append(vals[1:])
    t = np.asarray(stamps, dtype=np.float64)
    order = np.argsort(t, kind="stable")
    return t[order], np.asarray(rows, dtype=np.float64).reshape(-1, 7)[order]


def associate(t_a: np.ndarray, t_b: np.ndarray, max_dt: float) -> np.ndarray:
    """One-to-one pairs ``(K, 2)`` of indices into ``t_a`` and ``t_b`` whose times differ by at most
    ``max_dt``; greedy by the smallest difference; sorted by the ``t_a`` index."""
    if len(t_a) == 0 or len(t_b) == 0:
        return np.zeros((0, 2), dtype=np.int64)
    order_b = np.argsort(t_b, kind="stable")
    sb = t_b[order_b]
    # candidates: the two neighbours of each t_a in sorted t_b
    pos = np.searchsorted(sb, t_a)
    cand = []
    for off in (-1, 0):
        j = np.clip(pos + off, 0, len(sb) - 1)
        cand.append(np.stack([np.arange(len(t_a)), order_b[j], np.abs(t_a - sb[j])], axis=1))
    c = np.concatenate(cand)
    c = c[c[:, 2] <= max_dt]
    c = c[np.argsort(c[:, 2], kind="stable")]
    used_a, used_b, pairs = set(), set(), []
    for a, b, _ in c:
        a, b = int(a), int(b)
        if a in used_a or b in used_b:
            continue
        used_a.add(a)
        used_b.add(b)
        pairs.append((a, b))
    pairs.sort()
    return np.asarray(pairs, dtype=np.int64).reshape(-1, 2)


def T_world_cam_from_tum(row: np.ndarray) -> np.ndarray:
    """TUM ground truth ``(tx, ty, tz, qx, qy, qz, qw)`` -> ``T_world_cam`` (4, 4) float64.

    TUM gives the pose of the colour camera's optical centre in the motion-capture world, with the
    camera's optical axes (x right, y down, z forward): already camera-to-world in OpenCV axes, so
    the conversion is the quaternion-to-matrix step only.
    """
    return T_from_tum(row)


def interpolate_poses(
    t_gt: np.ndarray, rows: np.ndarray, t_query: np.ndarray, max_dt: float
) -> List[Optional[np.ndarray]]:
    """Ground-truth ``T_world_cam`` at each ``t_query: (N,)`` (None where no sample is close enough).

    Interpolates between the bracketing samples when both lie within ``max_dt`` of the query,
    else takes the nearest sample within ``max_dt``.
    """
    out: List[Optional[np.ndarray]] = []
    if len(t_gt) == 0:
        return [None] * len(t_query)
    for t in t_query:
        k = int(np.searchsorted(t_gt, t))
        lo, hi = k - 1, k
        if 0 <= lo and hi < len(t_gt) and t - t_gt[lo] <= max_dt and t_gt[hi] - t <= max_dt:
            span = t_gt[hi] - t_gt[lo]
            s = 0.0 if span <= 0 else (t - t_gt[lo]) / span
            out.append(_interp_row(rows[lo], rows[hi], s))
            continue
        near = [j for j in (lo, hi) if 0 <= j < len(t_gt)]
        j = min(near, key=lambda j: abs(t_gt[j] - t))
        out.append(T_world_cam_from_tum(rows[j]) if abs(t_gt[j] - t) <= max_dt else None)
    return out


def _interp_row(a: np.ndarray, b: np.ndarray, s: float) -> np.ndarray:
    """Pose between TUM rows ``a`` and ``b`` at fraction ``s``: lerp translation, slerp rotation."""
    t = (1 - s) * a[:3] + s * b[:3]
    qa, qb = a[3:7] / np.linalg.norm(a[3:7]), b[3:7] / np.linalg.norm(b[3:7])
    d = float(np.dot(qa, qb))
    if d < 0:  # shortest arc
        qb, d = -qb, -d
    if d > 0.9995:
        q = qa + s * (qb - qa)
    else:
        th = np.arccos(d)
        q = (np.sin((1 - s) * th) * qa + np.sin(s * th) * qb) / np.sin(th)
    return T_world_cam_from_tum(np.concatenate([t, q / np.linalg.norm(q)]))


def camera_from_name(*names: str) -> Optional[str]:
    """``fr1`` / ``fr2`` / ``fr3`` from a sequence folder or dataset name, or None."""
    for n in names:
        m = re.search(r"(?:freiburg|fr)([123])", n.lower())
        if m:
            return f"fr{m.group(1)}"
    return None


def tum_intrinsics(camera: Optional[str], override: Optional[Mapping[str, Any]], what: str) -> Intrinsics:
    """TUM default intrinsics of ``camera`` (``fr1``/``fr2``/``fr3``), with ``override`` keys applied."""
    base: Dict[str, Any] = {"width": 640, "height": 480}
    if camera is not None:
        if camera not in TUM_CAMERAS:
            raise DatasetError(f"{what}: unknown TUM camera '{camera}' (known: {', '.join(TUM_CAMERAS)})")
        fx, fy, cx, cy, dist = TUM_CAMERAS[camera]
        base.update(fx=fx, fy=fy, cx=cx, cy=cy, distortion=list(dist))
    if override:
        unknown = set(override) - {"fx", "fy", "cx", "cy", "width", "height", "distortion"}
        if unknown:
            raise DatasetError(f"{what}: unknown intrinsics keys {sorted(unknown)}")
        base.update(override)
    missing = [k for k in ("fx", "fy", "cx", "cy") if k not in base]
    if missing:
        raise DatasetError(
            f"{what}: cannot tell the TUM camera from the folder name; "
            "pass camera='fr1'|'fr2'|'fr3' or intrinsics={fx, fy, cx, cy}"
        )
    return Intrinsics.from_dict(base)


def _fit_to_image(intr: Intrinsics, depth_path: Path, what: str) -> Intrinsics:
    """The 640x480 defaults scaled to the size of the sequence's images (TUM frames stored
    downsampled keep their field of view); a different aspect ratio is an error."""
    w, h = image_size(depth_path)
    if (w, h) == (intr.width, intr.height):
        return intr
    if w * intr.height != h * intr.width:
        raise DatasetError(
            f"{what}: depth '{depth_path}' is {w}x{h}, not the {intr.width}x{intr.height} of the camera; pass "
            "intrinsics="
        )
    return intr.scaled(w / intr.width)


def undistort_maps(intr: Intrinsics) -> Tuple[np.ndarray, np.ndarray]:
    """``cv2.remap`` maps ``(H, W) float32`` that undistort an image of ``intr`` (same K kept)."""
    return cv2.initUndistortRectifyMap(
        intr.K, np.asarray(intr.distortion, np.float64), None, intr.K, (intr.width, intr.height), cv2.CV_32FC1
    )


class TUMSequence(FrameSequence):
    """A TUM RGB-D sequence (see the module docstring for association and pose rules)."""

    def __init__(
        self,
        folder: Path,
        name: str,
        options: TumOptions,
    ) -> None:
        max_dt, max_pose_dt, intrinsics = options.max_dt, options.max_pose_dt, options.intrinsics
        folder = dataset_folder(folder)
        for f in ("rgb.txt", "depth.txt"):
            if not (folder / f).is_file():
                raise DatasetError(f"TUM sequence '{folder}' has no {f}")
        t_rgb, rgb_names = read_tum_list(folder / "rgb.txt")
        t_depth, depth_names = read_tum_list(folder / "depth.txt")
        if not rgb_names:
            raise DatasetError(f"'{folder / 'rgb.txt'}' lists no frames")
        if not depth_names:
            raise DatasetError(f"'{folder / 'depth.txt'}' lists no frames")
        pairs = associate(t_rgb, t_depth, max_dt)
        if len(pairs) == 0:
            raise DatasetError(f"TUM sequence '{folder}': no rgb.txt entry has a depth.txt entry within {max_dt} s")
        gt_path = folder / "groundtruth.txt"
        poses: Optional[List[np.ndarray]] = None
        if gt_path.is_file():
            t_gt, rows = read_tum_trajectory(gt_path)
            found = interpolate_poses(t_gt, rows, t_rgb[pairs[:, 0]], max_pose_dt)
            keep = [k for k, T in enumerate(found) if T is not None]
            if not keep:
                raise DatasetError(f"'{gt_path}': no pose within {max_pose_dt} s of any frame")
            pairs = pairs[keep]
            poses = [check_rigid(found[k], f"{gt_path} pose at t={t_rgb[pairs[i, 0]]:.6f}") for i, k in enumerate(keep)]
        self._rgb_paths = [folder / rgb_names[a] for a in pairs[:, 0]]
        self._depth_paths = [folder / depth_names[b] for b in pairs[:, 1]]
        for p in self._rgb_paths + self._depth_paths:
            if not p.is_file():
                raise DatasetError(f"cannot read image '{p}' (missing)")
        self._timestamps = t_rgb[pairs[:, 0]]
        self._poses = np.stack(poses) if poses is not None else None
        what = f"TUM sequence '{folder}'"
        intr = tum_intrinsics(options.camera or camera_from_name(folder.name, name), intrinsics, what)
        if not (intrinsics and "width" in intrinsics):
            intr = _fit_to_image(intr, self._depth_paths[0], what)
        self._undistort_maps = None
        if options.undistort and intr.distortion is not None and any(intr.distortion):
            self._undistort_maps = undistort_maps(intr)
            intr = replace(intr, distortion=None)
        super().__init__(name, intr, has_poses=self._poses is not None, options=options)

    def _num_raw(self) -> int:
        return len(self._rgb_paths)

    def _load_raw(self, raw_index: int) -> RGBDFrame:
        rgb, depth = read_rgbd(self._rgb_paths[raw_index], self._depth_paths[raw_index], DEPTH_SCALE, self.intrinsics)
        if self._undistort_maps is not None:
            mx, my = self._undistort_maps
            rgb = cv2.remap(rgb, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
            # nearest for depth: interpolating across a depth edge would invent surfaces
            depth = cv2.remap(depth, mx, my, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT)
        return self._frame(raw_index, rgb, depth, float(self._timestamps[raw_index]))


def _data_lines(path: Path):
    """(line number, fields) of the non-empty, non-comment lines of a text file."""
    try:
        text = Path(path).read_text()
    except (OSError, UnicodeDecodeError) as e:
        raise DatasetError(f"cannot read '{path}': {e.__class__.__name__}") from None
    for lineno, line in enumerate(text.splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        yield lineno, line.replace(",", " ").split()


def _float(s: str, path: Path, lineno: int) -> float:
    try:
        return float(s)
    except ValueError:
        raise DatasetError(f"{path}:{lineno}: '{s}' is not a number") from None


@register_format("tum", TumOptions)
def load_tum(folder: Path, name: str, options: TumOptions) -> TUMSequence:
    """Open a TUM RGB-D sequence folder with ``TumOptions``."""
    return TUMSequence(folder, name, options)
