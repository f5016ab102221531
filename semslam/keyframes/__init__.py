"""Keyframe manager core: keyframe set, subspaces, Atlas."""

from semslam.keyframes.atlas import Atlas, AtlasChange, MapInfo, WorkerKey
from semslam.keyframes.config import KeyframesConfig
from semslam.keyframes.frustum import frustum_subspaces
from semslam.keyframes.manager import KeyframeManagerCore, KeyframeRecord, Routing
from semslam.keyframes.subspace import (
    SubspaceKey,
    clip_to_subspace,
    key_id,
    parse_key_id,
    subspace_bounds,
    subspace_center,
    subspace_keys,
)

__all__ = [
    "Atlas", "AtlasChange", "MapInfo", "WorkerKey", "KeyframesConfig", "frustum_subspaces",
    "KeyframeManagerCore", "KeyframeRecord", "Routing", "SubspaceKey", "clip_to_subspace",
    "key_id", "parse_key_id", "subspace_bounds", "subspace_center", "subspace_keys",
]
