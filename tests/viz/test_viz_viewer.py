"""The rerun viewer core: a saved recording reads back with the expected entities; serve answers on loopback."""

from __future__ import annotations

import io
import socket
import subprocess
import sys
import time
import urllib.request
import warnings
from pathlib import Path

import numpy as np
import pytest
import rerun as rr

from semslam.config.typed import from_dict
from semslam.errors import ConfigError
from semslam.geometry import Intrinsics, make_T
from semslam.keyframes.cube import Cube
from semslam.semantics.palette import Palette
from semslam.viz import paths
from semslam.viz.browser import free_port, wait_port
from semslam.viz.config import ViewerConfig
from semslam.viz.viewer import Viewer, ViewerError, rerun_cli_binary

INTR = Intrinsics(fx=50.0, fy=50.0, cx=31.5, cy=23.5, width=64, height=48)


def _entities(path: Path) -> set:
    return {str(p).lstrip("/") for p in rr.chunk.RrdReader(str(path)).store().schema().entity_paths()}


def _log_everything(v: Viewer) -> None:
    pal = Palette.create(4, ["unknown", "wall", "floor", "chair"])
    v.log_classes(pal.colours, pal.names)
    rng = np.random.default_rng(0)
    for i in range(3):
        T = make_T(np.eye(3), [0.1 * i, 0, 0])
        v.log_frame(i, INTR, T, rgb=rng.integers(0, 255, (48, 64, 3), dtype=np.uint8),
                    depth=rng.uniform(0.5, 3, (48, 64)).astype(np.float32),
                    semantic=rng.integers(0, 4, (48, 64)).astype(np.int32), timestamp=i / 30)
    v.log_frame(3, INTR, None)  # lost: no pose
    v.log_trajectory({0: rng.random((3, 3)), 1: rng.random((4, 3))}, frame_index=3)
    v.log_keyframes({0: np.eye(4), 2: np.eye(4)}, {0: 0, 2: 0}, frame_index=3)
    rot = make_T(np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]), [0.5, 0.0, 0.0])
    v.log_subspaces({(0, (0, 0, 0)): Cube((0, 0, 0), [0.0, 0.0, 1.4], 5.0, 0.25),
                     (1, (-1, 0, 2)): Cube((-1, 0, 2), [-5.0, 0.0, 10.0], 5.0, 0.25, rot)}, active_map=1, frame_index=3)
    verts = rng.random((4, 3))
    faces = np.array([[0, 1, 2], [1, 2, 3]])
    v.log_mesh(0, (0, 0, 0), verts, faces, vertex_colors=np.full((4, 3), 200, np.uint8), translation=[2.5, 2.5, 2.5])
    v.log_mesh(1, (-1, 0, 2), verts, faces, class_ids=np.array([1, 2, 3, 1]))
    v.log_preview(1, (-1, 0, 2), 100, rgb=np.zeros((12, 16, 3), np.uint8), depth=np.ones((12, 16)),
                  semantic=np.zeros((12, 16), np.int32))
    v.log_stats(1, (-1, 0, 2), 100, {"total": 0.5, "depth": 0.1})
    v.log_active_map(1, 3, "tracking lost")
    v.log_text("done")


def test_save_reads_back_with_expected_entities(tmp_path):
    rrd = tmp_path / "recording.rrd"
    with Viewer(ViewerConfig(mode="save"), recording_path=rrd) as v:
        _log_everything(v)
    assert rrd.stat().st_size > 0
    expected = {
        paths.WORLD, paths.CAMERA, paths.CAMERA_RGB, paths.CAMERA_DEPTH, paths.CAMERA_SEMANTIC,
        paths.TRAJECTORY, paths.KEYFRAMES, paths.SUBSPACES, "world/mesh/0/0_0_0", "world/mesh/1/-1_0_2",
        "mapper/preview/rgb/1/-1_0_2", "mapper/preview/depth/1/-1_0_2", "mapper/preview/semantic/1/-1_0_2",
        "mapper/stats/total/1/-1_0_2", "mapper/stats/depth/1/-1_0_2", paths.ACTIVE_MAP, paths.LOG,
    }
    got = _entities(rrd)
    assert expected <= got, expected - got


def _columns(path: Path, entity: str) -> dict:
    """Column name -> values (all rows, all chunks) of one entity of a saved recording."""
    out: dict = {}
    for chunk in rr.chunk.RrdReader(str(path)).store().stream().to_chunks():
        if str(chunk.entity_path).lstrip("/") == entity:
            batch = chunk.to_record_batch()
            for name in batch.schema.names:
                out.setdefault(name, []).extend(batch.column(name).to_pylist())
    return out


def test_image_stride_timelines_and_pinhole(tmp_path):
    rrd = tmp_path / "recording.rrd"
    with Viewer(ViewerConfig(mode="save", image_stride=2), recording_path=rrd) as v:
        v.log_frame(7, INTR, np.eye(4), rgb=np.zeros((48, 64, 3), np.uint8))
        v.log_stats(0, (0, 0, 0), 42, {"total": 0.25})
    cam = _columns(rrd, paths.CAMERA)
    assert cam["Pinhole:resolution"][0] == [[32.0, 24.0]]
    K = np.array(cam["Pinhole:image_from_camera"][0][0]).reshape(3, 3).T  # stored column-major
    np.testing.assert_allclose(K, [[INTR.fx / 2, 0, INTR.cx / 2], [0, INTR.fy / 2, INTR.cy / 2], [0, 0, 1]])
    assert cam["frame"][0] == 7
    rgb = _columns(rrd, paths.CAMERA_RGB)
    from PIL import Image

    assert Image.open(io.BytesIO(bytes(rgb["EncodedImage:blob"][0][0]))).size == (32, 24)  # JPEG
    loss = _columns(rrd, "mapper/stats/total/0/0_0_0")
    assert loss["iteration"] == [42] and "frame" not in loss  # stats do not inherit the frame time
    assert loss["Scalars:scalars"] == [[0.25]]


def test_two_viewers_record_separately(tmp_path):
    a, b = tmp_path / "a.rrd", tmp_path / "b.rrd"
    va = Viewer(ViewerConfig(mode="save"), recording_path=a)
    vb = Viewer(ViewerConfig(mode="save"), recording_path=b)
    va.log_text("only a")
    vb.log_mesh(0, (1, 0, 0), np.zeros((3, 3)), np.array([[0, 1, 2]]))
    va.close()
    vb.close()
    va.close()  # idempotent
    assert paths.LOG in _entities(a) and "world/mesh/0/1_0_0" not in _entities(a)
    assert "world/mesh/0/1_0_0" in _entities(b) and paths.LOG not in _entities(b)


def test_none_mode_is_a_no_op(tmp_path):
    v = Viewer(ViewerConfig(mode="none"))
    assert not v.enabled and v.rec is None
    _log_everything(v)
    v.close()
    assert list(tmp_path.iterdir()) == []


def test_save_into_missing_folder_is_a_clear_error(tmp_path):
    with pytest.raises(ViewerError, match="does not exist"):
        Viewer(ViewerConfig(mode="save"), recording_path=tmp_path / "nope" / "recording.rrd")


def _listening_addresses(port: int) -> set:
    """Local IPv4 addresses (hex, as /proc/net/tcp writes them) listening on ``port``."""
    out = set()
    for line in Path("/proc/net/tcp").read_text().splitlines()[1:]:
        fields = line.split()
        addr, p = fields[1].split(":")
        if fields[3] == "0A" and int(p, 16) == port:
            out.add(addr)
    return out


def test_serve_answers_on_loopback_only():
    grpc_port, web_port = free_port(), free_port()
    cfg = ViewerConfig(mode="serve", grpc_port=grpc_port, web_port=web_port)
    v = Viewer(cfg)
    try:
        _log_everything(v)
        v.flush()
        assert wait_port(grpc_port, 30.0)
        assert wait_port(web_port, 30.0)  # the web viewer child takes a moment to start
        if Path("/proc/net/tcp").exists():
            assert _listening_addresses(grpc_port) == {"0100007F"}
            assert _listening_addresses(web_port) == {"0100007F"}
        assert v.urls["grpc"] == f"rerun+http://127.0.0.1:{grpc_port}/proxy"
        with urllib.request.urlopen(f"http://127.0.0.1:{web_port}/", timeout=10) as r:
            assert r.status == 200
        web = v._web
    finally:
        v.close()
    assert web.poll() is not None  # the web viewer child is gone, and nothing listens any more
    end = time.monotonic() + 10
    while time.monotonic() < end and (_listening_addresses(grpc_port) or _listening_addresses(web_port)):
        time.sleep(0.2)
    if Path("/proc/net/tcp").exists():
        assert not _listening_addresses(grpc_port) and not _listening_addresses(web_port)


def test_serve_refuses_a_taken_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        with pytest.raises(ViewerError, match="in use"):
            Viewer(ViewerConfig(mode="serve", grpc_port=s.getsockname()[1], web_viewer=False))


def test_connect_streams_to_a_grpc_server(tmp_path):
    """``connect`` mode against rerun's own gRPC server saving what it receives."""
    port = free_port()
    rrd = tmp_path / "received.rrd"
    server = subprocess.Popen([str(rerun_cli_binary()), "--serve-grpc", "--bind", "127.0.0.1", "--port", str(port),
                               "--save", str(rrd)], stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL)
    try:
        assert wait_port(port, 30.0)
        v = Viewer(ViewerConfig(mode="connect", url=f"rerun+http://127.0.0.1:{port}/proxy"))
        v.log_text("over grpc")
        v.log_mesh(0, (2, 0, -1), np.zeros((3, 3)), np.array([[0, 1, 2]]))
        v.close()
        got: set = set()
        end = time.monotonic() + 20
        while time.monotonic() < end and not {paths.LOG, "world/mesh/0/2_0_-1"} <= got:
            time.sleep(0.3)
            if rrd.exists():
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")  # the file has no footer while the server runs
                    try:
                        store = rr.chunk.RrdReader(str(rrd)).stream().collect()
                    except Exception:
                        continue
                got = {str(p).lstrip("/") for p in store.schema().entity_paths()}
        assert {paths.LOG, "world/mesh/0/2_0_-1"} <= got
    finally:
        server.terminate()
        server.wait(timeout=10)


def test_spawn_without_display_is_a_clear_error(monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    if not sys.platform.startswith("linux"):
        pytest.skip("display detection is Linux-only")
    with pytest.raises(ViewerError, match="needs a display"):
        Viewer(ViewerConfig(mode="spawn", grpc_port=free_port()))


def test_config_validation():
    assert from_dict(ViewerConfig, {"mode": "serve", "bind": "0.0.0.0"}).bind == "0.0.0.0"
    for bad in ({"bind": "localhost"}, {"grpc_port": 0}, {"image_stride": 0}, {"url": "http://x"}, {"mode": "tv"}):
        with pytest.raises(ConfigError):
            from_dict(ViewerConfig, bad)
