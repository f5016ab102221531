"""The keyframe manager core: keyframes, their poses, subspace assignment, routing, the Atlas.

Pure: arrays and dataclasses in, routing decisions out. The keyframe manager node wraps it: it
stores the images (``images`` is an opaque handle here, e.g. a shared-memory reference), forwards
keyframes and pose updates to the mapper workers named in each ``Routing``, and starts or stops
workers as ``Routing.start_workers`` and ``AtlasChange`` say.

Assignment: each map has its own subspace grid (``semslam.keyframes.grid.MapGrid``: its frame,
its cubes, which cubes a keyframe feeds and with what share of its budget); the manager keeps
each keyframe's subsampled camera-frame ray ends so a pose update re-assigns it without the depth
image. A keyframe without depth (``mapping.use_depth: false``, an RGB camera) is placed by the
tracker's sparse map points it saw (``points_cam``) where the tracker gives them: they are surface
points like back-projected depth (normals by ``point_normals``). Without either, its frustum stands in
(``ray_endpoints_cam``'s near/far rays, sampled along their length up to ``far``): no surface to place
further cubes by, so an ``auto`` map keeps the cube placed about its first cameras (``user`` cubes are
the way to cut a large scene then). With ``auto`` placement a map's first keyframes wait
(``Routing.deferred``) until its grid is placed from them; they are then routed like any other.

Workers of parked (non-active) maps are not started by routing: updates for their keyframes are
still reported (in ``updated`` / ``added`` / ``removed``) so the caller can queue them or let a
resumed worker re-read its keyframe set from ``keyframes_of``; a parked map's subspace that gets
its first keyframe that way is listed in ``new_parked_workers`` (it starts with the map, through
``AtlasChange.start_workers``, if that map becomes active again).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Dict, FrozenSet, Iterable, List, Mapping, Optional, Tuple

import numpy as np

from semslam.geometry import Intrinsics, check_rigid, transform_points
from semslam.keyframes.atlas import Atlas, AtlasChange, WorkerKey
from semslam.keyframes.config import KeyframesConfig
from semslam.keyframes.cube import Cube
from semslam.keyframes.frustum import ray_endpoints_cam, ray_samples_cam
from semslam.keyframes.grid import MapGrid, PendingKeyframe
from semslam.keyframes.placement import depth_normals_cam, point_normals
from semslam.keyframes.subspace import SubspaceKey, sorted_keys
from semslam.tracking.base import MapEvent, MapEventKind


@dataclass
class KeyframeRecord:
    """One keyframe as the manager knows it.

    ``T_world_cam: (4, 4)`` float64 in its map's frame; ``ends_cam: (R, 3)`` float32 subsampled
    ray ends used for (re-)assignment (``has_depth``: measured surface, not a near/far frustum;
    ``source``: where they come from, see ``surface_of``);
    ``shares``: subspace key -> fraction of its iteration budget; ``images``: the caller's handle
    to its RGB/depth/semantics.
    """

    id: int
    map_id: int
    timestamp: float
    T_world_cam: np.ndarray
    intrinsics: Intrinsics
    ends_cam: np.ndarray
    subspaces: FrozenSet[SubspaceKey]
    images: Any = None
    has_depth: bool = True
    source: str = "depth"
    shares: Dict[SubspaceKey, float] = field(default_factory=dict)


#: a keyframe's map points count as its surface from this many on (fewer: its frustum stands in)
MIN_MAP_POINTS = 20


def surface_of(depth: Optional[np.ndarray], points_cam: Optional[np.ndarray], intrinsics: Intrinsics,
               cfg: KeyframesConfig) -> Tuple[np.ndarray, bool, str]:
    """What a keyframe's subspaces are found from: ``(ends_cam (R, 3) float32, has_depth, source)``.

    ``source``: ``depth`` (its back-projected valid depth), ``map points`` (``points_cam: (N, 3)``,
    the tracker's sparse points it saw, in its camera frame, at least ``MIN_MAP_POINTS`` in front of
    it) or ``frustum`` (neither: points along its near/far frustum's rays, ``has_depth`` False)."""
    if depth is not None and np.any(np.isfinite(depth) & (np.asarray(depth) > 0)):
        return ray_endpoints_cam(depth, intrinsics, cfg.far, cfg.stride), True, "depth"
    if points_cam is not None:
        p = np.asarray(points_cam, dtype=np.float32).reshape(-1, 3)
        p = p[np.all(np.isfinite(p), axis=1) & (p[:, 2] > 0)]
        if len(p) >= MIN_MAP_POINTS:
            return p, True, "map points"
    ends = ray_endpoints_cam(None, intrinsics, cfg.far, cfg.stride)
    step = cfg.subspace_size / 8.0
    return ray_samples_cam(ends, cfg.near, step).astype(np.float32), False, "frustum"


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
    - ``deferred``: new keyframes waiting for their map's grid to be placed (nothing to train yet).
    - ``nearest``: keyframes that saw nothing inside any cube and went to the nearest one.
    - ``backfilled``: earlier keyframes given to a cube placed after them (also in ``added``): their
      budget for that network is still owed, since they bought theirs before it existed.
    - ``reanchored``: workers whose cube a pose update moved rigidly with its keyframes
      (``KeyframeManagerCore.update_poses``): ``T_new_old (4, 4)`` in the map frame each; send the
      worker its moved cube (its network and grid-frame poses stay).
    - ``moved``: keyframes of ``updated`` whose seen surface moved in that worker's grid frame by at
      least ``keyframes.relearn_min_move_m`` (on average): what its network learnt from them sits
      where they no longer put it, so they are owed a budget again.
    """

    added: Dict[WorkerKey, List[int]] = field(default_factory=dict)
    updated: Dict[WorkerKey, List[int]] = field(default_factory=dict)
    removed: Dict[WorkerKey, List[int]] = field(default_factory=dict)
    start_workers: List[WorkerKey] = field(default_factory=list)
    new_parked_workers: List[WorkerKey] = field(default_factory=list)
    unknown: List[int] = field(default_factory=list)
    deferred: List[int] = field(default_factory=list)
    nearest: List[int] = field(default_factory=list)
    backfilled: Dict[WorkerKey, List[int]] = field(default_factory=dict)
    reanchored: Dict[WorkerKey, np.ndarray] = field(default_factory=dict)
    moved: Dict[WorkerKey, List[int]] = field(default_factory=dict)

    def merge(self, other: "Routing") -> "Routing":
        """Append ``other``'s entries to this routing (in place) and return it."""
        for mine, theirs in ((self.added, other.added), (self.updated, other.updated), (self.removed, other.removed),
                             (self.backfilled, other.backfilled), (self.moved, other.moved)):
            for wk, ids in theirs.items():
                mine.setdefault(wk, []).extend(ids)
        self.start_workers.extend(w for w in other.start_workers if w not in self.start_workers)
        self.new_parked_workers.extend(w for w in other.new_parked_workers if w not in self.new_parked_workers)
        self.unknown.extend(other.unknown)
        self.deferred.extend(other.deferred)
        self.nearest.extend(other.nearest)
        for wk, T in other.reanchored.items():  # moved twice: the second motion after the first
            self.reanchored[wk] = T @ self.reanchored[wk] if wk in self.reanchored else T
        return self

    @property
    def empty(self) -> bool:
        return not (self.added or self.updated or self.removed or self.start_workers or self.new_parked_workers
                    or self.unknown or self.deferred)

    def workers(self) -> List[WorkerKey]:
        """Every worker this routing has something for."""
        return sorted(set(self.added) | set(self.updated) | set(self.removed))


@dataclass
class MergeResult:
    """What ``merge_maps`` did.

    - ``change``: the Atlas change (the surviving map active; its parked workers resume).
    - ``routing``: the pose updates of the merged keyframes to send (in the re-anchored grid frames).
    - ``T_new_old: (4, 4)``: the rigid transform the absorbed map's grid was re-anchored by.
    - ``keyframes``: how many of its keyframes the merge gave new poses.
    - ``rigid``: per absorbed worker, whether all its keyframes moved by ``T_new_old`` (within the
      residual bounds): its network is then the same map in the new frame; else its keyframes' poses
      changed in its grid frame too and it adapts to them as to any pose update.
    """

    change: AtlasChange
    routing: "Routing"
    T_new_old: np.ndarray
    keyframes: int
    rigid: Dict[WorkerKey, bool]


class KeyframeManagerCore:
    """Keyframe set + subspace assignment + Atlas (see the module docstring)."""

    def __init__(self, config: Optional[KeyframesConfig] = None) -> None:
        self.config = config or KeyframesConfig()
        self.atlas = Atlas()
        self._keyframes: Dict[int, KeyframeRecord] = {}
        self._grids: Dict[int, MapGrid] = {}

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
        """Workers (subspaces that ever had a keyframe) of ``map_id``, by default of the active map
        and the maps merged into it."""
        if map_id is None:
            return [w for m in self.atlas.group(self.active_map) for w in self.atlas.workers(m)]
        return self.atlas.workers(map_id)

    def grid(self, map_id: int) -> MapGrid:
        """The subspace grid of map ``map_id`` (created empty, unplaced, when first asked)."""
        if map_id not in self._grids:
            self._grids[map_id] = MapGrid(self.config)
        return self._grids[map_id]

    def cube(self, map_id: int, key: SubspaceKey) -> Cube:
        """Subspace ``key`` of map ``map_id``: its cube and grid frame (what its worker is given)."""
        return self.grid(map_id).cube(key)

    # -- changes ------------------------------------------------------------------------------------

    def add_keyframe(self, kf_id: int, map_id: int, timestamp: float, T_world_cam: np.ndarray,
                     intrinsics: Intrinsics, depth: Optional[np.ndarray] = None, images: Any = None,
                     points_cam: Optional[np.ndarray] = None) -> Routing:
        """Add a keyframe of the active map and assign it to the subspaces its frustum touches.

        ``T_world_cam: (4, 4)``; ``depth: (H, W)`` metres or None; ``points_cam: (N, 3)`` the
        tracker's map points it saw (camera frame) or None: see ``surface_of``.
        """
        if kf_id in self._keyframes:
            raise ValueError(f"keyframe {kf_id} is already known")
        if map_id != self.active_map:
            raise ValueError(f"keyframe {kf_id} belongs to map {map_id} but map {self.active_map} is active; "
                             "apply the NEW_MAP event first")
        T = check_rigid(T_world_cam, f"pose of keyframe {kf_id}")
        cfg = self.config
        ends, has_depth, source = surface_of(depth, points_cam, intrinsics, cfg)
        rec = KeyframeRecord(kf_id, map_id, float(timestamp), T, intrinsics, ends, frozenset(), images, has_depth,
                             source)
        self._keyframes[kf_id] = rec
        grid = self.grid(map_id)
        routing = Routing()
        if not grid.placed:
            if source == "depth":
                normals = depth_normals_cam(depth, intrinsics, max(1, cfg.stride // 2))
            else:  # sparse map points give normals of their own; a frustum none
                normals = point_normals(ends) if has_depth else np.zeros((0, 3))
            grid.pending.append(PendingKeyframe(kf_id, transform_points(T, ends) if has_depth else np.zeros((0, 3)),
                                                normals @ T[:3, :3].T, T[:3, 3].copy(), -T[:3, 1]))
            routing.deferred.append(kf_id)
            if len(grid.pending) >= cfg.placement_keyframes:
                routing.merge(self._place(map_id))
            return routing
        self._route_new(rec, routing)
        return routing

    def place_pending(self) -> Routing:
        """Place the grid of every map whose keyframes still wait (the end of the stream, a new map)."""
        routing = Routing()
        for map_id in sorted(self._grids):
            if not self._grids[map_id].placed and self._grids[map_id].pending:
                routing.merge(self._place(map_id))
        return routing

    def end_of_stream(self) -> Routing:
        """The stream ended: place the grids still waiting (``place_pending``), then the cubes of the
        surface that no cube holds yet (``MapGrid.close_stream``) in the active map and the maps
        merged into it, each given the keyframes that see it."""
        routing = self.place_pending()
        for map_id in self.atlas.group(self.active_map):
            if map_id in self._grids and (new := self._grids[map_id].close_stream()):
                self._backfill(map_id, new, routing)
        return routing

    def _place(self, map_id: int) -> Routing:
        grid = self.grid(map_id)
        waiting = [p.kf_id for p in grid.pending if p.kf_id in self._keyframes]
        grid.place()
        grid.pending = []
        routing = Routing()
        for kf_id in waiting:
            self._route_new(self._keyframes[kf_id], routing)
        return routing

    def _route_new(self, rec: KeyframeRecord, routing: Routing) -> None:
        a = self.grid(rec.map_id).assign(rec.ends_cam, rec.T_world_cam, rec.has_depth, learn=True)
        rec.shares = a.shares
        rec.subspaces = frozenset(a.shares)
        if a.nearest:
            routing.nearest.append(rec.id)
        info = self.atlas.map(rec.map_id)
        for key in sorted_keys(a.shares):
            self._assign(info, key, rec.id, routing)
        if a.new_cubes:
            self._backfill(rec.map_id, a.new_cubes, routing, placed_by=rec.id)

    def _backfill(self, map_id: int, new_cubes: List[SubspaceKey], routing: Routing,
                  placed_by: Optional[int] = None) -> None:
        """Give the map's earlier keyframes that see the cubes just placed (by keyframe ``placed_by``,
        or at the end of the stream) to them: a cube is placed once enough surface lies outside the
        others, and the keyframes that saw that surface first (the room the camera started in, seen
        across a door) must train its network too."""
        grid, info = self.grid(map_id), self.atlas.map(map_id)
        for kf_id in self.keyframe_ids(map_id):
            other = self._keyframes[kf_id]
            if kf_id == placed_by or not other.subspaces:  # not yet routed: its own routing sees every cube
                continue
            a = grid.assign(other.ends_cam, other.T_world_cam, other.has_depth, learn=False)
            gained = [k for k in new_cubes if k in a.shares and k not in other.subspaces]
            if a.nearest or not gained:
                continue
            other.shares = a.shares
            other.subspaces = other.subspaces | frozenset(gained)
            for key in sorted_keys(gained):
                self._assign(info, key, kf_id, routing)
                _add(routing.backfilled, (map_id, key), kf_id)

    def update_poses(self, updates: Mapping[int, np.ndarray], reanchor: bool = True) -> Routing:
        """Apply new poses ``{kf id: (4, 4) T_world_cam}`` and re-assign the moved keyframes.

        ``reanchor``: first, a cube whose keyframes the update moves together (a loop closure
        bending the drifted part of the trajectory back) is moved with them (``reanchor_cubes``),
        so its network's surface follows its keyframes and only what no rigid motion explains is
        left for it to re-learn; the keyframes whose surface still moves in a cube's frame are
        ``moved`` there."""
        # one message: every pose checked before any is applied
        checked = {k: check_rigid(T, f"pose update of keyframe {k}") for k, T in updates.items()
                   if k in self._keyframes}
        routing = Routing(unknown=sorted(k for k in updates if k not in checked))
        cubes_before = {m: dict(g.cubes) for m, g in self._grids.items()}
        if reanchor:
            routing.reanchored = self.reanchor_cubes(checked)
        for kf_id in sorted(checked):
            rec = self._keyframes[kf_id]
            T_before = rec.T_world_cam
            rec.T_world_cam = checked[kf_id]
            grid = self.grid(rec.map_id)
            if not grid.placed:  # still waiting for placement: only its recorded surface moves
                for p in grid.pending:
                    if p.kf_id == kf_id:
                        T = rec.T_world_cam
                        p.points_map = transform_points(T, rec.ends_cam) if rec.has_depth else p.points_map
                        p.camera_map, p.up_map = T[:3, 3].copy(), -T[:3, 1]
                continue
            a = grid.assign(rec.ends_cam, rec.T_world_cam, rec.has_depth, learn=False)
            new, old = frozenset(a.shares), rec.subspaces
            rec.shares = a.shares
            info = self.atlas.map(rec.map_id)
            for key in sorted_keys(old & new):
                _add(routing.updated, (rec.map_id, key), kf_id)
                before, after = cubes_before[rec.map_id].get(key), grid.cubes.get(key)
                if before is not None and after is not None and self.config.relearn_min_move_m > 0:
                    ends = rec.ends_cam if rec.has_depth and len(rec.ends_cam) else np.zeros((1, 3))
                    shift = np.linalg.norm(transform_points(after.pose_to_grid(rec.T_world_cam), ends)
                                           - transform_points(before.pose_to_grid(T_before), ends), axis=1)
                    if float(shift.mean()) >= self.config.relearn_min_move_m:
                        _add(routing.moved, (rec.map_id, key), kf_id)
            for key in sorted_keys(old - new):
                info.subspaces[key].discard(kf_id)
                _add(routing.removed, (rec.map_id, key), kf_id)
            for key in sorted_keys(new - old):
                self._assign(info, key, kf_id, routing)
            rec.subspaces = new
        return routing

    def reanchor_cubes(self, updates: Mapping[int, np.ndarray]) -> Dict[WorkerKey, np.ndarray]:
        """Move each placed cube whose keyframes ``updates`` (checked rigid poses) moves together by
        the one rigid motion that best explains it (``semslam.geometry.rigid_motion`` over all the
        cube's keyframes, the ones not in ``updates`` staying put); returns ``{(map id, key):
        T_new_old}`` of those moved.

        A cube moves when its keyframes' camera centres move by more than
        ``keyframes.reanchor_min_move_m`` on average and the rigid motion leaves at most
        ``keyframes.reanchor_max_residual`` of that (a cube half of whose keyframes stay while the
        rest move, as where a loop closes, is left alone). A network learnt at drifted poses holds
        its surface where they put it; moved with its keyframes it keeps that surface in place
        relative to them instead of learning it again at the corrected poses."""
        from semslam.geometry import rigid_motion

        cfg = self.config
        out: Dict[WorkerKey, np.ndarray] = {}
        if cfg.reanchor_max_residual <= 0:
            return out
        for map_id, info in sorted(self.atlas.maps.items()):
            grid = self._grids.get(map_id)
            if grid is None or not grid.placed:
                continue
            for key in sorted_keys(info.subspaces):
                ids = sorted(k for k in info.subspaces[key] if k in self._keyframes)
                if len(ids) < 3 or not any(k in updates for k in ids) or key not in grid.cubes:
                    continue
                before = np.stack([self._keyframes[k].T_world_cam for k in ids])
                after = np.stack([updates[k] if k in updates else before[i] for i, k in enumerate(ids)])
                shift = float(np.linalg.norm(after[:, :3, 3] - before[:, :3, 3], axis=1).mean())
                if shift < cfg.reanchor_min_move_m:
                    continue
                T, res_m, _ = rigid_motion(before, after)
                if float(res_m.mean()) > cfg.reanchor_max_residual * shift:
                    continue
                grid.cubes[key] = grid.cubes[key].reanchored(T)
                out[(map_id, key)] = T
        return out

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
            grid = self._grids.get(rec.map_id)
            if grid is not None:
                grid.pending = [p for p in grid.pending if p.kf_id != kf_id]
            info = self.atlas.map(rec.map_id)
            for key in sorted_keys(rec.subspaces):
                info.subspaces[key].discard(kf_id)
                _add(routing.removed, (rec.map_id, key), kf_id)
        return routing

    def on_map_event(self, event: MapEvent) -> AtlasChange:
        """Apply an Atlas event: NEW_MAP parks the active map; MAP_RETURN parks it and makes an
        earlier map active again (its workers resume, ``AtlasChange.start_workers``); MAP_RESET
        discards it; LOOP_CLOSURE changes nothing here (its corrections arrive as pose updates)."""
        prev = self.active_map
        if event.kind == MapEventKind.NEW_MAP:
            return self.atlas.activate(event.map_id)
        if event.kind == MapEventKind.MAP_RETURN:
            if event.map_id not in self.atlas.maps:
                raise ValueError(f"map_return at frame {event.frame_index}: map {event.map_id} is unknown "
                                 f"(maps: {sorted(self.atlas.maps)})")
            return self.atlas.activate(event.map_id)
        if event.kind == MapEventKind.MAP_RESET:
            discarded = self.atlas.workers(prev)
            removed = self.keyframe_ids(prev)
            for kf_id in removed:
                del self._keyframes[kf_id]
            self.atlas.maps[prev].subspaces.clear()
            self._grids.pop(prev, None)  # a reset map's grid is placed anew
            change = self.atlas.activate(event.map_id)
            change.stop_workers = []  # nothing of a discarded map is kept
            change.discard_workers = discarded
            change.removed_keyframes = removed
            return change
        return AtlasChange(prev, prev)

    def merge_maps(self, absorbed: int, into: int, poses: Mapping[int, np.ndarray],
                   max_residual_m: float = 0.01, max_residual_deg: float = 0.5) -> "MergeResult":
        """Map ``absorbed`` was welded into map ``into`` (MAP_MERGE), its keyframes now at ``poses``
        (``{kf id: (4, 4) T_world_cam}`` in ``into``'s frame; others of the output may be there too).
        The absorbed map's grid, with its networks, is re-anchored by the one rigid transform that
        best moves its keyframes to their new poses (``rigid_motion``), so in its grid frame a
        keyframe that moved with the map did not move at all; what moved otherwise (a welding
        window's local BA) reaches its networks as pose updates. ``into`` becomes the active map."""
        from semslam.geometry import rigid_motion

        ids = [k for k in self.keyframe_ids(absorbed) if k in poses]
        T = np.eye(4)
        res_m = res_deg = np.zeros(0)
        if ids:
            before = np.stack([self._keyframes[k].T_world_cam for k in ids])
            after = np.stack([check_rigid(poses[k], f"merged pose of keyframe {k}") for k in ids])
            T, res_m, res_deg = rigid_motion(before, after)
        moved_maps = self.atlas.group(absorbed)  # what was merged into it before moves with it
        for m in moved_maps:
            self.grid(m).reanchor(T)
            for k in self.keyframe_ids(m):
                if k not in poses:  # not re-listed: it moved with its map
                    self._keyframes[k].T_world_cam = T @ self._keyframes[k].T_world_cam
        change = self.atlas.merge(absorbed, into)
        # the absorbed grid moved as one above; the welding window's corrections are pose updates
        routing = self.update_poses({k: v for k, v in poses.items() if k in self._keyframes}, reanchor=False)
        rigid = {}
        for m in moved_maps:
            for wk in self.atlas.workers(m):
                mine = [i for i, k in enumerate(ids) if k in self.atlas.maps[m].subspaces.get(wk[1], ())]
                rigid[wk] = bool(not mine or (res_m[mine].max() <= max_residual_m
                                              and res_deg[mine].max() <= max_residual_deg))
        return MergeResult(change, routing, T, len(ids), rigid)

    # -- internals ----------------------------------------------------------------------------------

    def _assign(self, info, key: SubspaceKey, kf_id: int, routing: Routing) -> None:
        new_worker = key not in info.subspaces
        info.subspaces.setdefault(key, set()).add(kf_id)
        _add(routing.added, (info.map_id, key), kf_id)
        if new_worker:
            (routing.start_workers if self.atlas.is_active(info.map_id) else routing.new_parked_workers).append(
                (info.map_id, key))
