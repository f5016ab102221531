"""Entity paths of the recording (one place, so the logger, the blueprint and tests agree).

Per frame (``frame`` timeline): ``world/camera`` holds the camera's Transform3D and Pinhole, its
images are ``world/camera/image/{rgb,depth,semantic}``. Map state: ``world/trajectory``,
``world/keyframes``, ``world/subspaces`` and per worker ``world/mesh/<map>/<subspace>`` (RGB) and
``world/mesh_semantic/<map>/<subspace>``. Per worker (``iteration`` and ``frame`` timelines):
``mapper/preview/<channel>/<map>/<subspace>`` (``rgb``, ``depth``, ``semantic``: one tile per
network under one root, so one view shows them all; its label at
``mapper/preview/<channel>/label/<map>/<subspace>``) and ``mapper/stats/<name>/<map>/<subspace>``
(one plot per statistic shows every network). Run state: ``status/active_map``, ``status/log``.
"""

from __future__ import annotations

from semslam.keyframes.subspace import SubspaceKey, key_id

WORLD = "world"
CAMERA = "world/camera"
CAMERA_IMAGE = "world/camera/image"
CAMERA_RGB = "world/camera/image/rgb"
CAMERA_DEPTH = "world/camera/image/depth"
CAMERA_SEMANTIC = "world/camera/image/semantic"
TRAJECTORY = "world/trajectory"
KEYFRAMES = "world/keyframes"
SUBSPACES = "world/subspaces"
MESH = "world/mesh"
MESH_SEMANTIC = "world/mesh_semantic"
MAPPER = "mapper"
PREVIEW = "mapper/preview"
STATS = "mapper/stats"
STATUS = "status"
ACTIVE_MAP = "status/active_map"
LOG = "status/log"

#: timelines
FRAME_TIMELINE = "frame"
ITERATION_TIMELINE = "iteration"


def mesh_path(map_id: int, key: SubspaceKey, semantic: bool = False) -> str:
    """``world/mesh/<map>/<subspace>`` of one worker's mesh (``world/mesh_semantic/...`` with ``semantic``)."""
    return f"{MESH_SEMANTIC if semantic else MESH}/{int(map_id)}/{key_id(key)}"


def preview_root(channel: str) -> str:
    """``mapper/preview/<channel>``: every network's preview tile of one channel."""
    return f"{PREVIEW}/{channel}"


def preview_path(map_id: int, key: SubspaceKey, channel: str) -> str:
    """``mapper/preview/<channel>/<map>/<subspace>`` (``rgb``, ``depth`` or ``semantic``)."""
    return f"{preview_root(channel)}/{int(map_id)}/{key_id(key)}"


def preview_label_path(map_id: int, key: SubspaceKey, channel: str) -> str:
    """``mapper/preview/<channel>/label/<map>/<subspace>``: the label of a network's tile, in the
    preview view's own coordinates (rerun 0.41 draws a 2D label where its box is before the
    entity's transform: under the tile, which is translated, every label would sit on the first tile)."""
    return f"{preview_root(channel)}/label/{int(map_id)}/{key_id(key)}"


def stats_root(name: str) -> str:
    """``mapper/stats/<name>``: one statistic of every network."""
    return f"{STATS}/{name}"


def stats_path(map_id: int, key: SubspaceKey, name: str) -> str:
    """``mapper/stats/<name>/<map>/<subspace>``."""
    return f"{stats_root(name)}/{int(map_id)}/{key_id(key)}"
