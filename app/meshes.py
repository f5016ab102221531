"""Sub-meshes of the subspace networks and the merged global mesh (pure functions on trimesh)."""

from __future__ import annotations

from pathlib import Path
from typing import List, Optional, Sequence, Tuple

import numpy as np
import trimesh

from semslam.keyframes.subspace import SubspaceKey, clip_to_subspace


def to_local(mesh: trimesh.Trimesh, center: np.ndarray) -> trimesh.Trimesh:
    """Copy of a world-frame mesh moved into the subspace's local frame ``t_S = t_G - c``."""
    out = mesh.copy()
    out.apply_translation(-np.asarray(center, dtype=np.float64))
    return out


def clip_faces(mesh: trimesh.Trimesh, keep: np.ndarray) -> trimesh.Trimesh:
    """Copy of ``mesh`` with only the faces where ``keep: (F,) bool``; vertex colours kept."""
    out = mesh.copy()
    out.update_faces(np.asarray(keep, dtype=bool))
    out.remove_unreferenced_vertices()
    return out


def global_submesh(local_mesh: trimesh.Trimesh, center: np.ndarray, key: SubspaceKey, size: float) -> trimesh.Trimesh:
    """A sub-mesh in its local frame moved to global coordinates (``t_G = t_S + c``) and clipped to
    its own cube (faces whose centroid lies inside; the cubes partition space, so neighbouring
    sub-meshes do not overlap after clipping). The grid may be shifted (``semslam_app.grid``): the
    cube is the one of ``key`` whose centre is ``center``."""
    c = np.asarray(center, dtype=np.float64)
    g = local_mesh.copy()
    g.apply_translation(c)
    if len(g.faces) == 0:
        return g
    grid_origin = c - (np.asarray(key, dtype=np.float64) + 0.5) * size
    return clip_faces(g, clip_to_subspace(g.triangles_center - grid_origin, key, size))


def merge_meshes(parts: Sequence[trimesh.Trimesh]) -> trimesh.Trimesh:
    """One mesh of all ``parts`` (empty parts skipped; vertex colours kept when all have them)."""
    parts = [p for p in parts if len(p.faces)]
    if not parts:
        return trimesh.Trimesh(vertices=np.zeros((0, 3)), faces=np.zeros((0, 3), dtype=np.int64), process=False)
    if len(parts) == 1:
        return parts[0].copy()
    return trimesh.util.concatenate(parts)


def load_mesh(path: Path) -> Optional[trimesh.Trimesh]:
    """A PLY mesh, or None when the file is absent or holds no faces."""
    path = Path(path)
    if not path.is_file():
        return None
    m = trimesh.load(path, process=False, force="mesh")
    if not isinstance(m, trimesh.Trimesh) or len(m.faces) == 0:
        return None
    return m


def mesh_arrays(mesh: trimesh.Trimesh) -> Tuple[np.ndarray, np.ndarray, Optional[np.ndarray]]:
    """``vertices (V, 3) float32, faces (F, 3) int32, colours (V, 3) uint8 or None`` of a mesh."""
    colors = None
    vc = getattr(mesh.visual, "vertex_colors", None)
    if mesh.visual.kind == "vertex" and vc is not None and len(vc) == len(mesh.vertices):
        colors = np.asarray(vc)[:, :3].astype(np.uint8)
    return np.asarray(mesh.vertices, np.float32), np.asarray(mesh.faces, np.int32), colors


def merged_run_meshes(entries: List[Tuple[trimesh.Trimesh, np.ndarray, SubspaceKey]], size: float) -> trimesh.Trimesh:
    """``(local mesh, centre, key)`` of every subspace of a map -> the merged global mesh."""
    return merge_meshes([global_submesh(m, c, k, size) for m, c, k in entries])
