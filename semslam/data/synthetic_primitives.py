"""The solid primitives of the synthetic scene: exact signed distance, ray intersection, surface
frame (normal, texture coordinates) and triangle mesh of boxes, vertical cylinders and spheres.

Sign convention: positive in free space. A solid primitive is negative inside; the room shell
(``inverted=True``, a box seen from inside) is negative outside. Free space is the intersection of
what every primitive leaves free, so the scene SDF ``min_k sdf_k`` is exact wherever it is
positive (the distance to a union of solids is the minimum of the distances) and has the right
sign everywhere.

Faces: a box has 6 (code ``2 * axis + (normal along +axis)``), a cylinder 3 (0 side, 1 bottom,
2 top), a sphere 1. Each face has its own class, instance and texture.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Tuple

import numpy as np
import trimesh

from semslam.data.synthetic_texture import Texture

NUM_FACES = {"box": 6, "cylinder": 3, "sphere": 1}
_EPS = 1e-7


@dataclass(frozen=True)
class Primitive:
    """One solid (or, for the room shell, one hollow box).

    ``center``: box / cylinder / sphere centre (m). ``size``: box half extents ``(hx, hy, hz)``;
    cylinder ``(radius, half_height)`` (axis along +z); sphere ``(radius,)``. ``yaw``: box rotation
    about +z (rad). ``classes`` / ``instances`` / ``textures``: one per face.
    """

    kind: str
    center: Tuple[float, float, float]
    size: Tuple[float, ...]
    classes: Tuple[int, ...]
    instances: Tuple[int, ...]
    textures: Tuple[Texture, ...]
    yaw: float = 0.0
    inverted: bool = False
    name: str = ""

    def __post_init__(self) -> None:
        n = NUM_FACES[self.kind]
        for what in ("classes", "instances", "textures"):
            if len(getattr(self, what)) != n:
                raise ValueError(f"{self.kind} '{self.name}' needs {n} {what}, got {len(getattr(self, what))}")

    @property
    def R(self) -> np.ndarray:
        """Rotation local -> world (3, 3)."""
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])

    def aabb(self) -> np.ndarray:
        """World axis-aligned bounds ``(2, 3)``: min and max corner."""
        c = np.asarray(self.center, dtype=np.float64)
        if self.kind == "box":
            h = np.abs(self.R) @ np.asarray(self.size, dtype=np.float64)
        elif self.kind == "cylinder":
            h = np.array([self.size[0], self.size[0], self.size[1]])
        else:
            h = np.full(3, self.size[0])
        return np.stack([c - h, c + h])

    def to_dict(self) -> dict:
        return {"kind": self.kind, "name": self.name, "center": list(self.center), "size": list(self.size),
                "yaw": self.yaw, "inverted": self.inverted, "classes": list(self.classes),
                "instances": list(self.instances), "textures": [t.to_dict() for t in self.textures]}


# --- signed distance --------------------------------------------------------------------------
def primitive_sdf(p: Primitive, points: np.ndarray) -> np.ndarray:
    """Signed distance ``(N,)`` of ``points: (N, 3)`` to ``p``'s surface, positive on its free side."""
    q = np.asarray(points, dtype=np.float64) - np.asarray(p.center)
    if p.kind == "box":
        q = np.abs(q @ p.R) - np.asarray(p.size)
        d = np.linalg.norm(np.maximum(q, 0.0), axis=1) + np.minimum(q.max(axis=1), 0.0)
    elif p.kind == "cylinder":
        r, hh = p.size
        qq = np.stack([np.hypot(q[:, 0], q[:, 1]) - r, np.abs(q[:, 2]) - hh], axis=1)
        d = np.linalg.norm(np.maximum(qq, 0.0), axis=1) + np.minimum(qq.max(axis=1), 0.0)
    else:
        d = np.linalg.norm(q, axis=1) - p.size[0]
    return -d if p.inverted else d


# --- ray intersection -------------------------------------------------------------------------
def intersect(p: Primitive, origin: np.ndarray, dirs: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """Nearest hit of rays ``origin + t * dirs`` (``origin: (3,)``, ``dirs: (N, 3)``, any length)
    with ``p``'s surface from its free side: ``t: (N,)`` (inf on a miss) and ``face: (N,) int8``."""
    o = np.asarray(origin, dtype=np.float64) - np.asarray(p.center)
    if p.kind == "box":
        return _intersect_box(p, o, dirs)
    if p.kind == "cylinder":
        return _intersect_cylinder(p, o, dirs)
    return _intersect_sphere(p, o, dirs)


def _intersect_box(p: Primitive, o: np.ndarray, dirs: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    # slab test, one axis at a time on contiguous (N,) arrays (the hot loop of the ray caster)
    R = p.R
    o_l = R.T @ o
    h = np.asarray(p.size)
    n = len(dirs)
    t_near = np.full(n, -np.inf)
    t_far = np.full(n, np.inf)
    axis = np.zeros(n, dtype=np.int8)
    positive = np.zeros(n, dtype=bool)
    with np.errstate(divide="ignore", invalid="ignore"):
        for k in range(3):
            dk = dirs @ R[:, k] if p.yaw else np.ascontiguousarray(dirs[:, k])
            hk = np.copysign(h[k], dk)
            far = (hk - o_l[k]) / dk
            if p.inverted:
                upd = far < t_far
                t_far = np.where(upd, far, t_far)
                positive = np.where(upd, dk > 0, positive)  # leaving through the + face
            else:
                near = (-hk - o_l[k]) / dk
                upd = near > t_near
                t_near = np.where(upd, near, t_near)
                positive = np.where(upd, dk < 0, positive)  # entering through the + face
                np.minimum(t_far, far, out=t_far)
            axis[upd] = k
    if p.inverted:
        t = np.where(t_far > _EPS, t_far, np.inf)
    else:
        t = np.where((t_near <= t_far) & (t_near > _EPS), t_near, np.inf)
    return t, (2 * axis + positive).astype(np.int8)


def _intersect_cylinder(p: Primitive, o: np.ndarray, d: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    r, hh = p.size
    a = d[:, 0] ** 2 + d[:, 1] ** 2
    b = 2.0 * (o[0] * d[:, 0] + o[1] * d[:, 1])
    c = o[0] ** 2 + o[1] ** 2 - r * r
    disc = b * b - 4.0 * a * c
    with np.errstate(divide="ignore", invalid="ignore"):
        t_side = (-b - np.sqrt(np.maximum(disc, 0.0))) / (2.0 * a)
        z = o[2] + t_side * d[:, 2]
        ok_side = (disc >= 0) & (a > 0) & (t_side > _EPS) & (np.abs(z) <= hh)
        t_side = np.where(ok_side, t_side, np.inf)
        # the camera is outside every solid, so only the cap facing it can be hit first
        cap_z = np.where(o[2] > 0, hh, -hh)
        t_cap = (cap_z - o[2]) / d[:, 2]
        x = o[0] + t_cap * d[:, 0]
        y = o[1] + t_cap * d[:, 1]
        ok_cap = (t_cap > _EPS) & (x * x + y * y <= r * r)
    t_cap = np.where(ok_cap, t_cap, np.inf)
    t = np.minimum(t_side, t_cap)
    face = np.where(t_cap < t_side, 2 if o[2] > 0 else 1, 0).astype(np.int8)
    return t, face


def _intersect_sphere(p: Primitive, o: np.ndarray, d: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    r = p.size[0]
    a = np.einsum("ij,ij->i", d, d)
    b = 2.0 * (d @ o)
    c = o @ o - r * r
    disc = b * b - 4.0 * a * c
    with np.errstate(invalid="ignore"):
        t = (-b - np.sqrt(disc)) / (2.0 * a)
    t = np.where((disc >= 0) & (t > _EPS), t, np.inf)
    return t, np.zeros(len(d), dtype=np.int8)


# --- surface frame ----------------------------------------------------------------------------
def surface_frame(p: Primitive, points: np.ndarray, face: int) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """At ``points: (N, 3)`` on face ``face``: unit normals ``(N, 3)`` towards free space, texture
    coordinates ``uv: (N, 2)`` in metres, and the u-stretch ``(N,)`` of the parameterisation."""
    q = np.asarray(points, dtype=np.float64) - np.asarray(p.center)
    n = len(q)
    ones = np.ones(n)
    if p.kind == "box":
        axis, positive = divmod(int(face), 2)
        R = p.R
        h = np.asarray(p.size)
        # the normal is constant over a face; local coordinates column by column (a (N, 3) @
        # (3, 3) matmul is several times slower than this)
        sign = (1.0 if positive else -1.0) * (-1.0 if p.inverted else 1.0)
        normal = np.broadcast_to(sign * R[:, axis], (n, 3))
        others = [k for k in range(3) if k != axis]
        cols = [(q[:, 0] * R[0, k] + q[:, 1] * R[1, k] + q[:, 2] * R[2, k]) if p.yaw else q[:, k] for k in others]
        # offset by the half size so texture coordinates start at a face corner
        uv = np.stack([cols[0] + h[others[0]], cols[1] + h[others[1]]], axis=1)
        return normal, uv, ones
    if p.kind == "cylinder":
        r, hh = p.size
        if face == 0:
            nrm = np.stack([q[:, 0], q[:, 1], np.zeros(n)], axis=1) / r
            uv = np.stack([r * (np.arctan2(q[:, 1], q[:, 0]) + np.pi), q[:, 2] + hh], axis=1)
            return nrm, uv, ones
        nrm = np.zeros((n, 3))
        nrm[:, 2] = 1.0 if face == 2 else -1.0
        return nrm, q[:, :2] + r, ones
    r = p.size[0]
    nrm = q / np.linalg.norm(q, axis=1, keepdims=True)
    lat = np.arcsin(np.clip(nrm[:, 2], -1.0, 1.0))
    lon = np.arctan2(nrm[:, 1], nrm[:, 0]) + np.pi
    uv = np.stack([r * lon, r * (lat + np.pi / 2)], axis=1)
    return nrm, uv, np.maximum(np.cos(lat), 1e-3)


# --- mesh -------------------------------------------------------------------------------------
def primitive_mesh(p: Primitive) -> Tuple[trimesh.Trimesh, np.ndarray]:
    """Triangle mesh of ``p`` (normals towards free space) and the face code ``(F,)`` of each
    triangle. Curved surfaces are tessellated finely (deviation well under a millimetre)."""
    if p.kind == "box":
        mesh = trimesh.creation.box(extents=2.0 * np.asarray(p.size))
        if p.inverted:
            mesh.invert()
        local_n = mesh.face_normals * (-1.0 if p.inverted else 1.0)  # outward of the solid box
        axis = np.argmax(np.abs(local_n), axis=1)
        codes = 2 * axis + (local_n[np.arange(len(axis)), axis] > 0)
    elif p.kind == "cylinder":
        r, hh = p.size
        sections = int(np.clip(np.ceil(2 * np.pi * r / 0.01), 32, 256))
        mesh = trimesh.creation.cylinder(radius=r, height=2 * hh, sections=sections)
        nz = mesh.face_normals[:, 2]
        codes = np.where(nz > 0.9, 2, np.where(nz < -0.9, 1, 0))
    else:
        mesh = trimesh.creation.icosphere(subdivisions=5 if p.size[0] > 0.2 else 4, radius=p.size[0])
        codes = np.zeros(len(mesh.faces), dtype=np.int64)
    T = np.eye(4)
    T[:3, :3] = p.R
    T[:3, 3] = p.center
    mesh.apply_transform(T)
    return mesh, codes.astype(np.int8)
