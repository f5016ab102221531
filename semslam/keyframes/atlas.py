"""The Atlas: which map is active, and per map the subspaces and their keyframes.

Only the active map receives new keyframes. A NEW_MAP event parks the active map (its workers
checkpoint and stop) and activates the new one, whose workers start as its keyframes arrive.
Re-activating a parked map (a tracker that relocalises into an old map) resumes its workers from
their checkpoints. A MAP_RESET discards the active map's keyframes; its workers are discarded,
not checkpointed. A MAP_MERGE welds one map into another (``merge``): the absorbed map keeps its
subspaces, keyframes and workers, now in the surviving map's frame, and is active whenever the
surviving map is (``is_active``; its workers neither stop nor start at the merge); the surviving
map becomes the active one (its workers resume if it was parked).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Dict, List, Mapping, Set, Tuple

from semslam.keyframes.subspace import SubspaceKey, sorted_keys

#: a mapper worker's identity: (map id, subspace key)
WorkerKey = Tuple[int, SubspaceKey]


@dataclass
class MapInfo:
    """One map: its subspaces with the ids of the keyframes assigned to each."""

    map_id: int
    subspaces: Dict[SubspaceKey, Set[int]] = field(default_factory=dict)

    def workers(self) -> List[WorkerKey]:
        """Every (map, subspace) of this map that ever had a keyframe, in key order."""
        return [(self.map_id, k) for k in sorted_keys(self.subspaces)]


@dataclass
class AtlasChange:
    """What a map event changes.

    - ``previous_active`` / ``active``: the active map id before and after.
    - ``stop_workers``: workers of the map that became non-active: checkpoint, then stop.
    - ``start_workers``: workers of a parked map that became active again: restart from checkpoints.
    - ``discard_workers``: workers of a map that was reset: stop without keeping their state.
    - ``removed_keyframes``: keyframe ids dropped with a reset map.
    """

    previous_active: int
    active: int
    stop_workers: List[WorkerKey] = field(default_factory=list)
    start_workers: List[WorkerKey] = field(default_factory=list)
    discard_workers: List[WorkerKey] = field(default_factory=list)
    removed_keyframes: List[int] = field(default_factory=list)

    @property
    def changed(self) -> bool:
        return self.previous_active != self.active or bool(self.discard_workers or self.removed_keyframes)


def merged_root(map_id: int, merged_into: Mapping[int, int]) -> int:
    """The map that ``map_id`` is part of: itself, or the map a merge welded it into, followed
    through later merges (``merged_into``: absorbed map -> the map it went into)."""
    m, seen = int(map_id), set()
    while m in merged_into and m not in seen:  # a tracker writes no cycle; a bad merges.json must not hang
        seen.add(m)
        m = int(merged_into[m])
    return m


@dataclass
class Atlas:
    """Maps by id and the active one. Map 0 is active from the start (a tracker's first map)."""

    active_map: int = 0
    maps: Dict[int, MapInfo] = field(default_factory=lambda: {0: MapInfo(0)})
    merged_into: Dict[int, int] = field(default_factory=dict)  # absorbed map -> the map it is part of

    def root(self, map_id: int) -> int:
        """The map ``map_id`` is part of (itself unless merged)."""
        return merged_root(map_id, self.merged_into)

    def group(self, map_id: int) -> List[int]:
        """``map_id``'s root map and every map merged into it, sorted."""
        r = self.root(map_id)
        return sorted(m for m in self.maps if self.root(m) == r)

    def is_active(self, map_id: int) -> bool:
        """Whether ``map_id`` is the active map or merged into it (its workers train)."""
        return self.root(map_id) == self.root(self.active_map)

    def map(self, map_id: int) -> MapInfo:
        """The map ``map_id`` (created empty if unknown)."""
        if map_id not in self.maps:
            self.maps[map_id] = MapInfo(map_id)
        return self.maps[map_id]

    @property
    def non_active_maps(self) -> List[int]:
        return sorted(m for m in self.maps if m != self.active_map)

    def workers(self, map_id: int) -> List[WorkerKey]:
        """Workers of ``map_id`` (every subspace that ever had a keyframe)."""
        return self.maps[map_id].workers() if map_id in self.maps else []

    def activate(self, map_id: int) -> AtlasChange:
        """Make ``map_id`` the active map; the previous one (with the maps merged into it) is parked."""
        prev = self.active_map
        if map_id == prev:
            return AtlasChange(prev, prev)
        self.map(map_id)
        stop = [w for m in self.group(prev) for w in self.workers(m)]
        resume = [w for m in self.group(map_id) for w in self.workers(m)]
        self.active_map = map_id
        return AtlasChange(prev, map_id, stop_workers=stop, start_workers=resume)

    def merge(self, absorbed: int, into: int) -> AtlasChange:
        """Weld map ``absorbed`` (and what was merged into it) into map ``into``, which becomes the
        active map. Workers of the group that was active go on; those of a parked ``into`` group resume."""
        if absorbed == into or self.root(absorbed) == self.root(into):
            raise ValueError(f"map {absorbed} cannot be merged into map {into}: they are one map already")
        prev = self.active_map
        was_active = set(self.group(prev))
        self.map(absorbed)
        self.map(into)
        self.merged_into[self.root(absorbed)] = self.root(into)
        self.active_map = self.root(into)
        resume = [w for m in self.group(into) if m not in was_active for w in self.workers(m)]
        stop = [w for m in was_active if not self.is_active(m) for w in self.workers(m)]
        return AtlasChange(prev, self.active_map, stop_workers=stop, start_workers=resume)
