"""A frame's pose from the map points another frame sees: ORB matches between the two, then PnP.

Monocular ORB-SLAM3 reports no pose for the frames before its map exists (it initialises from two
views with enough parallax, a few frames in) nor for the frames it lost before it tracks again. Once
a frame is tracked, the binding gives the map points it sees with their pixels; a held untracked
frame whose ORB features match the tracked frame's features at those pixels gets its pose by PnP
against the points (RANSAC, then Levenberg-Marquardt on the inliers), in the same map and scale.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import cv2
import numpy as np

from semslam.geometry.camera import Intrinsics
from semslam.geometry.se3 import invert_T, make_T
from semslam.geometry.triangulate import orb_features


@dataclass(frozen=True)
class LocalizeConfig:
    """What a PnP pose must pass to be kept."""

    #: ORB features per image
    features: int = 2000
    #: a tracked frame's feature stands for a map point within this many pixels of the point's pixel
    match_px: float = 2.0
    #: RANSAC inlier threshold (px)
    ransac_px: float = 2.0
    #: the least PnP inliers, and the least share of the 2D-3D matches they are
    min_inliers: int = 30
    min_inlier_ratio: float = 0.3


def localize_against(
    rgb: np.ndarray,
    rgb_ref: np.ndarray,
    points_ref: np.ndarray,
    uv_ref: np.ndarray,
    intr: Intrinsics,
    cfg: LocalizeConfig = LocalizeConfig(),
) -> Optional[np.ndarray]:
    """``T_ref_cam (4, 4) float64``: the pose of the camera of ``rgb: (H, W, 3) uint8`` in the
    camera frame of ``rgb_ref``, from ``points_ref: (N, 3)`` (map points in ``rgb_ref``'s camera
    frame) seen at pixels ``uv_ref: (N, 2)`` of ``rgb_ref``; None when too few matches agree."""
    points_ref = np.asarray(points_ref, np.float64).reshape(-1, 3)
    uv_ref = np.asarray(uv_ref, np.float64).reshape(-1, 2)
    if len(points_ref) < cfg.min_inliers:
        return None
    kp_ref, des_ref = orb_features(rgb_ref, cfg.features)
    kp, des = orb_features(rgb, cfg.features)
    if len(kp_ref) < cfg.min_inliers or len(kp) < cfg.min_inliers:
        return None
    # each tracked-frame feature stands for the map point at its pixel, if one is that close
    d2 = ((kp_ref[:, None, :] - uv_ref[None, :, :]) ** 2).sum(-1)
    nearest = d2.argmin(1)
    has_point = d2[np.arange(len(kp_ref)), nearest] <= cfg.match_px**2
    if has_point.sum() < cfg.min_inliers:
        return None
    ref_idx = np.flatnonzero(has_point)
    matches = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=True).match(des_ref[ref_idx], des)
    if len(matches) < cfg.min_inliers:
        return None
    obj = points_ref[nearest[ref_idx[[m.queryIdx for m in matches]]]]
    img = kp[[m.trainIdx for m in matches]]
    K = intr.K.astype(np.float64)
    ok, rvec, tvec, inliers = cv2.solvePnPRansac(obj, img, K, None, iterationsCount=300,
                                                 reprojectionError=cfg.ransac_px, confidence=0.999,
                                                 flags=cv2.SOLVEPNP_EPNP)
    if not ok or inliers is None or len(inliers) < max(cfg.min_inliers, cfg.min_inlier_ratio * len(matches)):
        return None
    inl = inliers.ravel()
    rvec, tvec = cv2.solvePnPRefineLM(obj[inl], img[inl], K, None, rvec, tvec)
    R, _ = cv2.Rodrigues(rvec)
    T_cam_ref = make_T(R, tvec.reshape(3))
    return invert_T(T_cam_ref)
