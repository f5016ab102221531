"""The keyframe manager core: keyframes, their poses, subspace assignment, routing, the Atlas.

Pure: arrays and dataclasses in, routing decisions out. The keyframe manager node wraps it: it
stores the images (``images`` is an opaque handle here, e.g. a shared-memory reference), forwards
keyframes and pose updates to the mapper workers named in each ``Routing``, and starts or stops
workers as ``Routing.start_workers`` and ``AtlasChange`` say.

Assignment: each keyframe goes to every subspace of its map that its frustum touches (see
``semslam.keyframes.frustum``); the manager keeps the keyframe's subsampled camera-frame ray ends
so a pose update re-assigns it without the depth image.

Workers of parked (non-active) maps are not started by routing: updates for their keyframes are
still reported (in ``updated`` / ``added`` / ``removed``) so the caller can queue them or let a
resumed worker re-read its keyframe set from ``keyframes_of``; a parked map's subspace that gets
its first keyframe that way is listed in ``new_parked_workers`` (it starts with the map, through
``AtlasChange.start_workers``, if that map becomes active again).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Dict, FrozenSet, Iterable, List, Mapping, Optional, Set

import numpy as np

from semslam.geometry import Intrinsics, check_rigid
from semslam.keyframes.atlas import Atlas, AtlasChange, WorkerKey
from semslam.keyframes.config import KeyframesConfig
from semslam.keyframes.frustum import keys_of_rays, ray_endpoints_cam
from semslam.keyframes.subspace import SubspaceKey, sorted_keys, subspace_center
from semslam.tracking.base import MapEvent, MapEventKind, TrackingOutput


@dataclass
class KeyframeRecord:
    """One keyframe as the manager knows it.

    ``T_world_cam: (4, 4)`` float64 in its map's frame; ``ends_cam: (R, 3)`` float32 subsampled
    ray ends used for (re-)assignment; ``images``: the caller's handle to its RGB/depth/semantics.
    """

    id: int
    map_id: int
    timestamp: float
    T_world_cam: np.ndarray
    intrinsics: Intrinsics
    ends_cam: np.ndarray
    subspaces: FrozenSet[SubspaceKey]
    images: Any = None


def _add(d: Dict[WorkerKey, List[int]], wk: WorkerKey, kf_id: int) -> None:
    d.setdefault(wk, []).append(kf_id)


@dataclass
class Routing:
    """Where keyframe changes go: ``(map id, subspace key) -> keyframe ids``.

    - ``added``: keyframes newly assigned to that worker (send the keyframe).
    - ``updated``: keyframes still assigned whose pose changed (send the new pose).
    - ``removed``: keyframes no longer assigned (pose moved away, culled or reset).
    - ``start_workers``: workers of the active map that exist from now on (first keyframe).
    - ``new_parked_workers``: subspaces of a non-active map that got their first keyframe (a pose
      correction moved one there); no worker is started for them until that map is active again.
    - ``unknown``: ids in a pose update or removal that the manager does not hold.
    """

    added: Dict[WorkerKey, List[int]] = field(default_factory=dict)
    updated: Dict[WorkerKey, List[int]] = field(default_factory=dict)
    removed: Dict[WorkerKey, List[int]] = field(default_factory=dict)
    start_workers: List[WorkerKey] = field(default_factory=list)
    new_parked_workers: List[WorkerKey] = field(default_factory=list)
    unknown: List[int] = field(default_factory=list)

    def merge(self, other: "Routing") -> "Routing":
        """Append ``other``'s entries to this routing (in place) and return it."""
        for mine, theirs in ((self.added, other.added), (self.updated, other.updated), (self.removed, other.removed)):
            for wk, ids in theirs.items():
                mine.setdefault(wk, []).extend(ids)
        self.start_workers.extend(w for w in other.start_workers if w not in self.start_workers)
        self.new_parked_workers.extend(w for w in other.new_parked_workers if w not in self.new_parked_workers)
        self.unknown.extend(other.unknown)
        return self

    @property
    def empty(self) -> bool:
        return not (self.added or self.updated or self.removed or self.start_workers or self.new_parked_workers
                    or self.unknown)

    def workers(self) -> List[WorkerKey]:
        """Every worker this routing has something for."""
        return sorted(set(self.added) | set(self.updated) | set(self.removed))


@dataclass
class ManagerStep:
    """The result of applying one tracker output: Atlas changes first, then keyframe routing."""

    atlas_changes: List[AtlasChange] = field(default_factory=list)
    routing: Routing = field(default_factory=Routing)


class KeyframeManagerCore:
    """Keyframe set + subspace assignment + Atlas (see the module docstring)."""

    def __init__(self, config: Optional[KeyframesConfig] = None) -> None:
        self.config = config or KeyframesConfig()
        self.atlas = Atlas()
        self._keyframes: Dict[int, KeyframeRecord] = {}

    # -- queries ------------------------------------------------------------------------------------

    @property
    def active_map(self) -> int:
        return self.atlas.active_map

    def __len__(self) -> int:
        return len(self._keyframes)

    def __contains__(self, kf_id: int) -> bool:
        return kf_id in self._keyframes

    def keyframe(self, kf_id: int) -> KeyframeRecord:
        """The record of keyframe ``kf_id`` (KeyError when unknown)."""
        return self._keyframes[kf_id]

    def keyframe_ids(self, map_id: Optional[int] = None) -> List[int]:
        """Ids of all keyframes (of ``map_id`` when given), sorted."""
        return sorted(k for k, r in self._keyframes.items() if map_id is None or r.map_id == map_id)

    def keyframes_of(self, map_id: int, key: SubspaceKey) -> List[int]:
        """Ids of the keyframes assigned to subspace ``key`` of map ``map_id``, sorted."""
        info = self.atlas.maps.get(map_id)
        return sorted(info.subspaces.get(tuple(key), ())) if info else []

    def subspaces_of(self, kf_id: int) -> List[SubspaceKey]:
        """Subspace keys keyframe ``kf_id`` is assigned to, sorted."""
        return sorted_keys(self._keyframes[kf_id].subspaces)

    def workers(self, map_id: Optional[int] = None) -> List[WorkerKey]:
        """Workers (subspaces that ever had a keyframe) of ``map_id``, by default the active map."""
        return self.atlas.workers(self.active_map if map_id is None else map_id)

    def center(self, key: SubspaceKey) -> np.ndarray:
        """Centre ``c: (3,)`` of subspace ``key`` (its network's local origin)."""
        return subspace_center(key, self.config.subspace_size)

    # -- changes ------------------------------------------------------------------------------------

    def add_keyframe(self, kf_id: int, map_id: int, timestamp: float, T_world_cam: np.ndarray,
                     intrinsics: Intrinsics, depth: Optional[np.ndarray] = None, images: Any = None) -> Routing:
        """Add a keyframe of the active map and assign it to the subspaces its frustum touches.

        ``T_world_cam: (4, 4)``; ``depth: (H, W)`` metres or None (near/far frustum then).
        """
        if kf_id in self._keyframes:
            raise ValueError(f"keyframe {kf_id} is already known")
        if map_id != self.active_map:
            raise ValueError(f"keyframe {kf_id} belongs to map {map_id} but map {self.active_map} is active; "
                             "apply the NEW_MAP event first")
        T = check_rigid(T_world_cam, f"pose of keyframe {kf_id}")
        cfg = self.config
        ends = ray_endpoints_cam(depth, intrinsics, cfg.far, cfg.stride)
        keys = self._keys(ends, T)
        self._keyframes[kf_id] = KeyframeRecord(kf_id, map_id, float(timestamp), T, intrinsics, ends,
                                                frozenset(keys), images)
        routing = Routing()
        info = self.atlas.map(map_id)
        for key in sorted_keys(keys):
            self._assign(info, key, kf_id, routing)
        return routing

    def update_poses(self, updates: Mapping[int, np.ndarray]) -> Routing:
        """Apply new poses ``{kf id: (4, 4) T_world_cam}`` and re-assign the moved keyframes."""
        routing = Routing()
        for kf_id in sorted(updates):
            rec = self._keyframes.get(kf_id)
            if rec is None:
                routing.unknown.append(kf_id)
                continue
            rec.T_world_cam = check_rigid(updates[kf_id], f"pose update of keyframe {kf_id}")
            new = self._keys(rec.ends_cam, rec.T_world_cam)
            old = rec.subspaces
            info = self.atlas.map(rec.map_id)
            for key in sorted_keys(old & new):
                _add(routing.updated, (rec.map_id, key), kf_id)
            for key in sorted_keys(old - new):
                info.subspaces[key].discard(kf_id)
                _add(routing.removed, (rec.map_id, key), kf_id)
            for key in sorted_keys(new - old):
                self._assign(info, key, kf_id, routing)
            rec.subspaces = frozenset(new)
        return routing

    def remove_keyframe(self, kf_id: int) -> Routing:
        """Forget keyframe ``kf_id`` (culled by the tracker); its workers are told."""
        return self.remove_keyframes([kf_id])

    def remove_keyframes(self, kf_ids: Iterable[int]) -> Routing:
        """Forget several keyframes; unknown ids are listed in ``Routing.unknown``."""
        routing = Routing()
        for kf_id in kf_ids:
            rec = self._keyframes.pop(kf_id, None)
            if rec is None:
                routing.unknown.append(kf_id)
                continue
            info = self.atlas.map(rec.map_id)
            for key in sorted_keys(rec.subspaces):
                info.subspaces[key].discard(kf_id)
                _add(routing.removed, (rec.map_id, key), kf_id)
        return routing

    def on_map_event(self, event: MapEvent) -> AtlasChange:
        """Apply an Atlas event: NEW_MAP parks the active map; MAP_RESET discards it; LOOP_CLOSURE
        changes nothing here (its corrections arrive as pose updates)."""
        prev = self.active_map
        if event.kind == MapEventKind.NEW_MAP:
            return self.atlas.activate(event.map_id)
        if event.kind == MapEventKind.MAP_RESET:
            discarded = self.atlas.workers(prev)
            removed = self.keyframe_ids(prev)
            for kf_id in removed:
                del self._keyframes[kf_id]
            self.atlas.maps[prev].subspaces.clear()
            change = self.atlas.activate(event.map_id)
            change.stop_workers = []  # nothing of a discarded map is kept
            change.discard_workers = discarded
            change.removed_keyframes = removed
            return change
        return AtlasChange(prev, prev)

    def apply_output(self, output: TrackingOutput, intrinsics: Intrinsics, depth: Optional[np.ndarray] = None,
                     images: Any = None) -> ManagerStep:
        """Apply one tracker output in order: map events, removals, pose updates, the new keyframe.

        ``depth``/``images`` are those of the output's frame, used only when it is a keyframe.
        """
        step = ManagerStep()
        for event in output.events:
            step.atlas_changes.append(self.on_map_event(event))
        if output.removed_keyframes:
            # ids already dropped with a reset map are not "unknown" news
            gone = {k for c in step.atlas_changes for k in c.removed_keyframes}
            step.routing.merge(self.remove_keyframes(k for k in output.removed_keyframes if k not in gone))
        if output.pose_updates:
            step.routing.merge(self.update_poses(output.pose_updates))
        if output.keyframe_id is not None and output.T_world_cam is not None:
            step.routing.merge(self.add_keyframe(output.keyframe_id, output.map_id, output.timestamp,
                                                 output.T_world_cam, intrinsics, depth, images))
        return step

    # -- internals ----------------------------------------------------------------------------------

    def _keys(self, ends_cam: np.ndarray, T_world_cam: np.ndarray) -> Set[SubspaceKey]:
        cfg = self.config
        return keys_of_rays(ends_cam, T_world_cam, size=cfg.subspace_size, near=cfg.near, margin=cfg.margin)

    def _assign(self, info, key: SubspaceKey, kf_id: int, routing: Routing) -> None:
        new_worker = key not in info.subspaces
        info.subspaces.setdefault(key, set()).add(kf_id)
        _add(routing.added, (info.map_id, key), kf_id)
        if new_worker:
            (routing.start_workers if info.map_id == self.active_map else routing.new_parked_workers).append(
                (info.map_id, key))
