"""PnP against a tracked frame's map points (``semslam.tracking.localize``), on the first frames of
synthetic/room0 (640x480, rendered directly) with their exact depth standing in for ORB-SLAM3's
map points."""

import numpy as np
import pytest

from semslam.geometry import invert_T
from semslam.geometry.se3 import rotation_angle_deg
from semslam.geometry.triangulate import orb_features
from semslam.tracking.localize import LocalizeConfig, localize_against, map_point_features


@pytest.fixture
def scene(room0_frames):
    """``(intrinsics, frames)``: room0's first 9 frames."""
    intr, frames = room0_frames
    return intr, frames[:9]


def map_points(frame, intr, n=1000, scale=1.0):
    """A tracked frame's "map points": its ORB keypoints with the exact depth there, in its camera
    frame times ``scale`` (a monocular map's own unit), and their pixels."""
    uv, _ = orb_features(frame.rgb, n)
    z = frame.depth[np.round(uv[:, 1]).astype(int), np.round(uv[:, 0]).astype(int)].astype(np.float64)
    uv, z = uv[z > 0], z[z > 0]
    p = np.stack([(uv[:, 0] - intr.cx) / intr.fx * z, (uv[:, 1] - intr.cy) / intr.fy * z, z], 1)
    return p * scale, uv


@pytest.mark.parametrize("scale", [1.0, 0.37])
def test_a_frame_is_localised_against_the_points_another_frame_sees(scene, scale):
    """Frames 0-7 against frame 8's points: the relative pose of the reference within 1 cm and
    0.3 degrees, with the translation in the points' unit (a monocular map's scale)."""
    intr, frames = scene
    ref = frames[8]
    pts, uv = map_points(ref, intr, scale=scale)
    for q in frames[:8]:
        T = localize_against(q.rgb, map_point_features(ref.rgb, pts, uv), intr)
        assert T is not None, q.index
        T_true = invert_T(ref.T_world_cam) @ q.T_world_cam
        assert np.linalg.norm(T[:3, 3] / scale - T_true[:3, 3]) < 0.01
        assert rotation_angle_deg(T[:3, :3].T @ T_true[:3, :3]) < 0.3


def test_no_pose_when_the_points_do_not_match(scene):
    """Too few points, or points whose pixels carry no feature of the tracked frame: None."""
    intr, frames = scene
    ref = frames[8]
    pts, uv = map_points(ref, intr)
    assert localize_against(frames[0].rgb, map_point_features(ref.rgb, pts[:10], uv[:10]), intr) is None
    far = uv + 40.0  # no feature of the tracked frame lies at these pixels
    near_none = map_point_features(ref.rgb, pts, far, LocalizeConfig(match_px=1.0))
    assert localize_against(frames[0].rgb, near_none, intr) is None
    # a black frame has no features
    assert localize_against(np.zeros_like(frames[0].rgb), map_point_features(ref.rgb, pts, uv), intr) is None
    # the points moved: they no longer fit the pixels consistently
    rng = np.random.default_rng(0)
    shuffled = pts[rng.permutation(len(pts))]
    assert localize_against(frames[0].rgb, map_point_features(ref.rgb, shuffled, uv), intr) is None
