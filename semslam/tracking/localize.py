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


@dataclass(frozen=True)
class MapPointFeatures:
    """A tracked frame's ORB descriptors ``(M, 32) uint8`` that lie on its map points, with those
    points ``(M, 3) float64`` (its camera frame): what ``localize_against`` matches a frame to."""

    descriptors: np.ndarray
    points: np.ndarray


def map_point_features(
    rgb_ref: np.ndarray, points_ref: np.ndarray, uv_ref: np.ndarray, cfg: LocalizeConfig = LocalizeConfig()
) -> MapPointFeatures:
    """The ORB features of ``rgb_ref: (H, W, 3) uint8`` within ``cfg.match_px`` of the pixels
    ``uv_ref: (N, 2)`` of its map points ``points_ref: (N, 3)`` (camera frame), each with its point."""
    points_ref = np.asarray(points_ref, np.float64).reshape(-1, 3)
    uv_ref = np.asarray(uv_ref, np.float64).reshape(-1, 2)
    kp_ref, des_ref = orb_features(rgb_ref, cfg.features)
    if not len(kp_ref) or not len(uv_ref):
        return MapPointFeatures(np.zeros((0, 32), np.uint8), np.zeros((0, 3)))
    # each tracked-frame feature stands for the map point at its pixel, if one is that close
    d2 = ((kp_ref[:, None, :] - uv_ref[None, :, :]) ** 2).sum(-1)
    nearest = d2.argmin(1)
    keep = d2[np.arange(len(kp_ref)), nearest] <= cfg.match_px**2
    return MapPointFeatures(des_ref[keep], points_ref[nearest[keep]])


def localize_against(
    rgb: np.ndarray, ref: MapPointFeatures, intr: Intrinsics, cfg: LocalizeConfig = LocalizeConfig()
) -> Optional[np.ndarray]:
    """``T_ref_cam (4, 4) float64``: the pose of the camera of ``rgb: (H, W, 3) uint8`` in the
    camera frame of the tracked frame whose map-point features ``ref`` are
    (``map_point_features``); None when too few matches agree."""
    if len(ref.points) < cfg.min_inliers:
        return None
    kp, des = orb_features(rgb, cfg.features)
    if len(kp) < cfg.min_inliers:
        return None
    matches = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=True).match(ref.descriptors, des)
    if len(matches) < cfg.min_inliers:
        return None
    obj = ref.points[[m.queryIdx for m in matches]]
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
