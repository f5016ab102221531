"""Microsoft 7-Scenes loader: ``frame-NNNNNN.color.{png,jpg}``, ``.depth.png``, ``.pose.txt``.

Depth is uint16 millimetres (metres = raw / 1000; 0 and 65535 invalid). Poses are 4x4
camera-to-world in OpenCV axes. Intrinsics come from an optional ``camera-intrinsics.txt`` (3x3 K)
in the folder, else fx = fy = 585, cx = 320, cy = 240; the size is read from the first depth
image. Frame numbers need not start at 0 (frames are sorted by number); timestamps are the frame
number / 30 s.

7-Scenes colour is not registered to depth: the colour camera has a shorter focal length and a
small offset. ``color_intrinsics={fx, fy, cx, cy}`` (the colour camera's K; a missing ``fy``
defaults to ``fx``, a missing ``cx``/``cy`` to the depth's) resamples each colour image onto the
depth camera's pixel grid by the homography ``K_color K_depth^-1`` (the ~2.5 cm baseline between
the two sensors is ignored), so that ``rgb[v, u]`` and ``depth[v, u]`` see the same point. Off by
default: colour is returned as stored.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, Mapping, Optional

import cv2
import numpy as np

from semslam.data.base import FrameSequence, SequenceOptions
from semslam.data.frame import RGBDFrame
from semslam.data.loader_utils import (
    dataset_folder,
    image_size,
    intrinsics_override,
    numbered_files,
    read_matrix_txt,
    read_rgbd,
)
from semslam.data.registry import register_format
from semslam.errors import DatasetError
from semslam.geometry import Intrinsics, check_rigid

DEPTH_SCALE = 1000.0
DEPTH_INVALID_RAW = 65535
DEFAULT_K = dict(fx=585.0, fy=585.0, cx=320.0, cy=240.0)



def T_world_cam_from_7scenes(M: np.ndarray, what: str) -> np.ndarray:
    """A 7-Scenes ``.pose.txt`` matrix -> ``T_world_cam``: already camera-to-world in OpenCV axes
    (KinectFusion's convention), so this only checks rigidity (``DatasetError`` naming ``what``)."""
    return check_rigid(M, what)


def color_to_depth_maps(K_depth: np.ndarray, K_color: np.ndarray, width: int, height: int) -> tuple:
    """``cv2.remap`` maps ``(map_x, map_y): (H, W) float32``: for each depth pixel, the colour pixel
    ``K_color K_depth^-1 [u, v, 1]`` seen along the same ray (baseline ignored)."""
    H = K_color @ np.linalg.inv(K_depth)
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    p = np.stack([u, v, np.ones_like(u)], axis=-1) @ H.T
    return (p[..., 0] / p[..., 2]).astype(np.float32), (p[..., 1] / p[..., 2]).astype(np.float32)


def register_color(rgb: np.ndarray, maps: tuple) -> np.ndarray:
    """Resample ``rgb: (H, W, 3) uint8`` with ``color_to_depth_maps`` maps (bilinear; border
    pixels replicate the edge)."""
    return cv2.remap(rgb, maps[0], maps[1], interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


def _color_K(spec: Mapping[str, Any], depth: Intrinsics, what: str) -> np.ndarray:
    unknown = set(spec) - {"fx", "fy", "cx", "cy"}
    if unknown or "fx" not in spec:
        raise DatasetError(f"{what}: color_intrinsics needs fx (and optionally fy, cx, cy), got keys {sorted(spec)}")
    fx = float(spec["fx"])
    fy = float(spec.get("fy", fx))
    if not (fx > 0 and fy > 0):
        raise DatasetError(f"{what}: color_intrinsics focal lengths must be positive, got fx={fx} fy={fy}")
    cx = float(spec.get("cx", depth.cx))
    cy = float(spec.get("cy", depth.cy))
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


@dataclass
class SevenScenesOptions(SequenceOptions):
    """``dataset.options`` of the ``7scenes`` format."""

    #: overrides of the depth camera's ``fx, fy, cx, cy, width, height``
    intrinsics: Optional[Dict[str, Any]] = None
    #: colour camera ``{fx[, fy, cx, cy]}``: register colour onto the depth grid; None: off
    color_intrinsics: Optional[Dict[str, Any]] = None


class SevenScenesSequence(FrameSequence):
    """A 7-Scenes sequence folder (see the module docstring)."""

    def __init__(
        self,
        folder: Path,
        name: str,
        options: SevenScenesOptions,
    ) -> None:
        color_intrinsics = options.color_intrinsics
        folder = dataset_folder(folder)
        colors = numbered_files(folder, (".color.png", ".color.jpg"), prefix="frame-")
        if not colors:
            raise DatasetError(f"7-Scenes folder '{folder}' has no frame-NNNNNN.color.png/jpg files")
        self.frame_numbers = sorted(colors)
        self._color_paths = [colors[n] for n in self.frame_numbers]
        self._depth_paths = []
        mats = []
        for n, c in zip(self.frame_numbers, self._color_paths):
            stem = c.name[: c.name.lower().index(".color.")]
            d, pose = folder / f"{stem}.depth.png", folder / f"{stem}.pose.txt"
            if not d.is_file():
                raise DatasetError(f"colour '{c}' has no depth image '{d.name}' (frame counts differ)")
            if not pose.is_file():
                raise DatasetError(f"colour '{c}' has no pose file '{pose.name}' (frame counts differ)")
            self._depth_paths.append(d)
            mats.append(T_world_cam_from_7scenes(read_matrix_txt(pose, (4, 4)), f"pose '{pose}'"))
        n_depth = len(list(folder.glob("frame-*.depth.png")))
        if n_depth != len(colors):
            raise DatasetError(f"7-Scenes folder '{folder}': {len(colors)} colour images but {n_depth} depth images")
        self._poses = np.stack(mats)
        k_path = folder / "camera-intrinsics.txt"
        k = dict(DEFAULT_K)
        if k_path.is_file():
            K = read_matrix_txt(k_path, (3, 3))
            if not np.all(np.isfinite(K)) or K[0, 1] != 0 or np.any(K[2] != [0, 0, 1]):
                raise DatasetError(f"'{k_path}' is not a pinhole camera matrix")
            k = dict(fx=float(K[0, 0]), fy=float(K[1, 1]), cx=float(K[0, 2]), cy=float(K[1, 2]))
        w, h = image_size(self._depth_paths[0])
        what = f"7-Scenes folder '{folder}'"
        intr = intrinsics_override(Intrinsics(width=w, height=h, **k), options.intrinsics, what)
        self._color_maps = None
        if color_intrinsics:
            self._color_maps = color_to_depth_maps(
                intr.K, _color_K(color_intrinsics, intr, what), intr.width, intr.height
            )
        super().__init__(name, intr, has_poses=True, options=options)

    def _num_raw(self) -> int:
        return len(self._color_paths)

    def _load_raw(self, raw_index: int) -> RGBDFrame:
        cpath, dpath = self._color_paths[raw_index], self._depth_paths[raw_index]
        rgb, depth = read_rgbd(cpath, dpath, DEPTH_SCALE, self.intrinsics, invalid_raw=DEPTH_INVALID_RAW)
        if self._color_maps is not None:
            rgb = register_color(rgb, self._color_maps)
        return self._frame(raw_index, rgb, depth, self.frame_numbers[raw_index] / self.fps)


@register_format("7scenes", SevenScenesOptions)
def load_7scenes(folder: Path, name: str, options: SevenScenesOptions) -> SevenScenesSequence:
    """Open a 7-Scenes sequence folder with ``SevenScenesOptions``."""
    return SevenScenesSequence(folder, name, options)
