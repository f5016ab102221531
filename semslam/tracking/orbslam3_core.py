"""Bookkeeping of the ``orbslam3`` tracker, without the binding.

The binding tells, after each frame, only: the tracking state, the frame's pose ``T_cam_world`` and
the list of keyframes of the *active* map with their current poses. This core turns that stream of
snapshots (``BindingStep``) into the tracker interface's outputs, so it can be tested on recorded runs:

- New keyframes: keyframe timestamps are matched to the timestamps of the frames fed so far. ORB-SLAM3
  inserts a keyframe into the map from its local-mapping thread, so a keyframe usually shows up in
  the snapshot of the *next* frame: ``TrackingOutput.keyframe_id`` is then the index of the earlier
  frame that became the keyframe (not ``frame_index``).
- Pose updates: a keyframe whose pose moved by more than the thresholds since the last pose reported
  for it (local BA, loop closing, global BA) goes into ``pose_updates``; all of one snapshot form one
  batch.
- Loop closures: ORB-SLAM3's own word when the wrapper can hear it (``BindingStep.loop_signals``:
  the number of "*Loop detected" / "*Merge detected" lines its loop-closing thread printed since the
  last frame; ``None`` when not listened to). After a signal, the first batch that moves at least
  ``loop_min_keyframes`` keyframes (the correction landing), or the batch ``loop_cooldown_frames``
  later at the latest, carries the LOOP_CLOSURE event; a signal within ``loop_cooldown_frames`` of a
  reported loop is the same revisit matched again from a later keyframe, not a new loop. Without
  signals, a batch is a loop closure when at least ``loop_min_keyframes`` keyframes moved by more
  than ``loop_min_translation`` each at once (local BA usually moves a window by millimetres; a loop
  correction moves the drifted part of the map by the drift) -- a guess that a bad local BA can
  fool. The event's ``detail`` says how many keyframes it moved. A global BA after a loop closure
  within ``loop_cooldown_frames`` is not counted as a second loop.
- Culled keyframes: a keyframe that leaves the active map's list while the map stays is reported in
  ``removed_keyframes``; its pose is kept relative to the nearest remaining keyframe (as ORB-SLAM keeps
  a culled keyframe's pose relative to its parent), so frames referring to it still get final poses.
- Map events: when the list is replaced by keyframes none of which were known (ORB-SLAM3 reset the map
  or started a new one after being lost): MAP_RESET when the old map had at most
  ``reset_max_keyframes`` keyframes (ORB-SLAM3 discards those; their ids go to ``removed_keyframes``),
  else NEW_MAP with ``map_id + 1`` (the old map stays, non-active, with its last poses).
- Merges: when keyframes of a non-active map reappear in the active map's list (ORB-SLAM3's loop
  closing welded the two maps: one map's keyframes and points join the other's, moved into its
  frame), the maps are one: a MAP_MERGE event whose ``map_id`` is the map whose keyframes moved
  least (whose frame the merged map keeps; ORB-SLAM3 keeps the older map's) and ``from_map`` the one
  absorbed; the moved keyframes' new poses are the output's pose updates, and from then on every
  keyframe and frame of the absorbed map belongs to the surviving one (``trajectory``,
  ``keyframe_poses``: one map in one frame). The loop signal of the merge ("*Merge detected") and
  the global BA after it are not a loop closure.
- Trajectory: each tracked frame's pose is stored relative to its reference keyframe (the latest
  keyframe of the active map at that time, a stand-in for ORB-SLAM's reference keyframe) and composed
  with that keyframe's final pose, as ORB-SLAM's trajectory saver does. (The keyframe nearest in
  space is no better a stand-in: before a loop closes, the start of the loop is near the camera but
  drifted from it, and the frame would miss the correction; RGB-D synthetic/room0 replayed: 1.05
  cm with the latest, 2.02 cm with the nearest.)
- Rejected loop corrections (``CoreParams.reject_loop_corrections``, needs ``loop_signals``): at a
  loop or merge announcement every keyframe of the active map is frozen at its pose of the snapshot
  before it; from then on a frozen keyframe keeps that pose whatever ORB-SLAM3 makes of it, and any
  other pose ORB-SLAM3 gives (a later keyframe, a frame) is carried by the nearest frozen keyframe:
  ``T_frozen(j) @ inv(T_orb(j)) @ T_orb``. ORB-SLAM3's own map goes on with its correction; the poses
  reported are those of the map before it, extended rigidly around each frozen keyframe. The loop
  closure is reported at the announcement (no correction is waited for). Monocular ORB-SLAM3 on
  synthetic/room0 (5 recorded runs, replayed): keyframe ATE 0.7-2.1 cm just before the loop, frames
  2.6-28 cm after its Sim(3) correction, 1.0-2.3 cm with the correction rejected.

Poses are converted at the boundary: ``T_world_cam = inv(T_cam_world)``, float64.
"""

from __future__ import annotations

import bisect
from dataclasses import dataclass, field
from typing import Dict, List, Optional, Tuple

import numpy as np

from semslam.geometry import invert_T, rotation_angle_deg
from semslam.tracking.base import MapEvent, MapEventKind, TrackingOutput, TrackState


@dataclass
class BindingStep:
    """What the binding reported after one frame.

    - ``state``: a TrackState.
    - ``T_cam_world``: (4, 4) pose of the frame as the binding gives it (world-to-camera), or None.
    - ``keyframes``: ``[(timestamp, T_world_kf (4, 4)), ...]`` of the active map.
    """

    frame_index: int
    timestamp: float
    state: TrackState
    T_cam_world: Optional[np.ndarray]
    keyframes: List[Tuple[float, np.ndarray]] = field(default_factory=list)
    loop_signals: Optional[int] = None


@dataclass(frozen=True)
class CoreParams:
    """Thresholds of the bookkeeping (see the module docstring)."""

    pose_update_translation: float = 1e-4  # metres
    pose_update_rotation_deg: float = 0.01
    loop_min_keyframes: int = 5
    loop_min_translation: float = 0.02  # metres, per keyframe
    loop_cooldown_frames: int = 60
    reset_max_keyframes: int = 10
    timestamp_tolerance: float = 1e-4  # seconds
    reject_loop_corrections: bool = False


@dataclass(frozen=True)
class _Merge:
    into: int
    absorbed: int
    detail_keyframes: frozenset  # the absorbed map's keyframe ids


@dataclass
class _Frame:
    frame_index: int
    timestamp: float
    map_id: int
    ref_keyframe: Optional[int]
    T_ref_cam: np.ndarray  # relative to the reference keyframe (or the world when it has none)


class OrbSlam3Core:
    """Turns ``BindingStep`` snapshots into ``TrackingOutput``s (pure; no binding)."""

    def __init__(self, params: Optional[CoreParams] = None) -> None:
        self.params = params or CoreParams()
        self.map_id = 0
        self._times: List[float] = []  # timestamps of the frames fed, in order
        self._indices: List[int] = []
        self._time_of: Dict[int, float] = {}  # frame index -> timestamp
        self._kf_pose: Dict[int, np.ndarray] = {}  # last known T_world_kf of every keyframe (any map)
        self._kf_reported: Dict[int, np.ndarray] = {}  # last pose sent (creation or update)
        self._kf_time: Dict[int, float] = {}
        self._kf_map: Dict[int, int] = {}
        self._kf_parent: Dict[int, Tuple[int, np.ndarray]] = {}  # culled kf -> (kept kf, T_kept_culled)
        self._active: List[int] = []  # keyframe ids in the active map, in the binding's order
        self._frames: List[_Frame] = []
        self._last_loop_frame: Optional[int] = None
        self._pending_loop: Optional[int] = None  # frame of an announced loop not yet seen in the poses
        self._last_state = TrackState.NOT_INITIALIZED
        self.loop_closures = 0
        self._merged_into: Dict[int, int] = {}  # absorbed map -> the map it was merged into
        self._next_map = 1
        #: keyframe -> T_world_kf kept through rejected loop corrections (reject_loop_corrections)
        self._frozen: Dict[int, np.ndarray] = {}
        self._raw: Dict[int, np.ndarray] = {}  # the binding's own poses of the last snapshot
        #: the frozen keyframes listed in ``_raw`` and their positions there, (A,) and (A, 3)
        self._anchor_ids: List[int] = []
        self._anchor_pos = np.zeros((0, 3))
        self._kf_pose_before: Dict[int, np.ndarray] = {}  # _kf_pose one snapshot earlier (reject only)

    # --- matching -----------------------------------------------------------------------------
    def _frame_of(self, t: float) -> Optional[int]:
        """Index of the fed frame whose timestamp is ``t`` (within the tolerance), else None."""
        i = bisect.bisect_left(self._times, t - self.params.timestamp_tolerance)
        if i < len(self._times) and abs(self._times[i] - t) <= self.params.timestamp_tolerance:
            return self._indices[i]
        return None

    def _moved(self, A: np.ndarray, B: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        """``moved: (K,) bool`` and translation ``dt: (K,)`` of poses ``A, B: (K, 4, 4)`` (one batch:
        ORB-SLAM3 lists every keyframe of the map after every frame)."""
        dt = np.linalg.norm(A[:, :3, 3] - B[:, :3, 3], axis=1)
        dr = rotation_angle_deg(np.einsum("kji,kjl->kil", A[:, :3, :3], B[:, :3, :3]))
        return (dt > self.params.pose_update_translation) | (dr > self.params.pose_update_rotation_deg), dt

    # --- one frame ----------------------------------------------------------------------------
    def step(self, s: BindingStep) -> TrackingOutput:
        """Account for one frame; frames must come in order with increasing timestamps."""
        if self._times and s.timestamp <= self._times[-1]:
            raise ValueError(f"frame {s.frame_index}: timestamp {s.timestamp} is not after {self._times[-1]}")
        self._times.append(float(s.timestamp))
        self._indices.append(int(s.frame_index))
        self._time_of[int(s.frame_index)] = float(s.timestamp)
        self._last_state = s.state
        return self._account(s, is_frame=True)

    def refresh(self, keyframes: List[Tuple[float, np.ndarray]], loop_signals: Optional[int] = None,
                final: bool = False) -> Optional[TrackingOutput]:
        """Account for a snapshot of the keyframe list taken after the last frame (ORB-SLAM3's
        loop closing and global BA go on after the stream ends). Returns an output for the last
        frame with no pose and no new keyframe, holding the pose updates and events of the
        snapshot (None before any frame). ``final``: a loop ORB-SLAM3 announced whose correction
        has not (visibly) landed is reported now rather than never."""
        if not self._times:
            return None
        last = BindingStep(self._indices[-1], self._times[-1], self._last_state, None, keyframes, loop_signals)
        return self._account(last, is_frame=False, final=final)

    def _account(self, s: BindingStep, is_frame: bool, final: bool = False) -> TrackingOutput:
        """One output: a replaced map, the keyframe list's culls, birth and moves, a loop closure,
        and (a frame) its pose."""
        raw = self._listed(s.keyframes)
        if self.params.reject_loop_corrections and s.loop_signals:
            self._freeze()
        self._set_raw(raw)
        listed = self._unwarp(raw)
        events, removed = self._map_change(s.frame_index, listed)
        merges = self._merges(s.frame_index, listed)
        new_kf: Optional[int] = None
        updates: Dict[int, np.ndarray] = {}
        moved_big = 0
        # an empty list (map being reset, nothing new yet) changes nothing: decided when it refills
        if listed:
            removed += self._culled(listed)
            new_kf, updates, moved_big = self._sync_keyframes(listed, is_frame)
        for ev in merges:
            n = sum(1 for k in updates if k in ev.detail_keyframes)
            events.append(MapEvent(MapEventKind.MAP_MERGE, ev.into, s.frame_index,
                                   f"map {ev.absorbed} merged into map {ev.into}: {n} keyframes moved",
                                   from_map=ev.absorbed))
        if merges:
            # its "*Merge detected" signal and the global BA that follows are the merge, not a loop
            self._pending_loop = None
            self._last_loop_frame = s.frame_index
        elif self._loop_closed(s, len(updates), moved_big, final):
            self.loop_closures += 1
            detail = (f"ORB-SLAM3 closed a loop; its correction is rejected: {len(self._frozen)} keyframes keep "
                      "their poses from before it" if self.params.reject_loop_corrections else
                      f"loop closure moved {len(updates)} keyframes ({moved_big} by more than "
                      f"{self.params.loop_min_translation * 100:.0f} cm)")
            events.append(MapEvent(MapEventKind.LOOP_CLOSURE, self.map_id, s.frame_index, detail))
        T_world_cam = self._frame_pose(s, listed) if is_frame else None
        return TrackingOutput(
            frame_index=s.frame_index,
            timestamp=s.timestamp,
            state=s.state,
            map_id=self.map_id,
            T_world_cam=T_world_cam,
            keyframe_id=new_kf,
            pose_updates=updates,
            removed_keyframes=removed,
            events=events,
        )

    def _listed(self, keyframes: List[Tuple[float, np.ndarray]]) -> Dict[int, np.ndarray]:
        """``{frame index: T_world_cam (4, 4)}`` of the binding's ``(timestamp, pose)`` keyframe list."""
        listed: Dict[int, np.ndarray] = {}
        for t, T in keyframes:
            kid = self._frame_of(float(t))
            if kid is None:
                continue  # not a frame we fed (cannot happen with one binding per tracker)
            listed[kid] = np.asarray(T, dtype=np.float64)
        return listed

    def _freeze(self) -> None:
        """Keep every keyframe of the active map at its pose of the snapshot before the last one:
        the announcement is read from a pipe, so the last snapshot may already hold the start of the
        correction it announces (a step's local BA moves a keyframe by millimetres at most)."""
        for k in self._active:
            self._frozen.setdefault(k, self._kf_pose_before.get(k, self._kf_pose[k]))

    def _set_raw(self, raw: Dict[int, np.ndarray]) -> None:
        """Keep the binding's snapshot and, once something is frozen, where its frozen keyframes
        are in it (the anchors ``_carry`` picks from, found once per snapshot)."""
        self._raw = raw
        self._anchor_ids = [j for j in raw if j in self._frozen]
        self._anchor_pos = (np.stack([raw[j][:3, 3] for j in self._anchor_ids]) if self._anchor_ids
                            else np.zeros((0, 3)))

    def _carry(self, T_orb: np.ndarray) -> np.ndarray:
        """A binding pose ``T_orb: (4, 4)`` of the last snapshot carried by the frozen keyframe
        nearest to it there (unchanged when none is listed, e.g. in a new map)."""
        if not self._anchor_ids:
            return T_orb
        j = self._anchor_ids[int(np.argmin(np.linalg.norm(self._anchor_pos - T_orb[:3, 3], axis=1)))]
        return self._frozen[j] @ invert_T(self._raw[j]) @ T_orb

    def _unwarp(self, raw: Dict[int, np.ndarray]) -> Dict[int, np.ndarray]:
        """The poses to report for the binding's list ``raw``: frozen keyframes keep theirs, the
        others are carried by their nearest frozen one (``raw`` itself when nothing is frozen)."""
        if not self._frozen:
            return raw
        return {k: self._frozen[k] if k in self._frozen else self._carry(T) for k, T in raw.items()}

    def _map_change(self, frame_index: int, listed: Dict[int, np.ndarray]) -> Tuple[List[MapEvent], List[int]]:
        """The events and removed keyframes of an active map that the list no longer shares a
        keyframe with: a reset (a small map, discarded) or a new Atlas map."""
        events: List[MapEvent] = []
        removed: List[int] = []
        known_now = [k for k in listed if k in self._kf_pose]
        if self._active and listed and not known_now:
            if len(self._active) <= self.params.reset_max_keyframes:
                removed += list(self._active)
                for k in self._active:
                    self._forget(k)
                events.append(MapEvent(MapEventKind.MAP_RESET, self.map_id, frame_index,
                                       f"map {self.map_id} reset ({len(removed)} keyframes discarded)"))
            else:
                old = self.map_id
                self.map_id = self._next_map
                self._next_map += 1
                events.append(MapEvent(MapEventKind.NEW_MAP, self.map_id, frame_index,
                                       f"map {old} kept with {len(self._active)} keyframes; map {self.map_id} started"))
            self._active = []
        return events, removed

    def _merges(self, frame_index: int, listed: Dict[int, np.ndarray]) -> List["_Merge"]:
        """Maps welded into the active one: known keyframes of another map in the active list. The
        map whose listed keyframes moved least keeps its frame and id; the other is absorbed."""
        out: List[_Merge] = []
        others = sorted({self._kf_map[k] for k in listed if k in self._kf_map and self._kf_map[k] != self.map_id})
        for other in others:
            def moved(m: int) -> float:
                ks = [k for k in listed if self._kf_map.get(k) == m]
                if not ks:
                    return float("inf")
                return float(np.median([np.linalg.norm(listed[k][:3, 3] - self._kf_pose[k][:3, 3]) for k in ks]))

            into, absorbed = (self.map_id, other) if moved(self.map_id) <= moved(other) else (other, self.map_id)
            members = {k for k, m in self._kf_map.items() if m == absorbed}
            for k in members:
                self._kf_map[k] = into
            for m, dst in self._merged_into.items():
                if dst == absorbed:
                    self._merged_into[m] = into
            self._merged_into[absorbed] = into
            self.map_id = into
            out.append(_Merge(into, absorbed, frozenset(members)))
        return out

    def map_of(self, map_id: int) -> int:
        """The map ``map_id`` is part of now (itself, or the map it was merged into)."""
        return self._merged_into.get(map_id, map_id)

    def _culled(self, listed: Dict[int, np.ndarray]) -> List[int]:
        """Active keyframes gone from the list while the map stays; each keeps its pose relative to
        the nearest listed one already known (a keyframe born in this very snapshot has no pose of
        the culled one's time to be relative to)."""
        removed = []
        still = set(listed)
        known = {j: T for j, T in listed.items() if j in self._kf_pose}
        for k in self._active:
            if k not in still and k in self._kf_pose:
                parent = self._nearest(k, known)
                if parent is not None:
                    self._kf_parent[k] = (parent, invert_T(self._kf_pose[parent]) @ self._kf_pose[k])
                removed.append(k)
        return removed

    def _sync_keyframes(self, listed: Dict[int, np.ndarray],
                        is_frame: bool) -> Tuple[Optional[int], Dict[int, np.ndarray], int]:
        """Take the list's poses: the new keyframe (a frame's output only), the pose updates of the
        known ones that moved, and how many of those moved by more than ``loop_min_translation``."""
        # at most one keyframe is born per output: the newest unknown one (an older unknown one,
        # rare, is taken at the next frame, where it is still listed)
        unknown = [k for k in listed if k not in self._kf_pose]
        new_kf = max(unknown) if unknown and is_frame else None
        updates: Dict[int, np.ndarray] = {}
        moved_big = 0
        known = [k for k in listed if k in self._kf_pose]
        if self.params.reject_loop_corrections:  # what _freeze reads; nobody else
            self._kf_pose_before = dict(self._kf_pose)
        if known:
            moved, dt = self._moved(np.stack([self._kf_reported[k] for k in known]),
                                    np.stack([listed[k] for k in known]))
            for k, m, d in zip(known, moved, dt):
                self._kf_pose[k] = listed[k]
                if m:
                    updates[k] = listed[k]
                    self._kf_reported[k] = listed[k]
                    moved_big += int(d > self.params.loop_min_translation)
        if new_kf is not None:
            T = listed[new_kf]
            self._kf_pose[new_kf] = self._kf_reported[new_kf] = T
            self._kf_time[new_kf] = self._time_of[new_kf]
            self._kf_map[new_kf] = self.map_id
        self._active = [k for k in listed if k in self._kf_pose]
        return new_kf, updates, moved_big

    def _loop_closed(self, s: BindingStep, n_updates: int, moved_big: int, final: bool) -> bool:
        """Whether this output reports a loop closure: an announced one (``loop_signals``) once its
        correction moved enough keyframes, the cool-down passed or the stream ended; without
        signals, a batch that moved ``loop_min_keyframes`` keyframes far."""
        cooling = (self._last_loop_frame is not None
                   and s.frame_index - self._last_loop_frame < self.params.loop_cooldown_frames)
        if s.loop_signals is not None:
            # ORB-SLAM3 may detect the same revisit again a few keyframes later: one loop closure
            if s.loop_signals > 0 and self._pending_loop is None and not cooling:
                self._pending_loop = s.frame_index
            if self._pending_loop is not None and (
                self.params.reject_loop_corrections  # no correction will land in the poses reported
                or n_updates >= self.params.loop_min_keyframes
                or s.frame_index - self._pending_loop >= self.params.loop_cooldown_frames
                or final
            ):
                self._pending_loop = None
                self._last_loop_frame = s.frame_index
                return True
            return False
        if moved_big >= self.params.loop_min_keyframes:
            self._last_loop_frame = s.frame_index
            return not cooling
        return False

    def _frame_pose(self, s: BindingStep, listed: Dict[int, np.ndarray]) -> Optional[np.ndarray]:
        """A tracked frame's ``T_world_cam`` (None when lost or not a rigid pose), recorded relative
        to its reference keyframe (itself when listed, else the newest active one before it)."""
        if s.state != TrackState.OK or s.T_cam_world is None:
            return None
        T_cw = np.asarray(s.T_cam_world, dtype=np.float64)
        if not (np.all(np.isfinite(T_cw)) and abs(np.linalg.det(T_cw[:3, :3]) - 1.0) < 1e-2):
            return None
        T_world_cam = invert_T(T_cw)
        if self._frozen:
            T_world_cam = self._carry(T_world_cam)
        ref = self._reference(s.frame_index)
        if s.frame_index in listed:
            ref = s.frame_index
        T_ref = self._kf_pose[ref] if ref is not None else np.eye(4)
        self._frames.append(_Frame(s.frame_index, s.timestamp, self.map_id, ref, invert_T(T_ref) @ T_world_cam))
        return T_world_cam

    def _reference(self, frame_index: int) -> Optional[int]:
        """The newest active keyframe at or before ``frame_index`` (else the first active one; None
        when the map has none)."""
        return max((k for k in self._active if k <= frame_index), default=min(self._active, default=None))

    def add_localized(self, frame_index: int, timestamp: float, T_world_cam: np.ndarray) -> None:
        """Record a pose found after the fact for a fed frame the tracker gave none (a monocular
        map's first frames, localised against it once it exists; ``T_world_cam`` in the binding's
        world): in the active map, relative to the newest active keyframe at or before it (else the
        first), so later keyframe corrections move it too; ``trajectory`` then lists it."""
        i = int(frame_index)
        if i not in self._time_of or any(f.frame_index == i for f in self._frames):
            raise ValueError(f"frame {i}: not a fed frame without a pose")
        T_world_cam = np.asarray(T_world_cam, np.float64)
        if self._frozen:
            T_world_cam = self._carry(T_world_cam)
        ref = self._reference(i)
        T_ref = self._kf_pose[ref] if ref is not None else np.eye(4)
        T = invert_T(T_ref) @ T_world_cam
        self._frames.append(_Frame(i, float(timestamp), self.map_id, ref, T))
        self._frames.sort(key=lambda f: f.timestamp)

    def _nearest(self, k: int, listed: Dict[int, np.ndarray]) -> Optional[int]:
        """The listed keyframe closest in frame index to ``k`` (its stand-in parent)."""
        return min(listed, key=lambda j: abs(j - k)) if listed else None

    def _forget(self, k: int) -> None:
        for d in (self._kf_pose, self._kf_reported, self._kf_time, self._kf_map, self._kf_parent, self._frozen):
            d.pop(k, None)

    # --- final results ------------------------------------------------------------------------
    def keyframe_pose(self, k: int, _depth: int = 0) -> Optional[np.ndarray]:
        """Final ``T_world_kf`` of keyframe ``k`` (culled ones through their stand-in parent)."""
        if k in self._kf_parent and _depth < 1000:
            parent, T_parent_k = self._kf_parent[k]
            Tp = self.keyframe_pose(parent, _depth + 1)
            return None if Tp is None else Tp @ T_parent_k
        return self._kf_pose.get(k)

    def keyframe_poses(self) -> Dict[int, Tuple[float, np.ndarray, int]]:
        """``keyframe id -> (timestamp, T_world_cam, map_id)`` of the keyframes not discarded or culled."""
        return {
            k: (self._kf_time[k], self._kf_pose[k].copy(), self._kf_map[k])
            for k in sorted(self._kf_pose)
            if k not in self._kf_parent
        }

    def trajectory(self) -> List[Tuple[float, np.ndarray, int]]:
        """``(timestamp, T_world_cam, map_id)`` of every tracked frame of a kept map, composed with the
        final pose of its reference keyframe; frames of a discarded (reset) map are left out."""
        out = []
        for f in self._frames:
            if f.ref_keyframe is None:
                out.append((f.timestamp, f.T_ref_cam.copy(), self.map_of(f.map_id)))
                continue
            T_kf = self.keyframe_pose(f.ref_keyframe)
            if T_kf is None:
                continue  # its map was reset
            out.append((f.timestamp, T_kf @ f.T_ref_cam, self.map_of(f.map_id)))
        return out


# --- recordings (fixtures for tests: what the binding said, without images) ----------------------

_STATE_CODES = {TrackState.NOT_INITIALIZED: 0, TrackState.OK: 1, TrackState.RECENTLY_LOST: 2, TrackState.LOST: 3}


def save_steps(path, steps: List[BindingStep], tol: float = 1e-7) -> None:
    """Save binding snapshots compactly (npz): a keyframe's pose is stored only when it changed by
    more than ``tol``, its presence in the active map as ``[first, last]`` step intervals."""
    S = len(steps)
    T_cw = np.full((S, 12), np.nan)
    kf_rows: List[List[float]] = []  # step, kf_t, 12 pose values
    spans: List[List[float]] = []  # kf_t, first step, last step
    last: Dict[float, np.ndarray] = {}
    open_span: Dict[float, int] = {}
    for i, s in enumerate(steps):
        if s.T_cam_world is not None:
            T_cw[i] = np.asarray(s.T_cam_world, np.float64)[:3].reshape(12)
        present = set()
        for t, T in s.keyframes:
            t = float(t)
            present.add(t)
            v = np.asarray(T, np.float64)[:3].reshape(12)
            if t not in last or np.abs(last[t] - v).max() > tol:
                kf_rows.append([i, t, *v])
                last[t] = v
            open_span.setdefault(t, i)
        for t in list(open_span):
            if t not in present:
                spans.append([t, open_span.pop(t), i - 1])
    for t, first in open_span.items():
        spans.append([t, first, S - 1])
    np.savez_compressed(
        path,
        frame_index=np.array([s.frame_index for s in steps], np.int64),
        timestamp=np.array([s.timestamp for s in steps], np.float64),
        state=np.array([_STATE_CODES[s.state] for s in steps], np.int8),
        T_cam_world=T_cw.astype(np.float32),  # the binding's own precision
        kf_rows=np.array(kf_rows, np.float64).reshape(-1, 14),
        kf_spans=np.array(spans, np.float64).reshape(-1, 3),
        loop_signals=np.array([-1 if s.loop_signals is None else s.loop_signals for s in steps], np.int16),
    )


def load_steps(path) -> List[BindingStep]:
    """Inverse of ``save_steps``."""
    z = np.load(path)
    codes = {v: k for k, v in _STATE_CODES.items()}
    S = len(z["frame_index"])
    pose_at: Dict[float, List[Tuple[int, np.ndarray]]] = {}
    for row in z["kf_rows"]:
        T = np.eye(4)
        T[:3] = row[2:].reshape(3, 4)
        pose_at.setdefault(float(row[1]), []).append((int(row[0]), T))
    members: List[List[float]] = [[] for _ in range(S)]
    for t, first, last in z["kf_spans"]:
        for i in range(int(first), int(last) + 1):
            members[i].append(float(t))
    steps = []
    for i in range(S):
        T_cw = None
        if np.all(np.isfinite(z["T_cam_world"][i])):
            T_cw = np.eye(4)
            T_cw[:3] = z["T_cam_world"][i].reshape(3, 4)
        kfs = []
        for t in sorted(members[i]):
            hist = [T for step, T in pose_at[t] if step <= i]
            kfs.append((t, hist[-1]))
        sig = int(z["loop_signals"][i]) if "loop_signals" in z.files else -1
        steps.append(
            BindingStep(
                int(z["frame_index"][i]),
                float(z["timestamp"][i]),
                codes[int(z["state"][i])],
                T_cw,
                kfs,
                None if sig < 0 else sig,
            )
        )
    return steps
