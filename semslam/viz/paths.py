"""Entity paths of the recording (one place, so the logger, the blueprint and tests agree).

Per frame (``frame`` timeline): ``world/camera`` holds the camera's Transform3D and Pinhole, its
images are ``world/camera/image/{rgb,depth,semantic}``. Map state: ``world/trajectory``,
``world/keyframes``, ``world/subspaces`` and one ``world/mesh/<map>/<subspace>`` per worker.
Per worker (``iteration`` timeline): ``mapper/<map>/<subspace>/preview/{rgb,depth,semantic}`` and
``mapper/<map>/<subspace>/loss/<name>``. Run state: ``status/active_map``, ``status/log``.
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
MAPPER = "mapper"
STATUS = "status"
ACTIVE_MAP = "status/active_map"
LOG = "status/log"

#: timelines
FRAME_TIMELINE = "frame"
ITERATION_TIMELINE = "iteration"


def mesh_path(map_id: int, key: SubspaceKey) -> str:
    """``world/mesh/<map>/<subspace>`` of one worker's mesh."""
    return f"{MESH}/{int(map_id)}/{key_id(key)}"


def mapper_path(map_id: int, key: SubspaceKey) -> str:
    """``mapper/<map>/<subspace>``: root of one worker's previews and loss curves."""
    return f"{MAPPER}/{int(map_id)}/{key_id(key)}"


def preview_path(map_id: int, key: SubspaceKey, channel: str) -> str:
    """``mapper/<map>/<subspace>/preview/<channel>`` (``rgb``, ``depth`` or ``semantic``)."""
    return f"{mapper_path(map_id, key)}/preview/{channel}"


def loss_path(map_id: int, key: SubspaceKey, name: str) -> str:
    """``mapper/<map>/<subspace>/loss/<name>``."""
    return f"{mapper_path(map_id, key)}/loss/{name}"
