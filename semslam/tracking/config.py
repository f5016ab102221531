"""Tracking section of the config."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import List, Literal, Tuple

from semslam.errors import ConfigError


@dataclass
class GtTrackerConfig:
    """The ``gt`` stub tracker: replays reference poses, optionally perturbed and scripted.

    - Noise: ``translation_noise`` (m) / ``rotation_noise_deg`` are per-frame white noise sigmas;
      ``drift_translation`` (m) / ``drift_rotation_deg`` are per-frame random-walk sigmas (drift a
      loop closure corrects). All seeded by ``seed``.
    - Keyframes: the first tracked frame of each map, then every ``keyframe_every`` frames, or when
      the pose moved more than ``keyframe_translation`` (m) or ``keyframe_rotation_deg`` since the
      last keyframe (0 disables a rule).
    - ``lose_tracking``: ``[[start, end], ...]`` frame indices ``[start, end)`` lost; a new map starts
      at the first tracked frame after each.
    - ``loop_closures``: frame indices at which a loop closure snaps the active map's keyframes back
      to their reference poses (applied at the first tracked frame at or after each).
    """

    translation_noise: float = 0.0
    rotation_noise_deg: float = 0.0
    drift_translation: float = 0.0
    drift_rotation_deg: float = 0.0
    seed: int = 0
    keyframe_every: int = 10
    keyframe_translation: float = 0.1
    keyframe_rotation_deg: float = 10.0
    lose_tracking: List[Tuple[int, int]] = field(default_factory=list)
    loop_closures: List[int] = field(default_factory=list)

    def __post_init__(self) -> None:
        for name in ("translation_noise", "rotation_noise_deg", "drift_translation", "drift_rotation_deg",
                     "keyframe_translation", "keyframe_rotation_deg"):
            if getattr(self, name) < 0:
                raise ConfigError(f"tracking.gt.{name} must be >= 0, got {getattr(self, name)}")
        if self.keyframe_every < 0:
            raise ConfigError(f"tracking.gt.keyframe_every must be >= 0, got {self.keyframe_every}")
        for start, end in self.lose_tracking:
            if not 0 <= start < end:
                raise ConfigError(f"tracking.gt.lose_tracking: [{start}, {end}] must satisfy 0 <= start < end")
        for f in self.loop_closures:
            if f < 0:
                raise ConfigError(f"tracking.gt.loop_closures: frame {f} must be >= 0")


@dataclass
class TrackingConfig:
    """Which tracker backend runs, and its settings."""

    backend: Literal["gt", "orbslam3"] = "gt"
    gt: GtTrackerConfig = field(default_factory=GtTrackerConfig)
