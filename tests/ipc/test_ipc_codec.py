"""Codec round trips for every message kind, and its protocol errors."""

from __future__ import annotations

import dataclasses
import struct

import msgpack
import numpy as np
import pytest

from semslam.errors import SemslamError
from semslam.geometry import make_T
from semslam.ipc import messages as M
from semslam.ipc.arrays import ArrayRef, InlineArray, to_array
from semslam.ipc.codec import decode, encode
from semslam.ipc.errors import ProtocolError
from semslam.ipc.keyframe_store import KeyframeRef
from semslam.ipc.shm import SlotRef
from semslam.tracking.base import MapEventKind, TrackState

H, W = 480, 640
rng = np.random.default_rng(0)


def _pose(seed: float) -> np.ndarray:
    c, s = np.cos(seed), np.sin(seed)
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return make_T(R, np.array([seed, -2.0 * seed, 0.25]))


def _one_of_each():
    rgb = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
    depth = rng.uniform(0.3, 5.0, (H, W)).astype(np.float32)
    kref = KeyframeRef(
        12, "semslam-ab-kf12", "/tmp/spill",
        {"rgb": ArrayRef("semslam-ab-kf12", 1024, "|u1", (H, W, 3), 1, 8)},
    )
    return [
        M.FrameMsg(7, 1.25, rgb, depth, semantic=rng.integers(0, 40, (H, W), dtype=np.int32), T_world_cam=_pose(0.3)),
        M.FrameMsg(
            8,
            1.5,
            ArrayRef("semslam-ab-ring-frames", 4096, "|u1", (H, W, 3), 6, 256),
            ArrayRef("semslam-ab-ring-frames", 925696, "<f4", (H, W), 6, 256),
            slot=SlotRef("semslam-ab-ring-frames", 2, 6),
        ),
        M.TrackMsg(7, 1.25, TrackState.OK, 0, _pose(0.1), keyframe_id=7),
        M.TrackMsg(9, 1.75, TrackState.LOST, 1, None, None),
        M.KeyframeMsg(
            12,
            0,
            2.0,
            _pose(0.5),
            kref,
            {"fx": 525.0, "fy": 525.0, "cx": 319.5, "cy": 239.5, "width": 640, "height": 480},
        ),
        M.KeyframeMsg(13, 0, 2.1, _pose(0.6), {"rgb": rgb, "depth": depth}, {"fx": 500.0}),
        M.PoseUpdatesMsg(0, {3: _pose(0.7), 12: _pose(0.8)}),
        M.MapEventMsg(MapEventKind.NEW_MAP, 1, 40, "tracking lost"),
        M.MapEventMsg(MapEventKind.LOOP_CLOSURE, 0, 90),
        M.KeyframeRemovedMsg([3, 5], map_id=0),
        M.AssignMsg(0, "1_0_-1", [3, 12], removed=[5], full=True, center=np.array([7.5, 2.5, -2.5])),
        M.PreviewMsg(
            0,
            "0_0_0",
            {"rgb": rgb[::4, ::4].copy(), "depth": depth[::4, ::4].copy()},
            step=300,
            losses={"rgb": 0.05},
            T_world_cam=_pose(0.2),
        ),
        M.MeshMsg(
            0,
            "0_0_0",
            rng.normal(size=(100, 3)).astype(np.float32),
            rng.integers(0, 100, (50, 3), dtype=np.int32),
            colors=rng.integers(0, 256, (100, 3), dtype=np.uint8),
        ),
        M.StatsMsg("tracker", {"fps": 29.5, "frames": 300, "state": "ok"}),
        M.HeartbeatMsg("mapper/0/1_0_0", 4242),
        M.StopMsg("SIGINT"),
        M.DoneMsg("tracker", {"frames": 300, "lost": [40, 41], "ate": {"rmse": 0.02}}),
    ]


def _equal(a, b) -> bool:
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return isinstance(a, np.ndarray) and isinstance(b, np.ndarray) and a.dtype == b.dtype and np.array_equal(a, b)
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(_equal(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return len(a) == len(b) and all(_equal(x, y) for x, y in zip(a, b))
    return a == b and type(a) is type(b)


def test_every_kind_has_a_round_trip_case():
    kinds = {type(m).KIND for m in _one_of_each()}
    core = {k for k, cls in M.MESSAGE_TYPES.items() if cls.__module__ == M.__name__}
    assert core <= kinds


@pytest.mark.parametrize("msg", _one_of_each(), ids=lambda m: f"{m.KIND}")
def test_round_trip(msg):
    msg.seq = 17
    out = decode(encode(msg))
    assert type(out) is type(msg)
    assert out.seq == 17 and out.stamp_ns == msg.stamp_ns
    for f in dataclasses.fields(msg):
        assert _equal(getattr(out, f.name), getattr(msg, f.name)), f.name


def test_poses_stay_float64_4x4_and_enums_typed():
    out = decode(encode(M.TrackMsg(3, 0.1, TrackState.OK, 0, _pose(1.0).astype(np.float32))))
    assert out.T_world_cam.dtype == np.float64 and out.T_world_cam.shape == (4, 4)
    assert out.state is TrackState.OK
    upd = decode(encode(M.PoseUpdatesMsg(2, {5: _pose(0.4)})))
    assert list(upd.poses) == [5] and np.allclose(upd.poses[5], _pose(0.4)) and upd.iterations == {}
    upd = decode(encode(M.PoseUpdatesMsg(2, {5: _pose(0.4), 6: _pose(0.5)}, iterations={6: 25})))
    assert upd.iterations == {6: 25} and sorted(upd.poses) == [5, 6]


def test_envelope_is_a_plain_msgpack_map():
    env = msgpack.unpackb(encode(M.StopMsg("bye", seq=3)), raw=False)
    assert env["kind"] == "stop" and env["v"] == M.StopMsg.VERSION and env["seq"] == 3
    assert isinstance(env["stamp_ns"], int) and env["payload"] == {"reason": "bye", "role": ""}


def test_inline_and_reference_arrays_resolve_through_one_function():
    a = rng.normal(size=(4, 5)).astype(np.float32)
    assert np.array_equal(to_array(InlineArray.from_array(a)), a)
    decoded = decode(encode(M.PreviewMsg(0, "s", {"x": InlineArray.from_array(a)}))).images["x"]
    assert isinstance(decoded, np.ndarray) and np.array_equal(to_array(decoded), a)


def _raw(kind, v, payload):
    return msgpack.packb({"kind": kind, "v": v, "seq": 1, "stamp_ns": 5, "payload": payload}, use_bin_type=True)


def test_version_mismatch_names_kind_and_both_versions():
    with pytest.raises(ProtocolError) as e:
        decode(_raw("track", 99, {}))
    msg = str(e.value)
    assert "'track'" in msg and "99" in msg and str(M.TrackMsg.VERSION) in msg
    assert isinstance(e.value, SemslamError) and "\n" not in msg


def test_unknown_kind():
    with pytest.raises(ProtocolError, match="unknown message kind 'teleport'"):
        decode(_raw("teleport", 1, {}))


def test_malformed_input():
    with pytest.raises(ProtocolError, match="not valid msgpack"):
        decode(b"\xc1\x00garbage")
    with pytest.raises(ProtocolError, match="map"):
        decode(msgpack.packb([1, 2, 3]))
    with pytest.raises(ProtocolError, match="does not match its schema"):
        decode(_raw("stop", 1, {"reason": "x", "bogus": 1}))
    with pytest.raises(ProtocolError, match=r"\(4, 4\)"):
        decode(_raw("pose_updates", 2, {"map_id": 0, "poses": {1: [[1.0, 0.0]]}}))
    with pytest.raises(ProtocolError, match=r"without a new pose: \[2\]"):
        decode(_raw("pose_updates", 2, {"map_id": 0, "poses": {1: np.eye(4).tolist()}, "iterations": {2: 5}}))
    with pytest.raises(ProtocolError, match="must be one of"):
        decode(_raw("track", 1, {"frame_index": 1, "timestamp": 0.0, "state": "dancing", "map_id": 0}))


def _ext_array(dtype, shape, raw):
    header = msgpack.packb([dtype, shape])
    return struct.pack("<I", len(header)) + header + raw


def test_no_pickle_no_object_arrays():
    with pytest.raises(TypeError):
        encode(M.DoneMsg("x", {"obj": object()}))
    with pytest.raises(ProtocolError, match="not allowed"):
        encode(M.PreviewMsg(0, "s", {"o": np.array([object()], dtype=object)}))
    bad = _ext_array("|O", [1], b"\x00" * 8)
    payload = {"map_id": 0, "subspace": "s", "images": {"o": msgpack.ExtType(1, bad)}}
    with pytest.raises(ProtocolError, match="not allowed"):
        decode(_raw("preview", 1, payload))
    short = _ext_array("<f4", [4, 4], b"\x00" * 8)
    with pytest.raises(ProtocolError, match="needs 64 bytes"):
        decode(_raw("preview", 1, {"map_id": 0, "subspace": "s", "images": {"o": msgpack.ExtType(1, short)}}))


def test_tracking_output_becomes_messages_in_apply_order():
    from semslam.ipc.convert import tracking_messages
    from semslam.tracking.base import MapEvent, TrackingOutput

    out = TrackingOutput(
        40, 1.3, TrackState.OK, 1, _pose(0.2), keyframe_id=40,
        pose_updates={10: _pose(0.1)}, removed_keyframes=[20],
        events=[MapEvent(MapEventKind.NEW_MAP, 1, 40, "lost")],
    )
    msgs = [decode(encode(m)) for m in tracking_messages(out)]
    assert [m.KIND for m in msgs] == ["map_event", "keyframe_removed", "pose_updates", "track"]
    assert msgs[0].event is MapEventKind.NEW_MAP and msgs[0].map_id == 1
    assert msgs[1].keyframe_ids == [20]
    assert np.allclose(msgs[2].poses[10], _pose(0.1))
    assert msgs[3].keyframe_id == 40 and np.allclose(msgs[3].T_world_cam, _pose(0.2))
    lost = tracking_messages(TrackingOutput(41, 1.4, TrackState.LOST, 1))
    assert [m.KIND for m in lost] == ["track"] and lost[0].T_world_cam is None
