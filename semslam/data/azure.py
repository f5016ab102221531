"""Apartment / Azure Kinect loader (NICE-SLAM's Apartment layout).

Layout: ``color/N.{jpg,png}``, ``depth/N.png`` (uint16 mm: metres = raw / 1000) paired by the
number N and sorted by it, and optionally ``scene/trajectory.log`` in Open3D's ``.log`` format:
per frame one line ``id id frame`` (metadata) then four lines of a 4x4 camera-to-world matrix in
OpenCV axes; block k is the pose of the k-th frame in number order, so the number of blocks must
equal the number of frames. Without the log the sequence has no reference poses.

Intrinsics: ``intrinsic.json`` in the folder (or in ``scene/``), an Open3D PinholeCameraIntrinsic
(``width``, ``height``, ``intrinsic_matrix``: 9 numbers, column-major), else the Azure Kinect
colour-camera values NICE-SLAM uses for Apartment (1280x720, fx 607.469, fy 607.453, cx 636.997,
cy 369.269); either is overridable by ``intrinsics={fx, fy, cx, cy, width, height}``. The
Apartment depth is registered to colour (same size); images are used as given.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, List, Optional

import numpy as np

from semslam.data.base import FrameSequence, SequenceOptions
from semslam.data.frame import RGBDFrame
from semslam.data.loader_utils import dataset_folder, intrinsics_override, numbered_files, read_rgbd
from semslam.data.registry import register_format
from semslam.errors import DatasetError
from semslam.geometry import Intrinsics, check_rigid

DEPTH_SCALE = 1000.0
AZURE_DEFAULT = Intrinsics(
    fx=607.4694213867188, fy=607.4534912109375, cx=636.9967041015625, cy=369.2689514160156, width=1280, height=720
)


def T_world_cam_from_log(M: np.ndarray, what: str) -> np.ndarray:
    """An Open3D ``.log`` matrix -> ``T_world_cam``: the log stores camera-to-world in OpenCV axes
    (Open3D's camera convention), so this only checks rigidity (``DatasetError`` naming ``what``)."""
    return check_rigid(M, what)


def read_trajectory_log(path: Path) -> np.ndarray:
    """An Open3D ``.log`` trajectory as ``(N, 4, 4)`` float64 ``T_world_cam``, in file order.

    Raises ``DatasetError`` naming the file and line of a malformed block or non-rigid matrix.
    """
    try:
        lines = [(n, ln.split()) for n, ln in enumerate(Path(path).read_text().splitlines(), 1) if ln.strip()]
    except (OSError, UnicodeDecodeError) as e:
        raise DatasetError(f"cannot read '{path}': {e.__class__.__name__}") from None
    if len(lines) % 5 != 0:
        raise DatasetError(
            f"'{path}' has {len(lines)} non-empty lines, not a multiple of 5 (metadata line + 4 matrix rows per frame)"
        )
    poses: List[np.ndarray] = []
    for b in range(0, len(lines), 5):
        lineno, meta = lines[b]
        if len(meta) != 3 or not all(_is_int(x) for x in meta):
            raise DatasetError(
                f"{path}:{lineno}: expected a metadata line of 3 integers 'id id frame', got {' '.join(meta)!r}"
            )
        M = np.empty((4, 4))
        for r in range(4):
            rl, fields = lines[b + 1 + r]
            if len(fields) != 4:
                raise DatasetError(f"{path}:{rl}: expected 4 numbers of a matrix row, got {len(fields)}")
            try:
                M[r] = [float(x) for x in fields]
            except ValueError:
                raise DatasetError(f"{path}:{rl}: matrix row is not numeric") from None
        poses.append(T_world_cam_from_log(M, f"{path}:{lines[b + 1][0]}: matrix"))
    return np.stack(poses) if poses else np.zeros((0, 4, 4))


def read_open3d_intrinsics(path: Path) -> Intrinsics:
    """An Open3D PinholeCameraIntrinsic JSON (``width``, ``height``, column-major ``intrinsic_matrix``)."""
    try:
        d = json.loads(Path(path).read_text())
        K = np.asarray(d["intrinsic_matrix"], dtype=np.float64).reshape(3, 3).T  # column-major
        return Intrinsics(fx=float(K[0, 0]), fy=float(K[1, 1]), cx=float(K[0, 2]), cy=float(K[1, 2]),
                          width=int(d["width"]), height=int(d["height"]))
    except DatasetError:
        raise
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise DatasetError(f"'{path}' is not an Open3D intrinsic JSON ({e.__class__.__name__}: {e})") from None


@dataclass
class AzureOptions(SequenceOptions):
    """``dataset.options`` of the ``azure`` format."""

    #: overrides of ``fx, fy, cx, cy, width, height, distortion``
    intrinsics: Optional[Dict[str, Any]] = None


class AzureSequence(FrameSequence):
    """An Azure Kinect / Apartment sequence (see the module docstring)."""

    def __init__(self, folder: Path, name: str, options: AzureOptions) -> None:
        folder = dataset_folder(folder)
        for sub in ("color", "depth"):
            if not (folder / sub).is_dir():
                raise DatasetError(f"Azure/Apartment folder '{folder}' has no {sub}/ folder")
        colors = numbered_files(folder / "color", (".jpg", ".png"))
        depths = numbered_files(folder / "depth", (".png",))
        if not colors:
            raise DatasetError(f"Azure/Apartment folder '{folder}': no frames in '{folder / 'color'}'")
        if set(colors) != set(depths):
            lacking = sorted(set(colors) - set(depths))
            culprit = colors[lacking[0]] if lacking else depths[sorted(set(depths) - set(colors))[0]]
            raise DatasetError(
                f"Azure/Apartment folder '{folder}': {len(colors)} colour but {len(depths)} depth images ('{culprit}' "
                "has no partner)"
            )
        self.frame_numbers = sorted(colors)
        self._color_paths = [colors[n] for n in self.frame_numbers]
        self._depth_paths = [depths[n] for n in self.frame_numbers]
        log = folder / "scene" / "trajectory.log"
        if log.is_file():
            poses = read_trajectory_log(log)
            if len(poses) != len(self.frame_numbers):
                raise DatasetError(f"'{log}' has {len(poses)} poses but there are {len(self.frame_numbers)} frames")
            self._poses = poses
        intr = AZURE_DEFAULT
        for cand in (folder / "intrinsic.json", folder / "scene" / "intrinsic.json"):
            if cand.is_file():
                intr = read_open3d_intrinsics(cand)
                break
        intr = intrinsics_override(intr, options.intrinsics, f"Azure/Apartment folder '{folder}'")
        super().__init__(name, intr, has_poses=self._poses is not None, options=options)

    def _num_raw(self) -> int:
        return len(self._color_paths)

    def _load_raw(self, raw_index: int) -> RGBDFrame:
        rgb, depth = read_rgbd(self._color_paths[raw_index], self._depth_paths[raw_index], DEPTH_SCALE, self.intrinsics)
        return self._frame(raw_index, rgb, depth, self.frame_numbers[raw_index] / self.fps)


def _is_int(s: str) -> bool:
    try:
        int(s)
        return True
    except ValueError:
        return False


@register_format("azure", AzureOptions)
def load_azure(folder: Path, name: str, options: AzureOptions) -> AzureSequence:
    """Open an Azure Kinect / Apartment folder with ``AzureOptions``."""
    return AzureSequence(folder, name, options)
