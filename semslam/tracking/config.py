"""Tracking section of the config."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import List, Literal, Optional, Tuple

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
    - ``returns``: ``[[frame, map], ...]``: at the first tracked frame at or after ``frame`` the
      tracker relocalises in the earlier map ``map`` (a MAP_RETURN event; after a loss it returns
      there instead of starting a new map); the map that was active becomes non-active.
    - ``merges``: ``[[frame, map], ...]``: at the first tracked frame at or after ``frame`` the active
      map is welded into the earlier map ``map`` (as ORB-SLAM3 merges, keeping the older map): a
      MAP_MERGE event, and the active map's keyframes move into ``map``'s frame (pose updates).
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
    returns: List[Tuple[int, int]] = field(default_factory=list)
    merges: List[Tuple[int, int]] = field(default_factory=list)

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
        for name in ("returns", "merges"):
            for ret in getattr(self, name):
                if len(ret) != 2 or ret[0] < 0 or ret[1] < 0:
                    raise ConfigError(f"tracking.gt.{name}: {list(ret)} must be [frame >= 0, map >= 0]")


@dataclass
class OrbSlam3Config:
    """The ``orbslam3`` backend (ORB-SLAM3 through the ``orbslam3-python`` binding).

    - ``vocabulary``: a DBoW2 text vocabulary (``.txt`` or ``.txt.gz``, e.g. the official ORBvoc.txt);
      None = the one shipped with semslam (trained on the project's synthetic scenes).
    - ``settings_file``: an ORB-SLAM3 v1.0 settings file to use as is; None = generated from the
      dataset's intrinsics into the run folder (the ORB parameters below then apply).
    - ``monocular``: RGB only (scale unknown; evaluate with Sim3). Its poses and map points are
      rescaled once, at the map's first tracked frame (``semslam.tracking.scale``): ``scale``
      ``map_points`` (default) makes the median depth of the map points that frame sees
      ``assumed_depth_m`` metres (ORB-SLAM3 sets it to 1 unit), so the map's cubes, near/far and
      truncation distances, given in metres, fit a room; ``depth`` takes metres from the measured
      depth at those points (the first ``scale_frames`` frames' depth reaches the tracker for it,
      also in a run that maps without depth).
    - ``baseline`` (m) and ``depth_threshold`` (baselines): ORB-SLAM3's ``Stereo.b`` / ``Stereo.ThDepth``;
      points deeper than their product count as far. The default 0.08 m x 20 = 1.6 m (not
      ORB-SLAM3's usual 3.2 m) keeps keyframes coming: ORB-SLAM3 inserts one when fewer than 100
      close points are tracked while more than 70 new close ones are seen, a rule that never fires
      when nearly every point of an indoor view counts as close (synthetic/room0 then got 16
      keyframes in 300 frames and drifted 4-12 cm; with 1.6 m about 55 and 2 cm; 7-Scenes 2.8 -> 2.2 cm).
    - Bookkeeping thresholds: a keyframe moved by more than ``pose_update_translation`` (m) or
      ``pose_update_rotation_deg`` is sent as a pose update; at least ``loop_min_keyframes`` keyframes
      moved by more than ``loop_min_translation`` (m) at once make a loop closure when
      ``loop_signal`` is ``poses``; with ``log`` (default) ORB-SLAM3's own "Loop detected" output
      (read from the process's stdout, passed through unchanged) says when a loop closed.
    - ``loop_correction``: what becomes of the poses when ORB-SLAM3 corrects a loop (or merges
      maps): ``apply`` reports its corrected poses; ``reject`` keeps every keyframe at its pose from
      before the correction and carries later poses by the nearest such keyframe (``OrbSlam3Core``),
      so the map stays as it was before the loop; it needs ``loop_signal: log``. ``auto`` (default):
      ``reject`` monocular, ``apply`` with depth. Monocular on synthetic/room0
      (``tools/bench_tracking.py --dataset synthetic/room0 --monocular --no-app --pace-s 0.1
      --repeat 3 [--tracker-set loop_correction=apply]``): Sim(3) ATE 1.40-1.92 cm rejected, 1.86-2.79
      cm applied, and 2.6-28 cm applied in 5 earlier recorded runs (whose keyframes were 0.7-2.1 cm off
      just before the loop); RGB-D corrects the same loop well. (ORB-SLAM3's own ``loopClosing: 0``
      crashes this binding's loop-closing thread, so it is not offered.)
    - End of stream: ORB-SLAM3 closes a loop and runs its global BA in background threads, often
      after the last frame (synthetic/room0 announces its loop in the last few frames; the
      correction lands a second or two later). ``finish`` polls the keyframe poses until none moved
      for ``settle_s`` seconds (at most ``finish_timeout_s``), so the final trajectory and the map
      get the correction.
    """

    vocabulary: Optional[str] = None
    settings_file: Optional[str] = None
    monocular: bool = False
    scale: Literal["map_points", "depth"] = "map_points"
    assumed_depth_m: float = 2.0
    scale_frames: int = 30
    orb_features: int = 1000
    orb_scale_factor: float = 1.2
    orb_levels: int = 8
    fast_threshold: int = 20
    fast_min_threshold: int = 7
    baseline: float = 0.08
    depth_threshold: float = 20.0
    pose_update_translation: float = 1e-4
    pose_update_rotation_deg: float = 0.01
    loop_min_keyframes: int = 5
    loop_min_translation: float = 0.02
    loop_signal: Literal["log", "poses"] = "log"
    loop_correction: Literal["auto", "apply", "reject"] = "auto"
    settle_s: float = 2.0
    finish_timeout_s: float = 30.0

    @property
    def rejects_loop_corrections(self) -> bool:
        """Whether ``loop_correction`` resolves to ``reject`` (``auto``: monocular, when announced)."""
        if self.loop_correction == "auto":
            return self.monocular and self.loop_signal == "log"
        return self.loop_correction == "reject"

    def __post_init__(self) -> None:
        if self.scale not in ("map_points", "depth"):
            raise ConfigError(f"tracking.orbslam3.scale must be map_points or depth, got {self.scale!r}")
        if self.scale_frames < 1:
            raise ConfigError(f"tracking.orbslam3.scale_frames must be >= 1, got {self.scale_frames}")
        for name in ("baseline", "depth_threshold", "loop_min_translation", "settle_s", "finish_timeout_s",
                     "assumed_depth_m"):
            if getattr(self, name) <= 0:
                raise ConfigError(f"tracking.orbslam3.{name} must be > 0, got {getattr(self, name)}")
        for name in ("pose_update_translation", "pose_update_rotation_deg"):
            if getattr(self, name) < 0:
                raise ConfigError(f"tracking.orbslam3.{name} must be >= 0, got {getattr(self, name)}")
        if self.loop_correction not in ("auto", "apply", "reject"):
            raise ConfigError(f"tracking.orbslam3.loop_correction must be auto, apply or reject, got "
                              f"{self.loop_correction!r}")
        if self.loop_correction == "reject" and self.loop_signal != "log":
            raise ConfigError("tracking.orbslam3.loop_correction: reject needs loop_signal: log (the announcement "
                              "says when to keep the poses)")
        if self.orb_features < 100:
            raise ConfigError(f"tracking.orbslam3.orb_features must be >= 100, got {self.orb_features}")
        if self.loop_min_keyframes < 1:
            raise ConfigError(f"tracking.orbslam3.loop_min_keyframes must be >= 1, got {self.loop_min_keyframes}")


@dataclass
class TrackingConfig:
    """Which tracker backend runs, and its settings."""

    backend: Literal["gt", "orbslam3"] = "orbslam3"
    gt: GtTrackerConfig = field(default_factory=GtTrackerConfig)
    orbslam3: OrbSlam3Config = field(default_factory=OrbSlam3Config)
