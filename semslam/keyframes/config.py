"""Keyframe manager section of the config."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import List, Literal

from semslam.errors import ConfigError


@dataclass
class KeyframesConfig:
    """Keyframe store and subspace settings.

    - ``subspace_size``: edge of the cubic subspaces in metres (the paper's 5 m).
    - ``near`` / ``far``: depth range (m) of the frustum used for a keyframe without valid depth;
      ``near`` is also where the free-space part of every ray starts.
    - ``stride``: pixel stride of the depth subsampling used for assignment (every stride-th row
      and column); the manager keeps only these back-projected points per keyframe.
    - ``margin``: metres; each network covers its cube grown by ``margin`` and a keyframe also
      goes to a subspace whose grown cube holds its pixels, so neighbouring networks overlap where
      their meshes meet, and a room up to ``subspace_size + 2 margin`` fits one network. 0.5 m:
      with 0.25 m the 5.2 m side of ``synthetic/room0`` fitted with 5 cm to spare, and the drift of
      ORB-SLAM3's online poses before its loop closure pushed 5 % of the wall past it (a third
      network for that strip).
    - ``placement``: ``auto`` (cubes placed from the observed surface, square to the floor and
      walls), ``user`` (``cubes``: centres in the map frame) or ``lattice`` (the map frame's grid,
      a cube wherever a frustum reaches); see ``semslam.keyframes.grid``.
    - ``placement_keyframes``: ``auto`` places a map's grid once it has this many keyframes (or
      at the end of the stream); until then its keyframes wait (acknowledged, budgets kept).
    - ``min_share``: ``auto`` starts a further cube when at least this fraction of the map's
      observed surface lies in it and outside every existing cube.
    - ``keyframe_share``: a keyframe feeds each cube that holds at least this fraction of its pixels.
    - ``final_cubes``: ``auto`` at the end of the stream also places a cube for surface outside
      every cube below ``min_share`` (at least 0.5 m^2 of it in one lattice cell): the last views
      of a short run must not fall outside the map (``MapGrid.close_stream``).
    - ``reanchor_min_move_m`` / ``reanchor_max_residual``: a pose update (a loop closure) that moves
      a cube's keyframes by more than ``reanchor_min_move_m`` on average, and that one rigid motion
      explains to within ``reanchor_max_residual`` of that move, moves the cube (its grid frame, its
      network's surface) with them (``KeyframeManagerCore.reanchor_cubes``); 0 turns it off.
    - ``relearn_min_move_m``: a keyframe whose seen surface a pose update still moves by at least
      this much (mean, in its cube's grid frame, after any re-anchoring) is ``moved`` there: its
      network is owed ``runtime.iterations_per_moved_keyframe`` on it again; 0 turns it off.
    """

    subspace_size: float = 5.0
    near: float = 0.1
    far: float = 4.0
    stride: int = 16
    margin: float = 0.5
    placement: Literal["auto", "user", "lattice"] = "auto"
    cubes: List[List[float]] = field(default_factory=list)
    placement_keyframes: int = 3
    min_share: float = 0.05
    keyframe_share: float = 0.02
    final_cubes: bool = True
    reanchor_min_move_m: float = 0.01
    reanchor_max_residual: float = 0.5
    relearn_min_move_m: float = 0.01

    def __post_init__(self) -> None:
        if not self.subspace_size > 0:
            raise ConfigError(f"keyframes.subspace_size must be > 0, got {self.subspace_size}")
        if not 0 < self.near < self.far:
            raise ConfigError(f"keyframes.near and keyframes.far must satisfy 0 < near < far, "
                              f"got {self.near}, {self.far}")
        if self.stride < 1:
            raise ConfigError(f"keyframes.stride must be >= 1, got {self.stride}")
        if not 0 <= self.margin < self.subspace_size / 2:
            raise ConfigError(f"keyframes.margin must be in [0, subspace_size / 2), got {self.margin}")
        if self.placement == "user" and not self.cubes:
            raise ConfigError("keyframes.placement: user needs keyframes.cubes (a list of [x, y, z] centres)")
        for i, c in enumerate(self.cubes):
            if len(c) != 3:
                raise ConfigError(f"keyframes.cubes[{i}] must be [x, y, z], got {list(c)}")
        if self.placement_keyframes < 1:
            raise ConfigError(f"keyframes.placement_keyframes must be >= 1, got {self.placement_keyframes}")
        if self.relearn_min_move_m < 0:
            raise ConfigError(f"keyframes.relearn_min_move_m must be >= 0, got {self.relearn_min_move_m}")
        if self.reanchor_min_move_m < 0 or self.reanchor_max_residual < 0:
            raise ConfigError("keyframes.reanchor_min_move_m and keyframes.reanchor_max_residual must be >= 0, got "
                              f"{self.reanchor_min_move_m}, {self.reanchor_max_residual}")
        for name in ("min_share", "keyframe_share"):
            if not 0.0 <= getattr(self, name) < 1.0:
                raise ConfigError(f"keyframes.{name} must be in [0, 1), got {getattr(self, name)}")
