"""Typed messages of the runtime, one dataclass per kind.

On the wire every message is a msgpack map ``{"kind", "v", "seq", "stamp_ns", "payload"}`` (see
``semslam.ipc.codec``). Each class has ``KIND`` (the wire name) and ``VERSION`` (bump it whenever
its fields change meaning; a peer with another version gets a ``ProtocolError``).

Array fields accept ``np.ndarray`` / ``InlineArray`` (bytes on the wire, for peers on another host)
or ``ArrayRef`` (shared memory, same host); ``semslam.ipc.arrays.to_array`` resolves any of them.
Poses are ``T_world_cam`` (4, 4) float64 camera-to-world; they are validated on construction.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field
from typing import Any, ClassVar, Dict, List, Optional, Type, Union

import numpy as np

from semslam.ipc.arrays import ArrayField, ArrayRef, InlineArray
from semslam.ipc.errors import ProtocolError
from semslam.ipc.shm import SlotRef
from semslam.tracking.base import MapEventKind, TrackState

#: kind -> message class; filled by ``@register``.
MESSAGE_TYPES: Dict[str, Type["Message"]] = {}


def register(cls: Type["Message"]) -> Type["Message"]:
    """Class decorator adding a message class to ``MESSAGE_TYPES`` under its ``KIND``."""
    if cls.KIND in MESSAGE_TYPES:
        raise ValueError(f"message kind {cls.KIND!r} registered twice")
    MESSAGE_TYPES[cls.KIND] = cls
    return cls


@dataclass
class Message:
    """Base of all messages: ``seq`` (per-sender counter, set by the sender) and ``stamp_ns`` (wall clock)."""

    KIND: ClassVar[str] = ""
    VERSION: ClassVar[int] = 0

    seq: int = field(default=0, kw_only=True)
    stamp_ns: int = field(default_factory=time.time_ns, kw_only=True)


def _pose(value: Any, what: str, optional: bool = True) -> Optional[np.ndarray]:
    if value is None:
        if optional:
            return None
        raise ProtocolError(f"{what} is missing")
    if isinstance(value, (InlineArray,)):
        value = value.to_array()
    T = np.asarray(value, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ProtocolError(f"{what} must be a finite (4, 4) matrix, got shape {T.shape}")
    return T


def _enum(enum_cls, value: Any, what: str):
    if isinstance(value, enum_cls):
        return value
    try:
        return enum_cls(value)
    except ValueError:
        choices = ", ".join(m.value for m in enum_cls)
        raise ProtocolError(f"{what} must be one of {choices}, got {value!r}") from None


def _optional_int(value: Any) -> Optional[int]:
    return None if value is None else int(value)


@register
@dataclass
class FrameMsg(Message):
    """source -> tracker: one frame. Arrays are ring references (same host) or inline.

    ``slot`` names the ring slot to ack once the frame is read (None for inline frames).
    ``T_world_cam``: the dataset's reference pose, when it has one.
    """

    KIND: ClassVar[str] = "frame"
    VERSION: ClassVar[int] = 1

    index: int
    timestamp: float
    rgb: ArrayField
    depth: ArrayField
    semantic: Optional[ArrayField] = None
    instance: Optional[ArrayField] = None
    T_world_cam: Optional[np.ndarray] = None
    slot: Optional[SlotRef] = None

    def __post_init__(self) -> None:
        self.T_world_cam = _pose(self.T_world_cam, f"frame {self.index} T_world_cam")


@register
@dataclass
class TrackMsg(Message):
    """tracker -> manager/viewer: the tracking result of one frame (``T_world_cam`` None when lost)."""

    KIND: ClassVar[str] = "track"
    VERSION: ClassVar[int] = 1

    frame_index: int
    timestamp: float
    state: TrackState
    map_id: int
    T_world_cam: Optional[np.ndarray] = None
    keyframe_id: Optional[int] = None

    def __post_init__(self) -> None:
        self.state = _enum(TrackState, self.state, f"track {self.frame_index} state")
        self.T_world_cam = _pose(self.T_world_cam, f"track {self.frame_index} T_world_cam")
        self.keyframe_id = _optional_int(self.keyframe_id)


@register
@dataclass
class KeyframeMsg(Message):
    """tracker -> manager -> workers: a new keyframe.

    ``images``: a ``KeyframeRef`` into the keyframe store (same host) or a dict ``rgb``/``depth``/
    ``semantic`` -> array (inline, for remote workers; also what the tracker sends the manager
    before the store holds it). ``intrinsics``: fx, fy, cx, cy, width, height. ``iterations``
    (manager -> worker): the iterations this worker owes the keyframe, its share of the budget.
    ``map_points`` (tracker -> manager -> workers, RGB-only runs): ``(N, 3) float32`` the tracker's
    sparse map points this keyframe saw, in its camera frame, or None (the tracker gives none): they
    place it in its subspaces and hold its network's surface (``mapping.w_points``).
    """

    KIND: ClassVar[str] = "keyframe"
    VERSION: ClassVar[int] = 2

    keyframe_id: int
    map_id: int
    timestamp: float
    T_world_cam: np.ndarray
    images: Any  # KeyframeRef | Dict[str, ArrayField]; Any to avoid an import cycle with the store
    intrinsics: Dict[str, float] = field(default_factory=dict)
    iterations: int = 0
    map_points: Optional[ArrayField] = None

    def __post_init__(self) -> None:
        self.T_world_cam = _pose(self.T_world_cam, f"keyframe {self.keyframe_id} T_world_cam", optional=False)


@register
@dataclass
class PoseUpdatesMsg(Message):
    """tracker -> manager -> workers: new poses of keyframes of map ``map_id`` (local BA, loop closing).

    ``iterations`` (manager -> worker): keyframe id -> the iterations this worker owes it again,
    for the keyframes the update moved in its network's frame (``Routing.moved``)."""

    KIND: ClassVar[str] = "pose_updates"
    VERSION: ClassVar[int] = 2

    map_id: int
    poses: Dict[int, np.ndarray] = field(default_factory=dict)
    iterations: Dict[int, int] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.poses = {int(k): _pose(v, f"pose update of keyframe {k}", optional=False) for k, v in self.poses.items()}
        self.iterations = {int(k): int(n) for k, n in self.iterations.items()}
        unknown = sorted(set(self.iterations) - set(self.poses))
        if unknown:
            raise ProtocolError(f"pose update owes iterations on keyframes without a new pose: {unknown}")


@register
@dataclass
class MapEventMsg(Message):
    """tracker -> manager: an Atlas event (``event``: new_map, map_return, map_reset, loop_closure,
    map_merge; ``from_map``: the absorbed map of a merge, else -1; ``poses``: a merge's new poses of
    the absorbed map's keyframes, in the surviving map's frame)."""

    KIND: ClassVar[str] = "map_event"
    VERSION: ClassVar[int] = 2

    event: MapEventKind
    map_id: int
    frame_index: int
    detail: str = ""
    from_map: int = -1
    poses: Dict[int, np.ndarray] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.event = _enum(MapEventKind, self.event, "map_event event")
        self.poses = {int(k): _pose(v, f"merged pose of keyframe {k}", optional=False) for k, v in self.poses.items()}


@register
@dataclass
class KeyframeRemovedMsg(Message):
    """tracker -> manager -> workers: keyframes culled or discarded with a reset map."""

    KIND: ClassVar[str] = "keyframe_removed"
    VERSION: ClassVar[int] = 1

    keyframe_ids: List[int] = field(default_factory=list)
    map_id: Optional[int] = None

    def __post_init__(self) -> None:
        self.keyframe_ids = [int(k) for k in self.keyframe_ids]


@register
@dataclass
class AssignMsg(Message):
    """manager -> worker: the keyframe ids of subspace ``subspace`` (e.g. ``"1_0_0"``) of map ``map_id``.

    ``full``: the list is the whole set (else ``keyframe_ids`` are additions); ``removed``: ids that
    left the subspace. ``center``: the subspace centre c_i in world coordinates, (3,) float64.
    """

    KIND: ClassVar[str] = "assign"
    VERSION: ClassVar[int] = 2

    map_id: int
    subspace: str
    keyframe_ids: List[int] = field(default_factory=list)
    removed: List[int] = field(default_factory=list)
    full: bool = False
    center: Optional[np.ndarray] = None
    #: the worker's cube after its map was re-anchored by a merge (``Cube.to_dict``), else empty
    cube: Dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.keyframe_ids = [int(k) for k in self.keyframe_ids]
        self.removed = [int(k) for k in self.removed]
        if self.center is not None:
            c = np.asarray(self.center, dtype=np.float64)
            if c.shape != (3,):
                raise ProtocolError(f"assign center must be (3,), got {c.shape}")
            self.center = c


@register
@dataclass
class PreviewMsg(Message):
    """worker -> viewer: rendered preview images (``rgb``, ``depth``, ``semantic``...) and losses."""

    KIND: ClassVar[str] = "preview"
    VERSION: ClassVar[int] = 1

    map_id: int
    subspace: str
    images: Dict[str, ArrayField] = field(default_factory=dict)
    step: int = 0
    losses: Dict[str, float] = field(default_factory=dict)
    T_world_cam: Optional[np.ndarray] = None

    def __post_init__(self) -> None:
        self.T_world_cam = _pose(self.T_world_cam, "preview T_world_cam")


@register
@dataclass
class MeshMsg(Message):
    """worker -> viewer: a sub-mesh in world coordinates.

    ``vertices`` (V, 3) float32, ``faces`` (F, 3) int32, ``colors`` optional (V, 3) uint8,
    ``semantic_colors`` optional (V, 3) uint8.
    """

    KIND: ClassVar[str] = "mesh"
    VERSION: ClassVar[int] = 1

    map_id: int
    subspace: str
    vertices: ArrayField
    faces: ArrayField
    colors: Optional[ArrayField] = None
    semantic_colors: Optional[ArrayField] = None


@register
@dataclass
class StatsMsg(Message):
    """any -> viewer/orchestrator: a flat dict of numbers and strings (loss, fps, queue sizes...)."""

    KIND: ClassVar[str] = "stats"
    VERSION: ClassVar[int] = 1

    role: str
    values: Dict[str, Union[int, float, str]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for k, v in self.values.items():
            if not isinstance(v, (int, float, str)) and not isinstance(v, np.generic):
                raise ProtocolError(f"stats value {k!r} must be a number or a string, got {type(v).__name__}")


@register
@dataclass
class HeartbeatMsg(Message):
    """child -> orchestrator, every ``transport.heartbeat_period_s``."""

    KIND: ClassVar[str] = "heartbeat"
    VERSION: ClassVar[int] = 1

    role: str
    pid: int = field(default_factory=os.getpid)


@register
@dataclass
class StopMsg(Message):
    """orchestrator -> children (control channel): stop now. ``role``: empty = everyone, a role
    (``tracker``), or a role prefix (``mapper`` = every worker, ``mapper/0`` = map 0's workers)."""

    KIND: ClassVar[str] = "stop"
    VERSION: ClassVar[int] = 1

    reason: str = ""
    role: str = ""


@register
@dataclass
class DoneMsg(Message):
    """child -> orchestrator: the child finished its work (``summary``: what it wants reported)."""

    KIND: ClassVar[str] = "done"
    VERSION: ClassVar[int] = 1

    role: str
    summary: Dict[str, Any] = field(default_factory=dict)
    ok: bool = True
    error: str = ""


__all__ = [
    "MESSAGE_TYPES",
    "ArrayRef",
    "AssignMsg",
    "DoneMsg",
    "FrameMsg",
    "HeartbeatMsg",
    "InlineArray",
    "KeyframeMsg",
    "KeyframeRemovedMsg",
    "MapEventMsg",
    "MeshMsg",
    "Message",
    "PoseUpdatesMsg",
    "PreviewMsg",
    "SlotRef",
    "StatsMsg",
    "StopMsg",
    "TrackMsg",
    "register",
]
