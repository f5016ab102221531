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

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, List, Literal, Optional

import cv2
import numpy as np

from semslam.data.base import FrameSequence, SequenceOptions
from semslam.data.frame import RGBDFrame
from semslam.data.io import read_depth, read_rgb
from semslam.data.loader_utils import (
    check_frame_sizes,
    dataset_folder,
    image_size,
    intrinsics_override,
    numbered_files,
    read_matrix_txt,
)
from semslam.data.registry import register_format
from semslam.errors import DatasetError
from semslam.geometry import Intrinsics, check_rigid

DEPTH_SCALE = 1000.0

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


@dataclass
class ScanNetOptions(SequenceOptions):
    """``dataset.options`` of the ``scannet`` format."""

    #: overrides of ``fx, fy, cx, cy, width, height`` (of the depth intrinsics)
    intrinsics: Optional[Dict[str, Any]] = None
    #: a frame whose pose is -inf/nan (ScanNet's mark of a lost frame): ``skip`` it, or ``error``
    invalid_poses: Literal["skip", "error"] = "skip"


class ScanNetSequence(FrameSequence):
    """A ScanNet scene in the NICE-SLAM layout (see the module docstring)."""

    def __init__(
        self,
        folder: Path,
        name: str,
        options: ScanNetOptions,
    ) -> None:
        folder = dataset_folder(folder)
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
                if options.invalid_poses == "error":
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
            Intrinsics(fx=float(K[0, 0]), fy=float(K[1, 1]), cx=float(K[0, 2]), cy=float(K[1, 2]), width=w, height=h),
            options.intrinsics,
            f"ScanNet scene '{folder}'",
        )
        super().__init__(name, intr, has_poses=True, options=options)

    def _num_raw(self) -> int:
        return len(self._color_paths)

    def _load_raw(self, raw_index: int) -> RGBDFrame:
        cpath, dpath = self._color_paths[raw_index], self._depth_paths[raw_index]
        rgb = read_rgb(cpath)
        depth = read_depth(dpath, DEPTH_SCALE)
        h, w = depth.shape
        if abs(rgb.shape[1] / rgb.shape[0] - w / h) > 0.02 * (w / h):
            raise DatasetError(
                f"colour '{cpath}' is {rgb.shape[1]}x{rgb.shape[0]} but depth '{dpath}' is {w}x{h} (aspect ratios "
                "differ)"
            )
        rgb = resize_to(rgb, w, h)
        check_frame_sizes(rgb, depth, cpath, dpath, self.intrinsics)
        return self._frame(raw_index, rgb, depth, self.frame_numbers[raw_index] / self.fps)


@register_format("scannet", ScanNetOptions)
def load_scannet(folder: Path, name: str, options: ScanNetOptions) -> ScanNetSequence:
    """Open a ScanNet scene folder (NICE-SLAM layout) with ``ScanNetOptions``."""
    return ScanNetSequence(folder, name, options)
