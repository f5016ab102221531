"""The frame type every loader returns."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np


@dataclass
class RGBDFrame:
    """One RGB-D frame in the project's conventions.

    - ``rgb``: (H, W, 3) uint8 RGB.
    - ``depth``: (H, W) float32 metres, 0 = invalid.
    - ``semantic``: optional (H, W) int32 class ids, 0 = unknown.
    - ``instance``: optional (H, W) int32 instance ids, 0 = none.
    - ``T_world_cam``: optional (4, 4) float64 reference pose, camera-to-world, OpenCV axes.
    - ``index``: position in the (strided) sequence; ``timestamp``: seconds.
    """

    index: int
    timestamp: float
    rgb: np.ndarray
    depth: np.ndarray
    semantic: Optional[np.ndarray] = None
    instance: Optional[np.ndarray] = None
    T_world_cam: Optional[np.ndarray] = None

    def __post_init__(self) -> None:
        from semslam.errors import DatasetError

        if self.rgb.dtype != np.uint8 or self.rgb.ndim != 3 or self.rgb.shape[2] != 3:
            raise DatasetError(
                f"frame {self.index}: rgb must be (H, W, 3) uint8, got {self.rgb.shape} {self.rgb.dtype}"
            )
        if self.depth.ndim != 2:
            raise DatasetError(f"frame {self.index}: depth must be (H, W), got {self.depth.shape}")
        if self.depth.shape != self.rgb.shape[:2]:
            raise DatasetError(
                f"frame {self.index}: colour is {self.rgb.shape[1]}x{self.rgb.shape[0]} "
                f"but depth is {self.depth.shape[1]}x{self.depth.shape[0]}"
            )
        if self.depth.dtype != np.float32:
            self.depth = self.depth.astype(np.float32)
        for name in ("semantic", "instance"):
            arr = getattr(self, name)
            if arr is not None:
                if arr.shape != self.depth.shape:
                    raise DatasetError(f"frame {self.index}: {name} is {arr.shape}, expected {self.depth.shape}")
                if arr.dtype != np.int32:
                    setattr(self, name, arr.astype(np.int32))
        if self.T_world_cam is not None:
            self.T_world_cam = np.asarray(self.T_world_cam, dtype=np.float64)

    @property
    def height(self) -> int:
        return int(self.depth.shape[0])

    @property
    def width(self) -> int:
        return int(self.depth.shape[1])
