"""Sub-meshes of the subspace networks and the merged global mesh (pure functions on trimesh)."""

from __future__ import annotations

from pathlib import Path
from typing import Optional, Sequence, Tuple

import numpy as np
import trimesh

from semslam.keyframes.cube import Cube, owner_of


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


def submesh_in_map(local_mesh: trimesh.Trimesh, cubes: Sequence[Cube], index: int) -> trimesh.Trimesh:
    """The sub-mesh of ``cubes[index]``, stored in its local frame, moved to the map frame and cut
    to the faces that cube answers for: those whose centroid (grid frame) has it as its owner among
    all the ``cubes`` of the map (``semslam.keyframes.cube.owner_of``), so neighbouring sub-meshes,
    which overlap by the margin, neither overlap nor leave a gap once merged."""
    cube = cubes[index]
    kept = local_mesh
    if len(local_mesh.faces):
        centroids_grid = np.asarray(local_mesh.triangles_center, dtype=np.float64) + cube.center
        kept = clip_faces(local_mesh, owner_of(centroids_grid, cubes) == index)
    out = kept.copy()
    out.vertices = cube.local_to_map(np.asarray(kept.vertices))
    return out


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


def merged_map_mesh(parts: Sequence[Tuple[trimesh.Trimesh, int]], cubes: Sequence[Cube]) -> trimesh.Trimesh:
    """``(local mesh, index of its cube in cubes)`` of subspaces of one map -> the merged map-frame
    mesh (``cubes``: every cube of that map, meshed or not)."""
    return merge_meshes([submesh_in_map(m, cubes, i) for m, i in parts])
