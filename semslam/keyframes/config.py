"""Keyframe manager section of the config."""

from __future__ import annotations

from dataclasses import dataclass

from semslam.errors import ConfigError


@dataclass
class KeyframesConfig:
    """Keyframe store and subspace settings.

    - ``subspace_size``: edge of the cubic subspaces in metres (the paper's 5 m).
    - ``near`` / ``far``: depth range (m) of the frustum used for a keyframe without valid depth;
      ``near`` is also where the free-space part of every ray starts.
    - ``stride``: pixel stride of the depth subsampling used for assignment (every stride-th row
      and column); the manager keeps only these back-projected points per keyframe.
    - ``margin``: metres; a keyframe also goes to a subspace whose cube grown by ``margin`` it
      touches, so neighbouring networks overlap where their meshes meet.
    """

    subspace_size: float = 5.0
    near: float = 0.1
    far: float = 4.0
    stride: int = 16
    margin: float = 0.1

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
