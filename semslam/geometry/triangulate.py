"""Sparse surface points of posed RGB images: ORB matches between views, triangulated.

Mapping without depth (``mapping.use_depth: false``) learns its geometry from colour alone, which
on a CPU budget leaves holes and floaters. The cameras' poses are known (a tracker's, or the
reference), so features matched between two views give surface points by triangulation, the
sparse points structure-from-motion gives (and that ORB-SLAM3's map points are, where that tracker
runs). Matches are kept only where both views agree: on the epipolar line of the known poses,
in front of both cameras, reprojected within a pixel or two, and seen with enough parallax.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import List, Sequence, Tuple

import cv2
import numpy as np

from semslam.geometry.camera import Intrinsics, project_points
from semslam.geometry.se3 import invert_T, transform_points


@dataclass(frozen=True)
class TriangulationConfig:
    """What a match must pass to become a point."""

    #: ORB features per image
    features: int = 2000
    #: each view is matched with this many of the views after it
    neighbours: int = 6
    #: the most distance (px) of a match from the epipolar line of the known poses
    max_epipolar_px: float = 1.0
    #: the most reprojection error (px) of the triangulated point in either view
    max_reprojection_px: float = 1.0
    #: the least angle (degrees) between the two rays: below it depth is noise. Measured on
    #: synthetic/room0 (every 10th frame at its reference pose, the other defaults; error: the
    #: point's depth against the nearest reference depth within a pixel): 2 degrees gave 748 points
    #: a view (median), 1.9 cm median and 8.3 cm 90th-percentile error; 6 degrees 273 points,
    #: 1.0 and 4.0 cm
    min_parallax_deg: float = 6.0
    #: the least depth (m) in both views
    min_depth: float = 0.05


def orb_features(rgb: np.ndarray, n: int) -> Tuple[np.ndarray, np.ndarray]:
    """Keypoints ``(K, 2) float64`` (pixels) and descriptors ``(K, 32) uint8`` of ``rgb: (H, W, 3)
    uint8``: OpenCV's ORB, at most ``n``."""
    gray = cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2GRAY)
    kps, des = cv2.ORB_create(nfeatures=int(n)).detectAndCompute(gray, None)
    if des is None or not kps:
        return np.zeros((0, 2)), np.zeros((0, 32), np.uint8)
    return np.array([k.pt for k in kps], np.float64), des


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def fundamental(K: np.ndarray, T_world_a: np.ndarray, T_world_b: np.ndarray) -> np.ndarray:
    """``F (3, 3)`` with ``x_b^T F x_a = 0`` for pixels (homogeneous) of one point in views a and b."""
    T_b_a = invert_T(T_world_b) @ T_world_a
    R, t = T_b_a[:3, :3], T_b_a[:3, 3]
    Ki = np.linalg.inv(K)
    return Ki.T @ _skew(t) @ R @ Ki


def triangulate_pair(
    uv_a: np.ndarray, des_a: np.ndarray, uv_b: np.ndarray, des_b: np.ndarray,
    intr: Intrinsics, T_world_a: np.ndarray, T_world_b: np.ndarray, cfg: TriangulationConfig,
) -> np.ndarray:
    """World points ``(M, 3) float64`` of the features of view a (``uv_a (Ka, 2)``, ``des_a``)
    matched to those of view b (cross-checked Hamming matches) that pass ``cfg``'s tests, at poses
    ``T_world_a``, ``T_world_b (4, 4)``."""
    if len(uv_a) == 0 or len(uv_b) == 0:
        return np.zeros((0, 3))
    base = np.linalg.norm(T_world_a[:3, 3] - T_world_b[:3, 3])
    if base < 1e-6:
        return np.zeros((0, 3))
    matches = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=True).match(des_a, des_b)
    if not matches:
        return np.zeros((0, 3))
    ia = np.array([m.queryIdx for m in matches])
    ib = np.array([m.trainIdx for m in matches])
    pa, pb = uv_a[ia], uv_b[ib]
    K = intr.K
    F = fundamental(K, T_world_a, T_world_b)
    ha = np.c_[pa, np.ones(len(pa))]
    hb = np.c_[pb, np.ones(len(pb))]
    lines = ha @ F.T  # epipolar lines in b
    dist = np.abs((lines * hb).sum(1)) / np.maximum(np.linalg.norm(lines[:, :2], axis=1), 1e-12)
    keep = dist < cfg.max_epipolar_px
    pa, pb = pa[keep], pb[keep]
    if len(pa) == 0:
        return np.zeros((0, 3))
    T_a_world, T_b_world = invert_T(T_world_a), invert_T(T_world_b)
    Xh = cv2.triangulatePoints(K @ T_a_world[:3], K @ T_b_world[:3], pa.T, pb.T)
    with np.errstate(divide="ignore", invalid="ignore"):
        X = (Xh[:3] / Xh[3]).T
    ok = np.isfinite(X).all(1)
    for T_cam_world, p in ((T_a_world, pa), (T_b_world, pb)):
        uv, z = project_points(transform_points(T_cam_world, np.where(ok[:, None], X, 0.0)), intr)
        ok &= z > cfg.min_depth
        ok &= np.linalg.norm(uv - p, axis=1) < cfg.max_reprojection_px
    ra = X - T_world_a[:3, 3]
    rb = X - T_world_b[:3, 3]
    cos = (ra * rb).sum(1) / np.maximum(np.linalg.norm(ra, axis=1) * np.linalg.norm(rb, axis=1), 1e-12)
    ok &= cos < np.cos(np.deg2rad(cfg.min_parallax_deg))
    return X[ok]


def keyframe_points(
    images: Sequence[np.ndarray], T_world_cams: np.ndarray, intr: Intrinsics,
    cfg: TriangulationConfig = TriangulationConfig(),
) -> List[np.ndarray]:
    """Each view's surface points in its own camera frame, ``(M_i, 3) float32``: its features
    triangulated with those of each of the ``cfg.neighbours`` views after it (``images: (H, W, 3)
    uint8`` in order, at ``T_world_cams: (K, 4, 4)``). A point found between views i and j is given
    to both, each in its own frame, so every view has points of what it sees."""
    T_world_cams = np.asarray(T_world_cams, np.float64)
    if len(images) != len(T_world_cams):
        raise ValueError(f"keyframe_points: {len(images)} images but {len(T_world_cams)} poses")
    feats = [orb_features(im, cfg.features) for im in images]
    world: List[List[np.ndarray]] = [[] for _ in images]
    for i in range(len(images)):
        for j in range(i + 1, min(len(images), i + 1 + cfg.neighbours)):
            X = triangulate_pair(*feats[i], *feats[j], intr, T_world_cams[i], T_world_cams[j], cfg)
            if len(X):
                world[i].append(X)
                world[j].append(X)
    out = []
    for T, parts in zip(T_world_cams, world):
        X = np.concatenate(parts) if parts else np.zeros((0, 3))
        out.append(transform_points(invert_T(T), X).astype(np.float32))
    return out
