"""Replica loader (NICE-SLAM's preprocessed layout), also the reader of the embedded synthetic scene.

Layout of a scene folder:

- ``results/frame%06d.jpg`` (``.png`` accepted too) and ``results/depth%06d.png`` (uint16,
  metres = raw / scale, scale 6553.5 unless ``cam_params.json`` says otherwise);
- ``traj.txt``: one row-major 4x4 camera-to-world matrix per line (16 numbers), OpenCV axes, one
  line per frame (optional: without it the sequence has no reference poses);
- ``cam_params.json`` (``{"camera": {"w", "h", "fx", "fy", "cx", "cy", "scale"}}``) in the scene
  folder or one level up, else NICE-SLAM's Replica defaults (1200x680, fx = fy = 600,
  cx = 599.5, cy = 339.5); the ``intrinsics`` option overrides either;
- optional labels in Semantic-NeRF's naming: ``semantic_class/semantic_class_{i}.png`` (class ids,
  0 = unknown) and ``semantic_instance/semantic_instance_{i}.png`` (instance ids), ``i`` being
  the frame number.

Timestamps are ``frame number / fps`` (30 Hz). The poses are read once and kept in memory.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, List, Optional, Tuple

import numpy as np

from semslam.data.base import FrameSequence, SequenceOptions
from semslam.data.frame import RGBDFrame
from semslam.data.io import read_labels
from semslam.data.loader_utils import dataset_folder, intrinsics_override, numbered_files, read_rgbd
from semslam.data.registry import register_format
from semslam.errors import DatasetError
from semslam.geometry import Intrinsics, is_rigid

#: NICE-SLAM's Replica camera (configs/Replica/replica.yaml): 1200x680, fx = fy = 600
DEFAULT_CAMERA = {"w": 1200, "h": 680, "fx": 600.0, "fy": 600.0, "cx": 599.5, "cy": 339.5, "scale": 6553.5}



@dataclass
class ReplicaOptions(SequenceOptions):
    """``dataset.options`` of the ``replica`` format (see the module docstring)."""

    #: overrides of ``fx, fy, cx, cy, width, height`` (of ``cam_params.json`` or the defaults)
    intrinsics: Optional[Dict[str, Any]] = None
    #: depth PNG units per metre; None: ``cam_params.json``'s, else 6553.5
    depth_scale: Optional[float] = None

    def __post_init__(self) -> None:
        if self.depth_scale is not None and not self.depth_scale > 0:
            raise ValueError(f"depth_scale must be positive, got {self.depth_scale}")




def read_cam_params(folder: Path) -> Tuple[Intrinsics, float, Optional[Path]]:
    """Intrinsics and depth scale from ``cam_params.json`` in ``folder`` or its parent, else the
    Replica defaults; also returns the file used (None for the defaults)."""
    for cand in (folder / "cam_params.json", folder.parent / "cam_params.json"):
        if not cand.is_file():
            continue
        try:
            cam = json.loads(cand.read_text())["camera"]
            vals = {k: float(cam[k]) for k in ("w", "h", "fx", "fy", "cx", "cy")}
            scale = float(cam.get("scale", DEFAULT_CAMERA["scale"]))
        except (OSError, ValueError, KeyError, TypeError) as e:
            raise DatasetError(
                f"camera file '{cand}' is not a valid cam_params.json ({type(e).__name__}: {e})"
            ) from None
        if not scale > 0:
            raise DatasetError(f"camera file '{cand}': depth scale must be positive, got {scale}")
        intr = Intrinsics(
            fx=vals["fx"], fy=vals["fy"], cx=vals["cx"], cy=vals["cy"], width=int(vals["w"]), height=int(vals["h"])
        )
        return intr, scale, cand
    d = DEFAULT_CAMERA
    return Intrinsics(fx=d["fx"], fy=d["fy"], cx=d["cx"], cy=d["cy"], width=d["w"], height=d["h"]), d["scale"], None


def read_replica_traj(path: Path) -> np.ndarray:
    """``traj.txt`` as ``(N, 4, 4)`` float64 ``T_world_cam``.

    Replica's matrices are camera-to-world in OpenCV axes already (NICE-SLAM flips the y and z
    axes to OpenGL for its own renderer on load; we keep OpenCV), so this is a parse plus checks:
    every non-empty line holds 16 numbers forming a rigid transform, else ``DatasetError`` naming
    the line.
    """
    try:
        lines = path.read_text().splitlines()
    except OSError as e:
        raise DatasetError(f"trajectory '{path}' cannot be read: {e.strerror}") from None
    poses: List[np.ndarray] = []
    for lineno, line in enumerate(lines, start=1):
        fields = line.split()
        if not fields:
            continue
        if len(fields) != 16:
            raise DatasetError(f"{path}:{lineno}: expected 16 numbers (a row-major 4x4 matrix), got {len(fields)}")
        try:
            T = np.array([float(f) for f in fields], dtype=np.float64).reshape(4, 4)
        except ValueError:
            raise DatasetError(f"{path}:{lineno}: not a number in {line.strip()[:60]!r}") from None
        if not is_rigid(T):
            raise DatasetError(f"{path}:{lineno}: the matrix is not a rigid 4x4 transform")
        poses.append(T)
    return np.stack(poses) if poses else np.zeros((0, 4, 4))


def frame_files(results: Path) -> Tuple[List[int], List[Path], List[Path]]:
    """Frame numbers, colour files and depth files of ``results/``, sorted by number.

    Raises ``DatasetError`` for a missing ``results/`` folder, no frames, or a colour frame without
    its depth file (naming it).
    """
    if not results.is_dir():
        raise DatasetError(f"Replica scene has no 'results' folder: '{results}' does not exist")
    found = numbered_files(results, (".jpg", ".jpeg", ".png"), prefix="frame")
    if not found:
        raise DatasetError(f"no frames in '{results}' (expected frame000000.jpg, depth000000.png, ...)")
    numbers = sorted(found)
    depths = []
    for n in numbers:
        d = results / f"depth{n:06d}.png"
        if not d.is_file():
            raise DatasetError(f"depth image '{d}' is missing (colour '{found[n]}' has no depth)")
        depths.append(d)
    return numbers, [found[n] for n in numbers], depths


class ReplicaSequence(FrameSequence):
    """A Replica (NICE-SLAM layout) scene folder; see the module docstring for the layout."""

    def __init__(
        self,
        folder: Path,
        name: str,
        options: ReplicaOptions,
    ) -> None:
        folder = dataset_folder(folder)
        self.folder = folder
        intr, scale, self.cam_params_path = read_cam_params(folder)
        intr = intrinsics_override(intr, options.intrinsics, f"Replica scene '{folder}'")
        if options.depth_scale is not None:
            scale = options.depth_scale
        self.depth_scale = scale
        self.frame_numbers, self._color_files, self._depth_files = frame_files(folder / "results")
        traj = folder / "traj.txt"
        if traj.is_file():
            poses = read_replica_traj(traj)
            if len(poses) != len(self.frame_numbers):
                raise DatasetError(
                    f"trajectory '{traj}' has {len(poses)} poses but '{folder / 'results'}' has "
                    f"{len(self.frame_numbers)} frames"
                )
            self._poses = poses
        self._class_dir = folder / "semantic_class"
        self._instance_dir = folder / "semantic_instance"
        super().__init__(name, intr, has_poses=self._poses is not None, options=options)

    @property
    def has_semantics(self) -> bool:
        """True when the scene has a ``semantic_class`` folder (Semantic-NeRF naming)."""
        return self._class_dir.is_dir()

    def _num_raw(self) -> int:
        return len(self.frame_numbers)

    def _load_raw(self, raw_index: int) -> RGBDFrame:
        n = self.frame_numbers[raw_index]
        dpath = self._depth_files[raw_index]
        rgb, depth = read_rgbd(self._color_files[raw_index], dpath, self.depth_scale, self.intrinsics)
        labels = {}
        for folder, kind in ((self._class_dir, "semantic_class"), (self._instance_dir, "semantic_instance")):
            labels[kind] = None
            if folder.is_dir():
                lpath = folder / f"{kind}_{n}.png"
                arr = read_labels(lpath)
                if arr.shape != depth.shape:
                    raise DatasetError(
                        f"label image '{lpath}' is {arr.shape[1]}x{arr.shape[0]} but depth '{dpath}' is "
                        f"{depth.shape[1]}x{depth.shape[0]}"
                    )
                labels[kind] = arr
        semantic, instance = labels["semantic_class"], labels["semantic_instance"]
        return self._frame(raw_index, rgb, depth, n / self.fps, semantic=semantic, instance=instance)


@register_format("replica", ReplicaOptions)
def load_replica(folder: Optional[Path], name: str, options: ReplicaOptions) -> ReplicaSequence:
    """Open a Replica scene folder with ``ReplicaOptions``."""
    if folder is None:
        raise DatasetError(f"Replica scene '{name}' needs a folder")
    return ReplicaSequence(Path(folder), name, options)
