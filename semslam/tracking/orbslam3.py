"""The ``orbslam3`` tracker: RGB-D (or monocular) ORB-SLAM3 through the ``orbslam3-python`` binding.

The binding runs ORB-SLAM3's tracking in the calling thread and its local mapping and loop closing
in their own threads; after each frame this wrapper reads the state, the frame pose and the active
map's keyframe list and hands them to ``OrbSlam3Core`` (the bookkeeping, testable without the
binding). Input checks happen here, once: the vocabulary and settings files are checked before
ORB-SLAM3 reads them (it ends the process on a bad file instead of raising), and the first frame
with depth is checked for a metric scale.

Depth goes in as the frames carry it: float32 metres, with ``RGBD.DepthMapFactor: 1.0``.
"""

from __future__ import annotations

import os
import sys
import threading
import time
from collections import OrderedDict, deque
from pathlib import Path
from typing import Dict, List, Optional, Tuple

import numpy as np

from semslam.data.frame import RGBDFrame
from semslam.errors import DatasetError, SemslamError
from semslam.geometry import Intrinsics, invert_T, make_T
from semslam.tracking.base import TrackingOutput, TrackState
from semslam.tracking.config import OrbSlam3Config
from semslam.tracking.localize import localize_against, map_point_features
from semslam.tracking.orbslam3_core import BindingStep, CoreParams, OrbSlam3Core
from semslam.tracking.settings import OrbSettings, validate_settings, write_settings
from semslam.tracking.vocab import vocabulary_text_path

INSTALL_HINT = (
    "the orbslam3 tracker needs the ORB-SLAM3 binding: pip install --no-deps orbslam3-python==2.0.0 "
    "(and on Debian/Ubuntu: apt-get install libgl1 libglx0 libglu1-mesa libx11-6 libxext6)"
)

#: depth medians outside this range (metres) are not an indoor RGB-D camera in metres
DEPTH_MEDIAN_RANGE = (0.05, 20.0)
#: tracked frames whose map points are held (``map_points``): ORB-SLAM3 names a keyframe late
RECENT_POINTS = 16
#: monocular: the most untracked frames held (RGB only) to be localised against the next tracked
#: frame's map points (the frames before ORB-SLAM3's first map, a few in; about 0.9 MB each at VGA)
HELD_UNTRACKED = 60

# ORB-SLAM3 keeps process-wide state (its verbosity, the Atlas ids): one system at a time.
_LOCK = threading.Lock()
# ORB-SLAM3's Frame computes the camera's grid and intrinsics once per process, into static members,
# from the first frame it ever sees: a later system with another camera would track with the first
# camera's calibration. So a process serves one camera (the app runs the tracker in its own process).
_PROCESS_CAMERA: Dict[str, object] = {}


class StdoutTap:
    """Counts ORB-SLAM3's loop and merge announcements on the process's stdout (fd 1).

    ORB-SLAM3's loop-closing thread prints "*Loop detected" / "*Merge detected" and the binding
    exposes no other sign of it. fd 1 is pointed at a pipe; a thread reads it line by line, passes
    every byte on to the original stdout and counts the announcements. ``take()`` returns the count
    since the last call. ``close()`` restores fd 1.
    """

    MARKERS = (b"*Loop detected", b"*Merge detected")

    def __init__(self) -> None:
        sys.stdout.flush()
        self._saved = os.dup(1)
        r, w = os.pipe()
        os.dup2(w, 1)
        os.close(w)
        self._r = r
        self._count = 0
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._pump, name="orbslam3-stdout", daemon=True)
        self._thread.start()

    def _pump(self) -> None:
        buf = b""
        while True:
            chunk = os.read(self._r, 65536)
            if not chunk:
                break
            os.write(self._saved, chunk)
            buf += chunk
            *lines, buf = buf.split(b"\n")
            n = sum(1 for line in lines if any(m in line for m in self.MARKERS))
            if n:
                with self._lock:
                    self._count += n
        os.close(self._r)

    def take(self) -> int:
        with self._lock:
            n, self._count = self._count, 0
        return n

    def close(self) -> None:
        if self._saved < 0:
            return
        sys.stdout.flush()
        os.dup2(self._saved, 1)  # closes the pipe's write end: the reader sees EOF
        self._thread.join(timeout=2.0)
        os.close(self._saved)
        self._saved = -1


def import_binding():
    """The ``orbslam3`` module, or a one-line SemslamError saying how to install it."""
    try:
        import orbslam3
    except ImportError as exc:
        raise SemslamError(f"{INSTALL_HINT} ({exc})") from None
    if getattr(orbslam3, "System", None) is None or getattr(orbslam3, "TrackingResult", None) is None:
        raise SemslamError(INSTALL_HINT + " (the installed module lacks System/TrackingResult)")
    return orbslam3


def binding_available() -> bool:
    """True when the binding imports (for tests that skip without it)."""
    try:
        import_binding()
    except SemslamError:
        return False
    return True


def check_depth_scale(depth: np.ndarray, frame_index: int) -> None:
    """Raise DatasetError when ``depth: (H, W)`` does not look like metres (median of valid pixels)."""
    valid = depth[np.isfinite(depth) & (depth > 0)]
    if valid.size < 0.01 * depth.size:
        return  # too little depth to judge; the next frame will be checked
    med = float(np.median(valid))
    lo, hi = DEPTH_MEDIAN_RANGE
    if med > hi:
        raise DatasetError(
            f"frame {frame_index}: depth looks like millimetres (median {med:.0f}); the tracker needs float32 metres"
        )
    if med < lo:
        raise DatasetError(
            f"frame {frame_index}: depth median is {med:.4f} m, too small for metres (wrong depth scale?)"
        )


def orb_settings(cfg: OrbSlam3Config, fps: float) -> OrbSettings:
    """The ORB-SLAM3 parameters of a config section."""
    return OrbSettings(
        n_features=cfg.orb_features,
        scale_factor=cfg.orb_scale_factor,
        n_levels=cfg.orb_levels,
        ini_th_fast=cfg.fast_threshold,
        min_th_fast=cfg.fast_min_threshold,
        baseline_m=cfg.baseline,
        th_depth=cfg.depth_threshold,
        depth_map_factor=1.0,
        fps=fps,
        rgb=True,
    )


def core_params(cfg: OrbSlam3Config) -> CoreParams:
    """The bookkeeping thresholds of a config section."""
    return CoreParams(
        pose_update_translation=cfg.pose_update_translation,
        pose_update_rotation_deg=cfg.pose_update_rotation_deg,
        loop_min_keyframes=cfg.loop_min_keyframes,
        loop_min_translation=cfg.loop_min_translation,
        reject_loop_corrections=cfg.rejects_loop_corrections,
    )


class OrbSlam3Tracker:
    """The ``orbslam3`` backend of the ``Tracker`` protocol.

    ``work_dir`` receives the generated settings file (the run folder in the app). ``fps`` is the
    dataset's nominal rate (ORB-SLAM3 uses it for its relocalisation and keyframe timing rules).
    ``record`` keeps every binding snapshot in ``steps`` (for test fixtures: ``save_steps``).
    """

    def __init__(self, intrinsics: Intrinsics, config: Optional[OrbSlam3Config] = None,
                 work_dir: str | Path = ".", fps: float = 30.0, record: bool = False,
                 map_points: bool = False) -> None:
        self.config = config or OrbSlam3Config()
        self.intrinsics = intrinsics
        orbslam3 = import_binding()
        self._states = {
            orbslam3.TrackingState.OK: TrackState.OK,
            orbslam3.TrackingState.RECENTLY_LOST: TrackState.RECENTLY_LOST,
            orbslam3.TrackingState.LOST: TrackState.LOST,
        }
        self.vocabulary_path = vocabulary_text_path(self.config.vocabulary)
        monocular = self.config.monocular
        if self.config.settings_file is not None:
            self.settings_path = Path(self.config.settings_file)
            validate_settings(self.settings_path, monocular=monocular, intrinsics=intrinsics)
        else:
            self.settings_path = write_settings(work_dir, intrinsics, orb_settings(self.config, fps), monocular)
        sensor = orbslam3.Sensor.MONOCULAR if monocular else orbslam3.Sensor.RGBD
        self._camera = intrinsics.to_dict()
        camera = self._camera
        if _PROCESS_CAMERA.get("camera", camera) != camera:
            raise SemslamError(
                f"ORB-SLAM3 keeps the first camera's calibration for the whole process ({_PROCESS_CAMERA['camera']}); "
                f"run the tracker for another camera ({camera}) in a new process"
            )
        if not _LOCK.acquire(blocking=False):
            raise SemslamError("only one orbslam3 tracker can run in a process at a time")
        self._locked = True
        try:
            self._system = orbslam3.System(str(self.vocabulary_path), str(self.settings_path), sensor)
            self._system.set_use_viewer(False)
            if not self._system.initialize():
                raise SemslamError(
                    f"ORB-SLAM3 rejected its inputs (vocabulary '{self.vocabulary_path}', settings "
                    f"'{self.settings_path}')"
                )
        except BaseException:
            self._release()
            raise
        self._core = OrbSlam3Core(core_params(self.config))
        self._tap = StdoutTap() if self.config.loop_signal == "log" else None
        self._depth_checked = monocular
        self._last_t: Optional[float] = None
        self.steps: Optional[List[BindingStep]] = [] if record else None
        #: frame index -> (points_cam (N, 3) float32, uv (N, 2) float32) of the last RECENT_POINTS
        #: tracked frames (``map_points``: a keyframe is reported a frame or two late)
        self._points: Optional["OrderedDict[int, Tuple[np.ndarray, np.ndarray]]"] = (
            OrderedDict() if map_points else None)
        #: monocular: ``(index, timestamp, rgb)`` of the frames since the last tracked one
        self._untracked: "deque[Tuple[int, float, np.ndarray]]" = deque(maxlen=HELD_UNTRACKED)
        #: frames given a pose after the fact (``localize_against``), and those it failed on or dropped
        self.localized = 0
        self.not_localized = 0
        self._closed = False

    # --- Tracker protocol ---------------------------------------------------------------------
    def track(self, frame: RGBDFrame) -> TrackingOutput:
        """Track one frame (RGB, and depth unless monocular)."""
        if self._closed:
            raise RuntimeError("track() after close()")
        if (frame.width, frame.height) != (self.intrinsics.width, self.intrinsics.height):
            raise DatasetError(
                f"frame {frame.index} is {frame.width}x{frame.height}, the tracker was set up for "
                f"{self.intrinsics.width}x{self.intrinsics.height}"
            )
        if self._last_t is not None and not frame.timestamp > self._last_t:
            raise DatasetError(f"frame {frame.index}: timestamp {frame.timestamp} is not after {self._last_t}")
        if not self._depth_checked and np.any(frame.depth > 0):
            check_depth_scale(frame.depth, frame.index)
            self._depth_checked = bool(np.count_nonzero(frame.depth > 0) >= 0.01 * frame.depth.size)
        self._last_t = float(frame.timestamp)
        _PROCESS_CAMERA.setdefault("camera", self._camera)  # the first frame fixes ORB-SLAM3's statics
        rgb = np.ascontiguousarray(frame.rgb)
        if self.config.monocular:
            result = self._system.process_mono_enhanced(rgb, float(frame.timestamp))
        else:
            depth = np.ascontiguousarray(frame.depth, dtype=np.float32)
            result = self._system.process_rgbd_enhanced(rgb, depth, float(frame.timestamp))
        state = self._states.get(result.state, TrackState.NOT_INITIALIZED)
        T_cw = self._system.get_frame_pose() if state == TrackState.OK else None
        if self.config.monocular and T_cw is None:
            if len(self._untracked) == self._untracked.maxlen:
                self.not_localized += 1  # the oldest held frame is dropped
            self._untracked.append((frame.index, float(frame.timestamp), rgb))
        if self._points is not None and T_cw is not None:
            self._points[frame.index] = self._tracked_points(np.asarray(T_cw, dtype=np.float64))
            while len(self._points) > RECENT_POINTS:
                self._points.popitem(last=False)
        # the announcement first: ORB-SLAM3 prints it before it starts moving poses, so a snapshot
        # taken after it seldom holds a correction announced only at the next frame (the pipe can
        # lag, which is why OrbSlam3Core keeps the poses of the snapshot before the last)
        signals = None if self._tap is None else self._tap.take()
        keyframes = self._keyframe_snapshot()
        step = BindingStep(frame.index, float(frame.timestamp), state,
                           None if T_cw is None else np.asarray(T_cw, dtype=np.float64), keyframes, signals)
        if self.steps is not None:
            self.steps.append(step)
        out = self._core.step(step)
        if self._untracked and T_cw is not None:
            self._localize_untracked(rgb, np.asarray(T_cw, dtype=np.float64))
        return out

    def _localize_untracked(self, rgb: np.ndarray, T_cam_world: np.ndarray) -> None:
        """Give the held untracked frames a pose by PnP against the map points the frame just
        tracked (``rgb``, at ``T_cam_world``) sees; those it fails on keep none."""
        pc, uv = self._tracked_points(T_cam_world)
        ref = map_point_features(rgb, pc, uv)  # once: every held frame matches the same features
        T_world_ref = invert_T(T_cam_world)
        for index, timestamp, held in self._untracked:
            T_ref_cam = localize_against(held, ref, self.intrinsics)
            if T_ref_cam is None:
                self.not_localized += 1
                continue
            self._core.add_localized(index, timestamp, T_world_ref @ T_ref_cam)
            self.localized += 1
        self._untracked.clear()

    def _tracked_points(self, T_cam_world: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        """The map points the current frame tracks: ``(points_cam (N, 3) float32, uv (N, 2) float32)``,
        moved into its camera frame by ``T_cam_world: (4, 4)`` (the binding gives map-frame points
        with the pixel of their keypoint)."""
        pairs = self._system.get_current_points()
        if not pairs:
            return np.zeros((0, 3), np.float32), np.zeros((0, 2), np.float32)
        pw = np.array([p for p, _ in pairs], dtype=np.float64).reshape(-1, 3)
        uv = np.array([q for _, q in pairs], dtype=np.float32).reshape(-1, 2)
        pc = pw @ T_cam_world[:3, :3].T + T_cam_world[:3, 3]
        return pc.astype(np.float32), uv

    def points_of(self, frame_index: int) -> Optional[Tuple[np.ndarray, np.ndarray]]:
        """The map points frame ``frame_index`` tracked (``(points_cam (N, 3), uv (N, 2))`` float32,
        its camera frame and pixels), while it is among the last ``RECENT_POINTS`` tracked frames
        and the tracker was made with ``map_points``; else None."""
        return None if self._points is None else self._points.get(int(frame_index))

    def finish(self) -> Optional[TrackingOutput]:
        """Poll the keyframe poses until ORB-SLAM3's loop closing and global BA have settled (no pose
        moved for ``settle_s``, at most ``finish_timeout_s``); their changes, merged into one output."""
        if self._closed:
            return None
        cfg = self.config
        outs: List[TrackingOutput] = []
        start = quiet_since = time.monotonic()
        while True:
            time.sleep(0.1)
            signals = None if self._tap is None else self._tap.take()
            keyframes = self._keyframe_snapshot()
            out = self._core.refresh(keyframes, signals)
            if out is None:
                return None
            now = time.monotonic()
            if out.pose_updates or out.events or out.removed_keyframes or signals:
                quiet_since = now
            outs.append(out)
            if now - quiet_since >= cfg.settle_s or now - start >= cfg.finish_timeout_s:
                outs.append(
                    self._core.refresh(keyframes, None if self._tap is None else 0, final=True)
                )  # reports an announced loop
                break
        merged = outs[0]
        for o in outs[1:]:
            merged.pose_updates.update(o.pose_updates)
            merged.removed_keyframes.extend(o.removed_keyframes)
            merged.events.extend(o.events)
        changed = merged.pose_updates or merged.events or merged.removed_keyframes
        return merged if changed else None

    def _keyframe_snapshot(self) -> List[Tuple[float, np.ndarray]]:
        """The active map's keyframes now: ``[(timestamp, T_world_kf (4, 4) float64), ...]``."""
        return [
            (float(t), make_T(np.asarray(R, dtype=np.float64), np.asarray(tv, dtype=np.float64).reshape(3)))
            for t, R, tv in self._system.get_keyframe_points()
        ]

    def trajectory(self) -> List[Tuple[float, np.ndarray, int]]:
        """Final ``(timestamp, T_world_cam, map_id)`` of every tracked frame (see OrbSlam3Core)."""
        return self._core.trajectory()

    def keyframe_poses(self) -> Dict[int, Tuple[float, np.ndarray, int]]:
        """Final ``keyframe id -> (timestamp, T_world_cam, map_id)``."""
        return self._core.keyframe_poses()

    @property
    def loop_closures(self) -> int:
        """Loop closures detected so far."""
        return self._core.loop_closures

    def close(self) -> None:
        """Stop ORB-SLAM3's threads (idempotent)."""
        if getattr(self, "_closed", True):
            return
        self._closed = True
        try:
            self._system.shutdown()
        finally:
            if self._tap is not None:
                self._tap.close()
            self._release()

    def _release(self) -> None:
        if getattr(self, "_locked", False):
            self._locked = False
            _LOCK.release()

    def __enter__(self) -> "OrbSlam3Tracker":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

