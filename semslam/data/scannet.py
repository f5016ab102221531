"""ScanNet loader (NICE-SLAM layout), plus the small file helpers the other loaders share.

Layout: ``frames/color/N.jpg``, ``frames/depth/N.png`` (uint16 mm: metres = raw / 1000),
``frames/pose/N.txt`` (4x4 camera-to-world, OpenCV axes), ``intrinsic/intrinsic_depth.txt`` (4x4,
the K of the depth camera in its top-left 3x3). Frames are sorted by the number N.

ScanNet's colour images (1296x968) are larger than its depth (640x480) but cover the same view
(the export registers depth to colour), so colour is resized (area filter) to the depth size and
the DEPTH intrinsics describe both; a colour whose aspect ratio differs from the depth's by more
than 2 % is a size mismatch error. ``intrinsic_color.txt`` is not used.

Invalid poses: ScanNet marks frames where its tracker failed with ``-inf`` / ``nan`` matrices.
By default (``invalid_poses="skip"``) those frames are dropped from the sequence (frame numbers
stay in ``frame_numbers``); ``invalid_poses="error"`` raises instead. A finite matrix that is not
rigid is always an error naming the file.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Dict, Iterable, List, Mapping, Optional, Sequence, Tuple

import cv2
import numpy as np

from semslam.data.base import FrameSequence
from semslam.data.frame import RGBDFrame
from semslam.data.io import read_depth, read_png16, read_rgb
from semslam.data.registry import register_format
from semslam.errors import DatasetError
from semslam.geometry import Intrinsics, check_rigid

DEPTH_SCALE = 1000.0

#: options ``FrameSequence.__init__`` takes, accepted by every loader
BASE_OPTIONS = ("stride", "max_frames", "depth_sparsity", "seed")


# --- helpers shared by the loaders ------------------------------------------------------------
def check_options(fmt: str, options: Mapping[str, Any], extra: Sequence[str]) -> None:
    """Raise ``DatasetError`` naming the first option that loader ``fmt`` does not know."""
    known = tuple(BASE_OPTIONS) + tuple(extra)
    for key in options:
        if key not in known:
            raise DatasetError(f"unknown option '{key}' for dataset format '{fmt}' (known: {', '.join(known)})")


def check_frame_sizes(rgb: np.ndarray, depth: np.ndarray, rgb_path: Path, depth_path: Path, intr: Intrinsics) -> None:
    """Raise ``DatasetError`` naming both files when colour and depth differ in size, or depth
    and the intrinsics do."""
    if rgb.shape[:2] != depth.shape:
        raise DatasetError(
            f"colour '{rgb_path}' is {rgb.shape[1]}x{rgb.shape[0]} but depth '{depth_path}' is {depth.shape[1]}x{depth.shape[0]}"
        )
    if depth.shape != (intr.height, intr.width):
        raise DatasetError(
            f"depth '{depth_path}' is {depth.shape[1]}x{depth.shape[0]} but the intrinsics say {intr.width}x{intr.height}"
        )


def read_matrix_txt(path: Path, shape: Tuple[int, int]) -> np.ndarray:
    """A whitespace-separated numeric matrix file as ``shape`` float64 (may hold inf/nan).

    Raises ``DatasetError`` naming the file (and line) when it is missing, unreadable, or not
    ``shape`` numbers.
    """
    try:
        text = Path(path).read_text()
    except FileNotFoundError:
        raise DatasetError(f"pose/matrix file '{path}' is missing") from None
    except (OSError, UnicodeDecodeError) as e:
        raise DatasetError(f"cannot read '{path}': {e.__class__.__name__}") from None
    rows = [(n, line.replace(",", " ").split()) for n, line in enumerate(text.splitlines(), 1) if line.strip()]
    if len(rows) != shape[0]:
        raise DatasetError(f"'{path}' has {len(rows)} rows, expected a {shape[0]}x{shape[1]} matrix")
    out = np.empty(shape, dtype=np.float64)
    for r, (lineno, fields) in enumerate(rows):
        if len(fields) != shape[1]:
            raise DatasetError(f"{path}:{lineno}: expected {shape[1]} numbers, got {len(fields)}")
        for c, f in enumerate(fields):
            try:
                out[r, c] = float(f)
            except ValueError:
                raise DatasetError(f"{path}:{lineno}: '{f}' is not a number") from None
    return out


def numbered_files(folder: Path, suffixes: Iterable[str]) -> Dict[int, Path]:
    """``{N: path}`` of the files ``<N><suffix>`` in ``folder`` (N a non-negative integer)."""
    out: Dict[int, Path] = {}
    suffixes = tuple(suffixes)
    for p in folder.iterdir():
        for suf in suffixes:
            if p.name.lower().endswith(suf):
                stem = p.name[: -len(suf)]
                if stem.isdigit():
                    out.setdefault(int(stem), p)
                break
    return out


def intrinsics_override(intr: Intrinsics, override: Optional[Mapping[str, Any]], what: str) -> Intrinsics:
    """``intr`` with the keys of ``override`` (``fx, fy, cx, cy, width, height, distortion``) replaced."""
    if not override:
        return intr
    unknown = set(override) - {"fx", "fy", "cx", "cy", "width", "height", "distortion"}
    if unknown:
        raise DatasetError(f"{what}: unknown intrinsics keys {sorted(unknown)}")
    d = intr.to_dict()
    d.update(override)
    return Intrinsics.from_dict(d)


def image_size(path: Path) -> Tuple[int, int]:
    """``(width, height)`` of an image file (reads it)."""
    img = read_png16(path)
    return int(img.shape[1]), int(img.shape[0])


# --- ScanNet ----------------------------------------------------------------------------------
def T_world_cam_from_scannet(M: np.ndarray, what: str) -> np.ndarray:
    """A ScanNet ``pose/N.txt`` matrix -> ``T_world_cam``: ScanNet stores camera-to-world in
    OpenCV axes already, so this only checks rigidity (``DatasetError`` naming ``what``)."""
    return check_rigid(M, what)


def resize_to(rgb: np.ndarray, width: int, height: int) -> np.ndarray:
    """``rgb: (H, W, 3) uint8`` resized to ``(height, width, 3)`` (area filter when shrinking)."""
    if rgb.shape[:2] == (height, width):
        return rgb
    shrink = rgb.shape[1] > width
    return cv2.resize(rgb, (width, height), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)


class ScanNetSequence(FrameSequence):
    """A ScanNet scene in the NICE-SLAM layout (see the module docstring)."""

    def __init__(
        self,
        folder: Path,
        name: str,
        *,
        intrinsics: Optional[Mapping[str, Any]] = None,
        invalid_poses: str = "skip",
        **base_options: Any,
    ) -> None:
        folder = Path(folder)
        if not folder.is_dir():
            raise DatasetError(f"dataset folder '{folder}' does not exist")
        if invalid_poses not in ("skip", "error"):
            raise DatasetError(f"invalid_poses must be 'skip' or 'error', got '{invalid_poses}'")
        dirs = {k: folder / "frames" / k for k in ("color", "depth", "pose")}
        for k, d in dirs.items():
            if not d.is_dir():
                raise DatasetError(f"ScanNet scene '{folder}' has no frames/{k} folder")
        colors = numbered_files(dirs["color"], (".jpg", ".png"))
        depths = numbered_files(dirs["depth"], (".png",))
        poses = numbered_files(dirs["pose"], (".txt",))
        if not colors:
            raise DatasetError(f"ScanNet scene '{folder}': no frames in '{dirs['color']}'")
        for kind, files in (("depth", depths), ("pose", poses)):
            extra = sorted(set(files) - set(colors))
            lacking = sorted(set(colors) - set(files))
            if lacking or extra:
                n = lacking[0] if lacking else extra[0]
                culprit = colors[n] if lacking else files[n]
                raise DatasetError(
                    f"ScanNet scene '{folder}': {len(colors)} colour but {len(files)} {kind} files "
                    f"('{culprit}' has no {'matching ' + kind if lacking else 'colour'} file)"
                )
        numbers: List[int] = []
        mats: List[np.ndarray] = []
        for n in sorted(colors):
            M = read_matrix_txt(poses[n], (4, 4))
            if not np.all(np.isfinite(M)):
                if invalid_poses == "error":
                    raise DatasetError(f"pose '{poses[n]}' is not finite (ScanNet's mark of a lost frame)")
                continue
            mats.append(T_world_cam_from_scannet(M, f"pose '{poses[n]}'"))
            numbers.append(n)
        if not numbers:
            raise DatasetError(f"ScanNet scene '{folder}': every pose is invalid")
        self.frame_numbers = numbers
        self._color_paths = [colors[n] for n in numbers]
        self._depth_paths = [depths[n] for n in numbers]
        self._poses = np.stack(mats)
        k_path = folder / "intrinsic" / "intrinsic_depth.txt"
        if not k_path.is_file():
            raise DatasetError(f"ScanNet scene '{folder}' has no intrinsic/intrinsic_depth.txt")
        K = read_matrix_txt(k_path, (4, 4))
        if not np.all(np.isfinite(K[:3, :3])):
            raise DatasetError(f"'{k_path}' is not finite")
        w, h = image_size(self._depth_paths[0])
        intr = intrinsics_override(
            Intrinsics(fx=float(K[0, 0]), fy=float(K[1, 1]), cx=float(K[0, 2]), cy=float(K[1, 2]), width=w, height=h), intrinsics, f"ScanNet scene '{folder}'"
        )
        super().__init__(name, intr, has_poses=True, **base_options)

    def _num_raw(self) -> int:
        return len(self._color_paths)

    def _load_raw(self, raw_index: int) -> RGBDFrame:
        cpath, dpath = self._color_paths[raw_index], self._depth_paths[raw_index]
        rgb = read_rgb(cpath)
        depth = read_depth(dpath, DEPTH_SCALE)
        h, w = depth.shape
        if abs(rgb.shape[1] / rgb.shape[0] - w / h) > 0.02 * (w / h):
            raise DatasetError(
                f"colour '{cpath}' is {rgb.shape[1]}x{rgb.shape[0]} but depth '{dpath}' is {w}x{h} (aspect ratios differ)"
            )
        rgb = resize_to(rgb, w, h)
        check_frame_sizes(rgb, depth, cpath, dpath, self.intrinsics)
        return RGBDFrame(
            index=raw_index,
            timestamp=self.frame_numbers[raw_index] / self.fps,
            rgb=rgb,
            depth=depth,
            T_world_cam=self._poses[raw_index].copy(),
        )

    def reference_poses(self) -> Optional[np.ndarray]:
        return self._poses[self.raw_indices].copy()


@register_format("scannet")
def load_scannet(folder: Path, name: str, **options: Any) -> ScanNetSequence:
    """Open a ScanNet scene folder (NICE-SLAM layout). Options: ``stride``, ``max_frames``,
    ``depth_sparsity``, ``seed``, ``intrinsics`` (dict of overrides), ``invalid_poses``
    (``"skip"``, the default, or ``"error"``)."""
    check_options("scannet", options, ("intrinsics", "invalid_poses"))
    return ScanNetSequence(folder, name, **options)
