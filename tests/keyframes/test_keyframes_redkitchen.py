"""Assignment on real 7-Scenes frames: every valid depth point of a keyframe lies in one of its subspaces."""

from __future__ import annotations

import numpy as np

from semslam.data.registry import open_dataset
from semslam.geometry import transform_points
from semslam.geometry.camera import backproject_depth
from semslam.keyframes.config import KeyframesConfig
from semslam.keyframes.manager import KeyframeManagerCore
from semslam.keyframes.subspace import point_keys
from semslam.tracking.config import GtTrackerConfig
from semslam.tracking.gt import GtTracker


def test_real_keyframes_cover_their_depth(redkitchen_dir, feed):
    seq = open_dataset(redkitchen_dir, format="7scenes", max_frames=60)
    # the lattice of 1 m cubes (margin 0.25 m), so that the kitchen spans many subspaces; default stride 16
    manager = KeyframeManagerCore(KeyframesConfig(subspace_size=1.0, margin=0.25, placement="lattice"))
    tracker = GtTracker(GtTrackerConfig())
    frames = {}
    for frame in seq:
        out = tracker.track(frame)
        np.testing.assert_allclose(out.T_world_cam, frame.T_world_cam, atol=1e-12)
        feed(manager, out, seq.intrinsics, frame.depth, images=frame.index)
        if out.is_keyframe:
            frames[out.keyframe_id] = frame
    assert len(frames) >= 4 and len(manager.workers()) > 4
    for kf_id, frame in frames.items():
        valid = frame.depth > 0
        world = transform_points(frame.T_world_cam, backproject_depth(frame.depth, seq.intrinsics)[valid])
        assigned = set(manager.subspaces_of(kf_id))
        keys = {tuple(int(v) for v in row) for row in np.unique(point_keys(world, 1.0), axis=0)}
        assert keys <= assigned, f"keyframe {kf_id}: full-resolution depth reaches {keys - assigned}"
        # free space counts too: the cube half-way along the central ray is assigned
        d = frame.depth[240, 320]
        if d > 0:
            mid = frame.T_world_cam[:3, 3] + 0.5 * d * frame.T_world_cam[:3, 2]
            assert tuple(int(v) for v in point_keys(mid[None], 1.0)[0]) in assigned
