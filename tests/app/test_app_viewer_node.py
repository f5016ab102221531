"""The viewer process's message handling: what the feed's messages become in the recording."""

from __future__ import annotations

import json
from collections import Counter

import numpy as np
import rerun as rr

from semslam.config.loader import load_config
from semslam.geometry import Intrinsics, make_T
from semslam.ipc.messages import MapEventMsg, MeshMsg, PreviewMsg, StatsMsg, TrackMsg
from semslam.keyframes.cube import Cube
from semslam.tracking.base import MapEventKind, TrackState
from semslam.viz import paths
from semslam.viz.config import ViewerConfig
from semslam.viz.viewer import Viewer
from semslam_app.viewer_node import ViewerNode

INTR = Intrinsics(fx=50.0, fy=50.0, cx=31.5, cy=23.5, width=64, height=48)


def _node(rrd) -> ViewerNode:
    node = ViewerNode.__new__(ViewerNode)  # no sockets: the handling only
    node.cfg = load_config(overrides=["device=cpu", "runtime.viewer_image_scale=0.5"])
    node.intrinsics = INTR
    node.viewer = Viewer(ViewerConfig(mode="save"), recording_path=rrd)
    node.init_state()
    return node


def _rows(rrd, entity: str) -> list:
    out = []
    for chunk in rr.chunk.RrdReader(str(rrd)).store().stream().to_chunks():
        if str(chunk.entity_path).lstrip("/") == entity:
            out.extend(chunk.to_record_batch().to_pylist())
    return out


def test_feed_to_recording(tmp_path):
    rrd = tmp_path / "recording.rrd"
    node = _node(rrd)
    rng = np.random.default_rng(0)
    cube = Cube((0, 0, 0), [0.0, 0.0, 1.0], 5.0, 0.5)
    node._on(StatsMsg(role="keyframes", values={"subspace": "0_0_0", "map": 0, "cube": json.dumps(cube.to_dict())}))
    for i in range(12):
        T = make_T(np.eye(3), [0.05 * i, 0.0, 0.0])
        node._on(TrackMsg(frame_index=i, timestamp=i / 30, state=TrackState.OK, map_id=0, T_world_cam=T,
                          keyframe_id=i if i % 4 == 0 else None))
        if i % 5 == 0:  # the tracker's camera images, half size, with the pose again
            node._on(PreviewMsg(map_id=0, subspace="camera", step=i, T_world_cam=T, losses={"scale": 0.5},
                                images={"rgb": rng.integers(0, 255, (24, 32, 3), dtype=np.uint8),
                                        "depth": np.ones((24, 32), np.float32)}))
        node._on(StatsMsg(role="mapper/0/0_0_0", values={"loss": 0.1, "iterations": 10 * i, "keyframes": 1}))
    node._on(PreviewMsg(map_id=0, subspace="0_0_0", step=110, images={"rgb": np.zeros((12, 16, 3), np.uint8)}))
    for _publisher in ("tracker", "keyframes"):  # both publish the loop closure
        node._on(MapEventMsg(event=MapEventKind.LOOP_CLOSURE, map_id=0, frame_index=9, detail="moved 3 keyframes"))
    node._on(MeshMsg(map_id=0, subspace="0_0_0", vertices=rng.random((3, 3)).astype(np.float32),
                     faces=np.array([[0, 1, 2]], np.int32), colors=np.full((3, 3), 90, np.uint8),
                     semantic_colors=np.full((3, 3), 20, np.uint8)))
    node.teardown()

    log = [r["TextLog:text"][0] for r in _rows(rrd, paths.LOG) if r.get("TextLog:text")]
    assert sum("loop_closure" in line for line in log) == 1, log
    assert sum("network 0_0_0 started" in line for line in log) == 1, log
    cam = _rows(rrd, paths.CAMERA)
    frames = Counter(r["frame"] for r in cam if r.get("Transform3D:translation"))
    assert frames == Counter(range(12))  # one transform per frame
    pinholes = [r["Pinhole:resolution"] for r in cam if r.get("Pinhole:resolution")]
    assert pinholes == [[[32.0, 24.0]]]  # the images' size from the first frame on
    preview = [r for r in _rows(rrd, paths.preview_path(0, (0, 0, 0), "rgb")) if r.get("Image:buffer")]
    assert [(r["frame"], r["iteration"]) for r in preview] == [(11, 110)]
    loss = [r for r in _rows(rrd, paths.stats_path(0, (0, 0, 0), "log10_loss")) if r.get("Scalars:scalars")]
    assert sorted(r["frame"] for r in loss) == list(range(12))
    # one layout, sent with frame 0's pose and depth: its 3D eye is set (the two world tabs)
    reader = rr.chunk.RrdReader(str(rrd))
    (blueprint,) = reader.blueprints()
    eyes = [r for c in reader.store(store=blueprint).stream().to_chunks() for r in c.to_record_batch().to_pylist()
            if r.get("EyeControls3D:position") is not None]
    assert len(eyes) == 2
    assert {str(c.entity_path).lstrip("/") for c in rr.chunk.RrdReader(str(rrd)).store().stream().to_chunks()} >= {
        paths.mesh_path(0, (0, 0, 0)), paths.mesh_path(0, (0, 0, 0), semantic=True), paths.SUBSPACES}


def test_a_merge_moves_the_absorbed_maps_boxes(tmp_path):
    """After map 1 was merged into map 0 the manager sends map 1's re-anchored cube again: its box
    moves into map 0's frame and takes map 0's (active) colour."""
    from semslam.viz.viewer import subspace_boxes

    rrd = tmp_path / "recording.rrd"
    node = _node(rrd)
    cube0 = Cube((0, 0, 0), [0.0, 0.0, 1.0], 5.0, 0.5)
    cube1 = Cube((0, 0, 0), [1.0, 0.0, 1.0], 5.0, 0.5)
    T = make_T(np.eye(3), [3.0, -2.0, 0.0])

    def announce(m, cube):
        node._on(StatsMsg(role="keyframes", values={"subspace": "0_0_0", "map": m, "cube": json.dumps(cube.to_dict())}))

    announce(0, cube0)
    node._on(MapEventMsg(event=MapEventKind.NEW_MAP, map_id=1, frame_index=5, detail="map 1 started"))
    announce(1, cube1)
    before = subspace_boxes(node.cubes, node.active_map, node.merged_into)
    assert before["labels"] == ["map 0 / 0_0_0", "map 1 / 0_0_0 (active)"]
    node._on(MapEventMsg(event=MapEventKind.MAP_MERGE, map_id=0, frame_index=9, detail="map 1 merged into map 0",
                         from_map=1))
    announce(1, cube1.reanchored(T))
    after = subspace_boxes(node.cubes, node.active_map, node.merged_into)
    np.testing.assert_allclose(after["centers"][1], np.array(before["centers"][1]) + T[:3, 3], atol=1e-6)
    assert after["labels"] == ["map 0 / 0_0_0 (active)", "map 1 / 0_0_0 (in map 0) (active)"]
    np.testing.assert_array_equal(after["colors"][0], after["colors"][1])
    node.teardown()
    boxes = [r for r in _rows(rrd, paths.SUBSPACES) if r.get("Boxes3D:centers")]
    assert len(boxes) >= 3
    np.testing.assert_allclose(boxes[-1]["Boxes3D:centers"][1], after["centers"][1], atol=1e-5)
