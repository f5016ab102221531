"""Where the subspace grid sits in each map's frame (a pure helper of the keyframe manager).

``semslam.keyframes`` cuts space into cubes ``[key * size, (key + 1) * size)`` of its own frame.
With ``runtime.subspace_anchor: world`` that frame is the map's frame. With ``first_keyframe``
(the default) the grid of each map is shifted so that the map's first keyframe camera sits at
the centre of cube (0, 0, 0): a room that straddles the world origin then needs fewer cubes
(a grid corner at the origin would cut a centred room into eight). The manager hands the core
poses in the grid frame and gives workers world-frame centres and bounds.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Dict, Tuple

import numpy as np

from semslam.keyframes.subspace import SubspaceKey, subspace_bounds, subspace_center


@dataclass
class SubspaceGrid:
    size: float
    anchor: str = "first_keyframe"  # or "world"
    origins: Dict[int, np.ndarray] = field(default_factory=dict)  # map id -> grid origin in the map frame

    def anchor_map(self, map_id: int, T_world_cam: np.ndarray) -> np.ndarray:
        """The grid origin of ``map_id``, fixed by its first keyframe (``T_world_cam (4, 4)``)."""
        if map_id not in self.origins:
            if self.anchor == "world":
                self.origins[map_id] = np.zeros(3)
            else:
                self.origins[map_id] = np.asarray(T_world_cam, np.float64)[:3, 3] - self.size / 2.0
        return self.origins[map_id]

    def origin(self, map_id: int) -> np.ndarray:
        return self.origins.get(map_id, np.zeros(3))

    def to_grid(self, map_id: int, T_world_cam: np.ndarray) -> np.ndarray:
        """A map-frame pose ``(4, 4)`` in the grid frame (translated by minus the origin)."""
        T = np.array(T_world_cam, dtype=np.float64)
        T[:3, 3] -= self.origin(map_id)
        return T

    def to_world(self, map_id: int, T_grid_cam: np.ndarray) -> np.ndarray:
        T = np.array(T_grid_cam, dtype=np.float64)
        T[:3, 3] += self.origin(map_id)
        return T

    def center(self, map_id: int, key: SubspaceKey) -> np.ndarray:
        """World (map-frame) centre ``(3,)`` of cube ``key`` of ``map_id``."""
        return self.origin(map_id) + subspace_center(key, self.size)

    def bounds(self, map_id: int, key: SubspaceKey) -> Tuple[np.ndarray, np.ndarray]:
        """World (map-frame) ``(min, max)`` corners of cube ``key`` of ``map_id``."""
        lo, hi = subspace_bounds(key, self.size)
        o = self.origin(map_id)
        return lo + o, hi + o
