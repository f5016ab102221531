"""The tracker process: frames in, poses, keyframes, pose updates and map events out.

It runs one ``Tracker`` backend (``gt`` or ``orbslam3``), puts each keyframe's images into the
keyframe store (shared memory, spilling to the run folder past its RAM budget; this process owns
and unlinks it), and sends to the keyframe manager, in order: map events, removed keyframes,
pose updates, the new keyframe. It publishes every frame's pose (and every n-th frame's images,
downscaled) to the viewer.

A backend may name a keyframe a frame or two late (ORB-SLAM3 decides in its mapping thread): the
images and pose of the frame it names are kept for the last ``RECENT_FRAMES`` frames. Every Atlas
event (new map, return to a map, reset, loop closure, merge) is a run.log line through the
orchestrator (``loop closure moved N keyframes``); loop closures, maps and merges are counted
(``summary``: ``maps`` left at the end, ``maps_started``, ``merges``).

Pace: in realtime mode it never waits for mapping. Otherwise, before handing over a keyframe it
waits until the manager acknowledged the previous one (every worker that got it spent its
iteration budget): lossless backpressure from mapping to tracking.

At the end of the stream the backend's background optimisation is let settle (``Tracker.finish``:
ORB-SLAM3 often closes the loop in the last frames) and what it changed is sent like any frame's.

Run-folder files: ``trajectory_online.txt`` grows by one line per tracked frame and ``frames.txt``
by one line per frame (index, timestamp, map, state, keyframe flag), both flushed so a crash keeps
them; ``trajectory.txt`` and ``keyframes.txt`` (the backend's final poses), ``merges.json`` (each
map a merge absorbed and the map it is part of) and ``reference.txt`` (the frames' reference poses,
when the dataset has them) are written at the end of the stream, or at stop.
"""

from __future__ import annotations

import time
from collections import OrderedDict
from typing import Dict, Optional, Set, Tuple

import numpy as np

from semslam.data.frame import RGBDFrame
from semslam.geometry import Intrinsics, invert_T, transform_points
from semslam.ipc.arrays import to_array
from semslam.ipc.errors import StaleSlotError
from semslam.ipc.keyframe_store import KeyframeStore
from semslam.ipc.messages import (
    FrameMsg,
    KeyframeMsg,
    KeyframeRemovedMsg,
    MapEventMsg,
    PoseUpdatesMsg,
    PreviewMsg,
    TrackMsg,
)
from semslam.ipc.shm import FrameRing
from semslam.tracking.base import MapEventKind
from semslam.writes import WriteError
from semslam_app import runfolder
from semslam_app.appnode import AppNode
from semslam_app.messages import EndOfStreamMsg, KeyframeAckMsg, RunLogMsg

#: frames kept for keyframes the backend reports late (ORB-SLAM3: one or two frames)
RECENT_FRAMES = 16


class RecentFrames:
    """The last ``size`` frames with the pose each was tracked at, so a keyframe the backend
    reports a few frames late still gets the images and pose of the frame it names."""

    def __init__(self, size: int = RECENT_FRAMES) -> None:
        self.size = size
        self._frames: "OrderedDict[int, Tuple[RGBDFrame, Optional[np.ndarray]]]" = OrderedDict()

    def add(self, frame: RGBDFrame, T_world_cam: Optional[np.ndarray]) -> None:
        """Hold ``frame`` and its tracked pose (None when it was not tracked)."""
        self._frames[frame.index] = (frame, T_world_cam)
        while len(self._frames) > self.size:
            self._frames.popitem(last=False)

    def keyframe_source(self, out, keyframe_pose) -> Optional[Tuple[RGBDFrame, np.ndarray]]:
        """The frame ``out.keyframe_id`` names and its pose: ``out``'s own pose for this frame;
        for an earlier frame the backend's current pose of that keyframe (``keyframe_pose(id)``,
        None if unknown), else the pose it was tracked at. None when nothing became a keyframe,
        the frame is no longer held, or it has no pose."""
        if not out.is_keyframe:
            return None
        held = self._frames.get(out.keyframe_id)
        if held is None:
            return None
        frame, T_tracked = held
        if out.keyframe_id == out.frame_index:
            T = out.T_world_cam
        else:
            known = keyframe_pose(out.keyframe_id)
            T = known if known is not None else T_tracked
        return (frame, T) if T is not None else None


def feeds_mapper(index: int, tracked: bool, keyframe_id: Optional[int], heldout_every: int) -> bool:
    """``mapping.frames: all``: whether frame ``index`` goes to the mapper as a frame of its own:
    tracked, not the keyframe its own output reports (that one goes as a keyframe), and not held out
    (every ``heldout_every``-th frame, counted from ``heldout_every - 1``, stays out for the
    held-out evaluation; 1: none does)."""
    if not tracked or keyframe_id == index:
        return False
    every = max(1, int(heldout_every))
    return every == 1 or index % every != every - 1


def final_frame_poses(trajectory, fed: Dict[float, int], keyframe_ids: Set[int],
                      frame_maps: Dict[int, int]) -> Dict[int, Dict[int, np.ndarray]]:
    """``{map id: {frame id: (4, 4) T_world_cam}}``: the final pose of every frame fed to the mapper
    (``fed``: timestamp rounded to 1 us -> id) that is no keyframe of the tracker (``keyframe_ids``:
    those get their updates as keyframes), from ``trajectory`` ``[(t, T_world_cam, map id), ...]``;
    a frame's map is ``frame_maps[id]`` (the one it was sent in), else the trajectory's."""
    by_map: Dict[int, Dict[int, np.ndarray]] = {}
    for t, T, m in trajectory:
        k = fed.get(round(float(t), 6))
        if k is not None and k not in keyframe_ids:
            by_map.setdefault(frame_maps.get(k, m), {})[k] = np.asarray(T, dtype=np.float64)
    return by_map


def make_tracker(cfg, intrinsics: Intrinsics, run_dir, fps: float):
    """The configured ``Tracker`` backend."""
    if cfg.tracking.backend == "gt":
        from semslam.tracking.gt import GtTracker

        return GtTracker(cfg.tracking.gt)
    from semslam.tracking.orbslam3 import OrbSlam3Tracker

    oc = cfg.tracking.orbslam3
    # map points: they place a depth-free keyframe in its subspaces, and scale a monocular map
    tracker = OrbSlam3Tracker(intrinsics, oc, work_dir=run_dir, fps=fps,
                              map_points=oc.monocular or not cfg.mapping.use_depth)
    if oc.monocular:
        from semslam.tracking.scale import ScaledTracker

        return ScaledTracker(tracker, oc.scale, oc.assumed_depth_m)
    return tracker


def _downscale(img: np.ndarray, factor: float, nearest: bool) -> np.ndarray:
    import cv2

    if factor >= 1.0:
        return img
    h, w = img.shape[:2]
    size = (max(1, int(round(w * factor))), max(1, int(round(h * factor))))
    return cv2.resize(img, size, interpolation=cv2.INTER_NEAREST if nearest else cv2.INTER_AREA)


class TrackerNode(AppNode):
    def setup(self) -> None:
        self.tracker = make_tracker(self.cfg, self.intrinsics, self.run_dir, self.fps)
        self.realtime = self.cfg.runtime.realtime
        self.store = KeyframeStore.create(self.endpoints.keyframe_prefix, self.run_dir / runfolder.SPILL,
                                          self.cfg.transport.keyframe_ram_bytes)
        self.frames_in = self.pull(self.endpoints.frames)
        self.to_manager = self.push(self.endpoints.tracker, bind=True)
        self.acks_in = self.pull(self.spec.tracker_acks, bind=True)
        self.viewer = self.pub(self.endpoints.viewer) if self.cfg.viewer.mode != "none" else None
        self.ring: Optional[FrameRing] = None
        self.online = runfolder.LineFile(self.run_dir / runfolder.TRAJECTORY_ONLINE)
        self.frame_log = runfolder.LineFile(self.run_dir / runfolder.FRAMES)
        self.frame_log.write("# index timestamp map_id state keyframe\n")
        self.reference = []  # (timestamp, reference T_world_cam) of every frame that has one
        self.pending_acks: Set[int] = set()
        self.kf_map: Dict[int, int] = {}
        self.maps: Set[int] = set()
        self.merged: Set[int] = set()  # maps absorbed by a merge
        self.merged_into: Dict[int, int] = {}  # absorbed map -> the map it is part of now
        self.frames = self.tracked = self.dropped = 0
        self.track_s = 0.0  # time inside the backend's track()
        self.loop_closures = 0
        self.recent = RecentFrames()
        self.said_scales: Set[int] = set()  # maps whose scale (monocular) run.log has
        self.send_points = not self.cfg.mapping.use_depth and hasattr(self.tracker, "points_of")
        # mapping.frames all: every tracked frame feeds the mapper (but the held-out ones)
        self.all_frames = self.cfg.mapping.frames == "all"
        self._last_tracked: Optional[Tuple[int, np.ndarray]] = None  # (index, T_world_cam)
        self.fed: Dict[float, int] = {}  # timestamp (1 us) -> index of every frame sent to the manager
        if self.all_frames:
            self.notify(RunLogMsg(role=self.role, line=(
                "mapping.frames=all: every tracked frame feeds the mapper, but every "
                f"{self.cfg.runtime.heldout_every}-th (kept out for the held-out evaluation); frames.txt marks "
                "the frames fed")))
        self.ended = False
        self.final_written = False

    # --- helpers ---------------------------------------------------------------------------------
    def _frame(self, msg: FrameMsg) -> Optional[RGBDFrame]:
        if msg.slot is not None:
            if self.ring is None:
                self.ring = FrameRing.attach(msg.slot.name)
            try:
                arrays = self.ring.read(msg.slot, ack=True)
            except StaleSlotError:
                self.dropped += 1  # realtime: the source overwrote it before we got there
                return None
        else:
            arrays = {k: (to_array(getattr(msg, k)) if getattr(msg, k) is not None else None)
                      for k in ("rgb", "depth", "semantic", "instance")}
        return RGBDFrame(index=msg.index, timestamp=msg.timestamp, rgb=arrays["rgb"], depth=arrays["depth"],
                         semantic=arrays.get("semantic"), instance=arrays.get("instance"), T_world_cam=msg.T_world_cam)

    def _drain_acks(self, timeout_ms: int = 0) -> None:
        msg = self.recv(self.acks_in, timeout_ms) if timeout_ms else self.recv_nowait(self.acks_in)
        while msg is not None:
            if isinstance(msg, KeyframeAckMsg):
                self.pending_acks.difference_update(msg.keyframe_ids)
            msg = self.recv_nowait(self.acks_in)

    def _wait_for_mapping(self) -> bool:
        """Lossless mode: wait until the previous keyframe's mapping budget is spent."""
        while self.pending_acks and not self.stopping:
            self.heartbeat()
            self._drain_acks(timeout_ms=self.cfg.transport.poll_timeout_ms)
        return not self.stopping

    def _publish_frame(self, frame: RGBDFrame, out) -> None:
        if self.viewer is None:
            return
        self.publish(self.viewer, TrackMsg(frame_index=out.frame_index, timestamp=out.timestamp, state=out.state,
                                           map_id=out.map_id, T_world_cam=out.T_world_cam, keyframe_id=out.keyframe_id))
        rt = self.cfg.runtime
        if frame.index % rt.viewer_frame_every == 0 or out.is_keyframe:
            s = rt.viewer_image_scale
            images = {"rgb": _downscale(frame.rgb, s, False)}
            if self.cfg.mapping.use_depth:  # without depth the viewer shows none (its up: the camera's)
                images["depth"] = _downscale(frame.depth, s, True)
            if frame.semantic is not None:
                images["semantic"] = _downscale(frame.semantic, s, True)
            self.publish(self.viewer, PreviewMsg(map_id=out.map_id, subspace="camera", images=images,
                                                 step=frame.index, T_world_cam=out.T_world_cam,
                                                 losses={"scale": float(s)}))

    def _handle(self, frame: RGBDFrame) -> None:
        t0 = time.perf_counter()
        out = self.tracker.track(frame)
        self.track_s += time.perf_counter() - t0
        self.frames += 1
        if frame.T_world_cam is not None:
            self.reference.append((frame.timestamp, frame.T_world_cam))
        feed = self._feeds_mapper(frame, out)
        self.frame_log.write(f"{frame.index} {frame.timestamp:.6f} {out.map_id} {out.state.value} "
                             f"{int((out.is_keyframe and out.T_world_cam is not None) or feed)}\n")
        self.maps.add(out.map_id)
        if out.tracked:
            self._last_tracked = (frame.index, out.T_world_cam)
            self.tracked += 1
            self.online.write(runfolder.tum_line(out.timestamp, out.T_world_cam) + "\n")
        self.recent.add(frame, out.T_world_cam if out.tracked else None)
        self._say_scales()
        self._emit_changes(out)
        kf = self._keyframe_source(out)
        if kf is not None and out.keyframe_id in self.fed.values():
            kf = None  # mapping.frames all: its frame feeds the mapper already (its pose updates follow)
        if kf is not None and not self._to_mapper(out.keyframe_id, kf[0], kf[1], out.map_id):
            return
        if feed and not self._to_mapper(frame.index, frame, out.T_world_cam, out.map_id):
            return
        self._publish_frame(frame, out)

    def _feeds_mapper(self, frame: RGBDFrame, out) -> bool:
        return self.all_frames and feeds_mapper(frame.index, out.tracked, out.keyframe_id,
                                                self.cfg.runtime.heldout_every)

    def _to_mapper(self, kf_id: int, kf_frame: RGBDFrame, T_kf: np.ndarray, map_id: int) -> bool:
        """Store ``kf_frame``'s images and send it to the keyframe manager as keyframe ``kf_id`` at
        ``T_kf``; False when the run stopped while waiting for mapping (lossless)."""
        if not self.realtime and not self._wait_for_mapping():
            return False
        ref = self.store.put(kf_id, kf_frame.rgb, kf_frame.depth, kf_frame.semantic)
        self.kf_map[kf_id] = map_id
        self.fed[round(float(kf_frame.timestamp), 6)] = kf_id
        images = ref
        if self.endpoints.inline_arrays:
            images = {"rgb": kf_frame.rgb, "depth": kf_frame.depth}
            if kf_frame.semantic is not None:
                images["semantic"] = kf_frame.semantic
        points = self._points_for(kf_id, T_kf) if self.send_points else None
        msg = KeyframeMsg(keyframe_id=kf_id, map_id=map_id, timestamp=kf_frame.timestamp,
                          T_world_cam=T_kf, images=images, intrinsics=self.intrinsics.to_dict(),
                          map_points=None if points is None else points[0])
        if not self.realtime:
            self.pending_acks.add(kf_id)
        self.send(self.to_manager, msg, timeout_s=float("inf"))
        return True

    def _points_for(self, kf_id: int, T_kf: np.ndarray):
        """The map points keyframe ``kf_id`` saw, in its camera frame: those of its own frame, else
        (its frame was not tracked: ORB-SLAM3's monocular initialisation names the first frame a
        keyframe later) the latest tracked frame's, moved into the keyframe's camera frame."""
        got = self.tracker.points_of(kf_id)
        if got is not None or self._last_tracked is None:
            return got
        index, T_cur = self._last_tracked
        cur = self.tracker.points_of(index)
        if cur is None:
            return None
        T_kf_cur = invert_T(np.asarray(T_kf, dtype=np.float64)) @ T_cur
        return transform_points(T_kf_cur, cur[0]).astype(np.float32), cur[1]

    def _final_frame_poses(self) -> None:
        """``mapping.frames: all``: the frames that are no keyframe of the tracker get their final
        pose (after BA and loop closing: the final trajectory) before the final refinement."""
        by_map = final_frame_poses(self.tracker.trajectory(), self.fed, set(self.tracker.keyframe_poses()),
                                   self.kf_map)
        for m, poses in sorted(by_map.items()):
            self.send(self.to_manager, PoseUpdatesMsg(map_id=m, poses=poses), timeout_s=float("inf"))

    def _say_scales(self) -> None:
        """run.log, once per map: the scale a monocular map's translations got (``ScaledTracker``)."""
        for m, sc in sorted(getattr(self.tracker, "scales", {}).items()):
            if m in self.said_scales:
                continue
            self.said_scales.add(m)
            how = {"map_points": f"the median depth of its {sc.points} map points set to "
                                 f"{self.cfg.tracking.orbslam3.assumed_depth_m:g} m (evaluated after a Sim(3) "
                                 "alignment and a depth scale fit)",
                   "depth": f"metres from the measured depth at its {sc.points} map points",
                   "unit": "none (left at ORB-SLAM3's own)"}[sc.source]
            line = (f"monocular map {m}: translations scaled by {sc.value:.4f} at frame {sc.frame_index}, {how}"
                    + (f"; {sc.note}" if sc.note else ""))
            self.say(line)
            self.notify(RunLogMsg(role=self.role, line=line))

    def _emit_changes(self, out) -> None:
        """Send ``out``'s map events, removed keyframes and pose updates (in that order)."""
        for ev in out.events:
            if ev.kind is MapEventKind.LOOP_CLOSURE:
                self.loop_closures += 1
            from_map = -1 if ev.from_map is None else int(ev.from_map)
            poses = {}
            if ev.kind is MapEventKind.MAP_MERGE:
                self.merged.add(from_map)
                # a map merged earlier into the absorbed one is part of the survivor now too
                self.merged_into = {m: (ev.map_id if d == from_map else d) for m, d in self.merged_into.items()}
                self.merged_into[from_map] = int(ev.map_id)
                poses = {int(k): T for k, T in out.pose_updates.items() if self.kf_map.get(k) == from_map}
                for k, m in self.kf_map.items():  # the absorbed map's keyframes are the active map's now
                    if m == from_map:
                        self.kf_map[k] = ev.map_id
            line = f"{ev.kind.value.replace('_', ' ')} at frame {ev.frame_index} (map {ev.map_id}): {ev.detail}"
            self.say(line)
            self.notify(RunLogMsg(role=self.role, line=line))
            msg = MapEventMsg(event=ev.kind, map_id=ev.map_id, frame_index=ev.frame_index, detail=ev.detail,
                              from_map=from_map, poses=poses)
            self.send(self.to_manager, msg, timeout_s=float("inf"))
            if self.viewer is not None:
                self.publish(self.viewer, MapEventMsg(event=ev.kind, map_id=ev.map_id, frame_index=ev.frame_index,
                                                      detail=ev.detail, from_map=from_map))
        removed = out.removed_keyframes
        if self.all_frames:  # a keyframe the tracker culls stays a frame of the mapper's
            removed = [k for k in removed if k not in self.kf_map]
        if removed:
            for k in removed:
                self.store.remove(k)
                self.kf_map.pop(k, None)
                self.pending_acks.discard(k)  # a culled keyframe owes no mapping budget
            self.send(self.to_manager, KeyframeRemovedMsg(keyframe_ids=list(removed)), timeout_s=float("inf"))
        if out.pose_updates:
            by_map: Dict[int, Dict[int, np.ndarray]] = {}
            for k, T in out.pose_updates.items():
                by_map.setdefault(self.kf_map.get(k, out.map_id), {})[int(k)] = T
            for m, poses in sorted(by_map.items()):
                msg = PoseUpdatesMsg(map_id=m, poses=poses)
                self.send(self.to_manager, msg, timeout_s=float("inf"))
                if self.viewer is not None:
                    self.publish(self.viewer, PoseUpdatesMsg(map_id=m, poses=poses))

    def _keyframe_source(self, out) -> Optional[Tuple[RGBDFrame, np.ndarray]]:
        """The images and pose of the keyframe ``out`` reports (see ``RecentFrames``)."""
        def known(k: int) -> Optional[np.ndarray]:
            kp = self.tracker.keyframe_poses().get(k)
            return kp[1] if kp is not None else None

        src = self.recent.keyframe_source(out, known)
        if src is None and out.is_keyframe and out.keyframe_id != out.frame_index:
            self.say(f"keyframe {out.keyframe_id}: its frame is no longer held or has no pose: skipped")
        return src

    def _write_final(self) -> None:
        if self.final_written:
            return
        self.final_written = True
        traj = self.tracker.trajectory()
        runfolder.write_tum(self.run_dir / runfolder.TRAJECTORY, [(t, T) for t, T, _ in traj])
        kfs = self.tracker.keyframe_poses()
        runfolder.write_tum(self.run_dir / runfolder.KEYFRAMES, [(t, T) for t, T, _ in kfs.values()])
        runfolder.write_merges(self.run_dir, self.merged_into)
        if self.reference:
            runfolder.write_tum(self.run_dir / runfolder.REFERENCE, self.reference)

    # --- node ------------------------------------------------------------------------------------
    def step(self) -> bool:
        self._drain_acks()
        if self.ended:
            self.wait(0.2)  # the keyframe store must outlive the workers' reads: idle until stopped
            return True
        msg = self.recv(self.frames_in)
        if msg is None:
            return True
        if isinstance(msg, EndOfStreamMsg):
            if not self.realtime:
                self._wait_for_mapping()
            # a loop closed (or a global BA run) after the last frame still reaches the map and the trajectory
            settled = self.tracker.finish()
            if settled is not None:
                self._emit_changes(settled)
            if self.all_frames:
                self._final_frame_poses()
            self._write_final()
            self.send(self.to_manager, EndOfStreamMsg(role=self.role, frames=self.frames,
                                                      failed_frames=msg.failed_frames), timeout_s=float("inf"))
            self.ended = True
            late = int(getattr(self.tracker, "localized", 0))
            self.say(f"{self.frames} frames, {self.tracked} tracked, {len(self.tracker.keyframe_poses())} keyframes, "
                     f"{len(self.maps)} map(s)" + (f", {self.dropped} dropped" if self.dropped else "")
                     + (f"; {late} untracked frames localised afterwards against the map (PnP), in trajectory.txt"
                        if late else ""))
            return True
        if isinstance(msg, FrameMsg):
            frame = self._frame(msg)
            if frame is not None:
                self._handle(frame)
        return True

    def summary(self) -> dict:
        return {"frames": self.frames, "tracked": self.tracked, "dropped": self.dropped,
                "localized": int(getattr(self.tracker, "localized", 0)),
                "track_ms_per_frame": round(1000.0 * self.track_s / max(1, self.frames), 3),
                "keyframes": len(self.tracker.keyframe_poses()),
                "maps": max(1, len(self.maps - self.merged)), "maps_started": max(1, len(self.maps)),
                "merges": len(self.merged), "loop_closures": self.loop_closures,
                **({"scale": [sc.to_dict() for _, sc in sorted(self.tracker.scales.items())]}
                   if hasattr(self.tracker, "scales") else {}),
                "complete": bool(self.ended)}

    def teardown(self) -> None:
        try:
            if hasattr(self, "tracker"):
                try:
                    self._write_final()
                except WriteError as e:  # a full disk: trajectory_online.txt holds the poses
                    self.say(f"final trajectories not written: {e}")
                self.tracker.close()
        finally:
            if hasattr(self, "online"):
                self.online.close()
                self.frame_log.close()
            if getattr(self, "ring", None) is not None:
                self.ring.close()
            if hasattr(self, "store"):
                self.store.unlink_all()
