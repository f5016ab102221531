"""What a person sees: one layout that opens on ``frame``, previews and losses on ``frame``, subspace
boxes around their networks' meshes, the up axis, image and pinhole sizes, batched and compacted
recordings that hold the same data as row-by-row logging."""

from __future__ import annotations

import io
from collections import Counter
from pathlib import Path
from typing import Optional

import numpy as np
import pytest
import rerun as rr

from semslam.geometry import Intrinsics, make_T, transform_points
from semslam.keyframes.cube import Cube
from semslam.viz import paths
from semslam.viz.config import ViewerConfig
from semslam.viz.viewer import LAYOUT_WAIT_FRAMES, Viewer, subspace_boxes

INTR = Intrinsics(fx=50.0, fy=50.0, cx=31.5, cy=23.5, width=64, height=48)
ROT = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])


def _chunks(path: Path, store=None) -> list:
    reader = rr.chunk.RrdReader(str(path))
    return list(reader.store(store=store).stream().to_chunks())


def _rows(path: Path, entity: str) -> list:
    """Every row of ``entity`` as a dict (controls and log_time dropped), sorted for comparison."""
    out = []
    for chunk in _chunks(path):
        if str(chunk.entity_path).lstrip("/") == entity:
            for row in chunk.to_record_batch().to_pylist():
                out.append({k: v for k, v in row.items() if not k.startswith("rerun.controls") and k != "log_time"})
    return sorted(out, key=repr)


def _columns(path: Path, entity: str, having: Optional[str] = None) -> dict:
    """Column -> values of ``entity``'s rows (aligned: None where a row lacks the column), only the
    rows with a value in column ``having`` when given."""
    rows = [r for r in _rows(path, entity) if having is None or r.get(having) is not None]
    names = sorted({k for row in rows for k in row})
    return {k: [row.get(k) for row in rows] for k in names}


def _image_sizes(path: Path, entity: str) -> list:
    """(width, height) of each image row of ``entity`` (raw or JPEG-encoded)."""
    from PIL import Image

    out = []
    for row in _rows(path, entity):
        for name in ("Image:format", "DepthImage:format"):
            if row.get(name):
                out.append((row[name][0]["width"], row[name][0]["height"]))
        if row.get("EncodedImage:blob"):
            out.append(Image.open(io.BytesIO(bytes(row["EncodedImage:blob"][0]))).size)
    return out


def _two_workers(v: Viewer) -> None:
    rng = np.random.default_rng(1)
    for i in range(30):
        v.log_frame(i, INTR, make_T(np.eye(3), [0.01 * i, 0, 0]), timestamp=i / 30)
        if i % 10 == 0:
            v.log_frame(i, INTR, None, rgb=rng.integers(0, 255, (24, 32, 3), dtype=np.uint8),
                        depth=rng.uniform(0.5, 3, (24, 32)).astype(np.float32))
        for w, key in enumerate(((0, 0, 0), (1, 0, 0))):
            v.log_stats(0, key, 10 * i + w, {"loss": 0.5 / (i + 1), "keyframes": i // 5}, frame_index=i)
            if i % 10 == 5:
                v.log_preview(0, key, 10 * i, rgb=np.zeros((12, 16, 3), np.uint8), depth=np.ones((12, 16)),
                              frame_index=i)
        if i % 10 == 0:
            v.log_trajectory({0: rng.random((i + 2, 3))}, frame_index=i)
            v.log_text(f"line {i}", frame_index=i)


def test_one_layout_per_run_opening_on_frame(tmp_path):
    rrd = tmp_path / "recording.rrd"
    with Viewer(ViewerConfig(mode="save"), recording_path=rrd) as v:
        _two_workers(v)  # two networks start: no new layout
    reader = rr.chunk.RrdReader(str(rrd))
    blueprints = reader.blueprints()
    assert len(blueprints) == 1
    panel = [row for chunk in _chunks(rrd, blueprints[0]) if str(chunk.entity_path) == "/time_panel"
             for row in chunk.to_record_batch().to_pylist()]
    assert any(row.get("TimePanelBlueprint:timeline") == [paths.FRAME_TIMELINE] for row in panel)
    # every view of the layout is in it once; its contents name no worker
    views = {str(c.entity_path) for c in _chunks(rrd, blueprints[0]) if str(c.entity_path).count("/") == 2
             and str(c.entity_path).startswith("/view/")}
    assert len(views) == 11  # 2 world tabs, 3 camera, 3 preview, 2 plots, 1 log


def test_previews_and_stats_on_frame_and_iteration(tmp_path):
    rrd = tmp_path / "recording.rrd"
    with Viewer(ViewerConfig(mode="save"), recording_path=rrd) as v:
        _two_workers(v)
    rgb = _columns(rrd, paths.preview_path(0, (1, 0, 0), "rgb"))
    assert sorted((f, i) for f, i in zip(rgb["frame"], rgb["iteration"]) if f is not None) == [
        (5, 50), (15, 150), (25, 250)]
    loss = _columns(rrd, paths.stats_path(0, (0, 0, 0), "log10_loss"), "Scalars:scalars")
    assert sorted(loss["frame"]) == list(range(30)) and sorted(loss["iteration"]) == [10 * i for i in range(30)]
    for f, s in zip(loss["frame"], loss["Scalars:scalars"]):  # loss is plotted as log10(loss)
        assert s[0] == pytest.approx(np.log10(0.5 / (f + 1)), abs=1e-6)
    kf = _columns(rrd, paths.stats_path(0, (1, 0, 0), "keyframes"), "Scalars:scalars")
    names = [c for c in _columns(rrd, paths.stats_path(0, (1, 0, 0), "keyframes"))["SeriesLines:names"] if c]
    assert names == [["0/1_0_0"]]  # the series is named by its network (and coloured, once, static)
    assert sorted(s[0] for s in kf["Scalars:scalars"]) == sorted(float(i // 5) for i in range(30))
    # the second network's tile sits below the first one's (12 px high), both outlined and labelled
    t0, t1 = ([t for t in _columns(rrd, paths.preview_path(0, k, "depth"))["Transform3D:translation"] if t is not None]
              for k in ((0, 0, 0), (1, 0, 0)))
    assert t0 == [[[0.0, 0.0, 0.0]]] and len(t1) == 1 and 12 < t1[0][0][1] <= 16 and t1[0][0][0] == t1[0][0][2] == 0.0
    outline = _columns(rrd, paths.preview_path(0, (1, 0, 0), "rgb") + "/tile")
    assert outline["Boxes2D:half_sizes"] == [[[8.0, 6.0]]] and "Boxes2D:labels" not in outline
    for key, y in (((0, 0, 0), 0.0), ((1, 0, 0), t1[0][0][1])):
        # the label: a flat box on the tile's top edge, in the view's coordinates (not under the
        # translated tile: rerun 0.41 would draw it before the translation, on the first tile)
        label = _columns(rrd, paths.preview_label_path(0, key, "rgb"))
        assert label["Boxes2D:labels"] == [[f"map 0 / {key[0]}_0_0"]]
        assert label["Boxes2D:centers"] == [[[8.0, y]]] and label["Boxes2D:half_sizes"] == [[[8.0, 0.0]]]
        assert not paths.preview_label_path(0, key, "rgb").startswith(paths.preview_path(0, key, "rgb"))


def test_image_and_pinhole_resolution_agree(tmp_path):
    rrd = tmp_path / "recording.rrd"
    with Viewer(ViewerConfig(mode="save"), recording_path=rrd) as v:
        _two_workers(v)  # full-size intrinsics, half-size images, poses every frame
    cam = _columns(rrd, paths.CAMERA)
    # frame 0's pose came before its images: the full-size pinhole, replaced at the same frame by the
    # images' size when they come, and never logged again (the viewer node gives the images' size
    # from the start)
    pinholes = [(f, r, k) for f, r, k in zip(cam["frame"], cam["Pinhole:resolution"], cam["Pinhole:image_from_camera"])
                if r is not None]
    assert sorted(r[0] for _, r, _ in pinholes) == [[32.0, 24.0], [64.0, 48.0]]
    assert {f for f, _, _ in pinholes} == {0}
    K = np.array([k for _, r, k in pinholes if r == [[32.0, 24.0]]][0][0]).reshape(3, 3).T
    half = INTR.scaled(0.5)
    np.testing.assert_allclose(K, half.K, rtol=1e-6)
    assert set(_image_sizes(rrd, paths.CAMERA_RGB)) == {(32, 24)}
    assert set(_image_sizes(rrd, paths.CAMERA_DEPTH)) == {(32, 24)}
    # one transform per frame (the images' frames log none of their own)
    frames = [f for f, t in zip(cam["frame"], cam["Transform3D:translation"]) if t is not None]
    assert Counter(frames) == Counter(range(30))
    odd = tmp_path / "odd.rrd"  # an image resized unevenly: the pinhole still has its size
    with Viewer(ViewerConfig(mode="save"), recording_path=odd) as v:
        v.log_frame(0, INTR, None, rgb=np.zeros((24, 40, 3), np.uint8))
    cam = _columns(odd, paths.CAMERA, "Pinhole:resolution")
    assert cam["Pinhole:resolution"] == [[[40.0, 24.0]]]
    K = np.array(cam["Pinhole:image_from_camera"][0][0]).reshape(3, 3).T
    np.testing.assert_allclose(K[[0, 1], [0, 1]], [INTR.fx * 40 / 64, INTR.fy * 24 / 48])


def _blueprint_values(rrd: Path, column: str) -> list:
    """Every value of ``column`` (e.g. ``EyeControls3D:position``) in the recording's one layout."""
    reader = rr.chunk.RrdReader(str(rrd))
    (blueprint,) = reader.blueprints()
    return [row[column] for chunk in _chunks(rrd, blueprint) for row in chunk.to_record_batch().to_pylist()
            if row.get(column) is not None]


def test_layout_waits_for_the_first_frame_with_pose_and_depth(tmp_path):
    """The one layout's 3D eye frames what the first camera with depth sees, its up estimated from
    that depth: a floor seen by a camera pitched 25 degrees, in the camera's own frame (ORB-SLAM3)."""
    from semslam.viz.framing import estimate_up, initial_eye

    intr = Intrinsics(fx=40.0, fy=40.0, cx=39.5, cy=29.5, width=80, height=60)
    p = np.radians(25.0)
    up_cam = np.array([0.0, -np.cos(p), -np.sin(p)])  # the floor's normal in the camera frame
    # the depth of a floor 1.4 m below the camera along each pixel's ray (z = 1)
    v, u = np.mgrid[0:60, 0:80].astype(float)
    rays = np.stack([(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, np.ones_like(u)], -1)
    t = -1.4 / (rays @ up_cam)
    depth = np.where(t > 0, t, 0.0).astype(np.float32)
    rrd = tmp_path / "recording.rrd"
    with Viewer(ViewerConfig(mode="save"), recording_path=rrd) as v:
        v.log_frame(0, intr, None)  # tracking not started: no pose, no layout yet
        v.log_frame(1, intr, np.eye(4))
        v.log_frame(1, intr, None, rgb=np.zeros((60, 80, 3), np.uint8), depth=depth)
        est = v.up_estimate
        for i in range(2, 40):  # later frames change nothing
            v.log_frame(i, intr, make_T(np.eye(3), [0.1 * i, 0, 0]))
            v.log_frame(i, intr, None, depth=np.full((60, 80), 2.0, np.float32))
    assert est is not None and est.found
    np.testing.assert_allclose(est.up, up_cam, atol=0.01)
    assert len(rr.chunk.RrdReader(str(rrd)).blueprints()) == 1
    eye = initial_eye(np.eye(4), est.up, depth, intr)
    assert estimate_up(depth, intr, np.eye(4)).up == pytest.approx(est.up)  # a pure function of the frame
    for column, want in (("EyeControls3D:position", eye.position), ("EyeControls3D:look_target", eye.look_target),
                         ("EyeControls3D:eye_up", est.up)):
        got = _blueprint_values(rrd, column)
        assert len(got) == 2, column  # the world tab and the semantic-mesh tab
        for g in got:
            np.testing.assert_allclose(np.ravel(g), want, atol=1e-5)
    planes = _blueprint_values(rrd, "LineGrid3D:plane")
    assert len(planes) == 2
    np.testing.assert_allclose(np.ravel(planes[0]), [*est.floor[0], est.floor[1]], atol=1e-5)
    assert est.floor[1] == pytest.approx(-1.4, abs=0.02)
    coords = [c for c in _columns(rrd, paths.WORLD)["ViewCoordinates:xyz"] if c is not None]
    assert coords == [[list(rr.ViewCoordinates.RIGHT_HAND_Y_DOWN.as_arrow_array().to_pylist()[0])]]  # nearest axis


def test_layout_without_depth_comes_anyway(tmp_path):
    rrd = tmp_path / "recording.rrd"
    with Viewer(ViewerConfig(mode="save"), recording_path=rrd) as v:
        for i in range(3):
            v.log_frame(i, INTR, make_T(np.eye(3), [0.1 * i, 0, 0]))
    assert len(rr.chunk.RrdReader(str(rrd)).blueprints()) == 1  # sent at close
    assert len(_blueprint_values(rrd, "EyeControls3D:position")) == 2  # from the first pose
    late = tmp_path / "late.rrd"
    with Viewer(ViewerConfig(mode="save"), recording_path=late) as v:
        for i in range(LAYOUT_WAIT_FRAMES + 1):  # no depth ever: the layout goes after the wait
            v.log_frame(i, INTR, None if i < 5 else np.eye(4))
        assert v._layout_sent
    assert len(rr.chunk.RrdReader(str(late)).blueprints()) == 1
    empty = tmp_path / "empty.rrd"
    Viewer(ViewerConfig(mode="save"), recording_path=empty).close()  # nothing logged: the layout alone
    assert len(rr.chunk.RrdReader(str(empty)).blueprints()) == 1
    assert _blueprint_values(empty, "EyeControls3D:position") == []


def test_world_up_axis_from_the_first_camera(tmp_path):
    rrd = tmp_path / "recording.rrd"
    # an OpenCV camera looking along +x with its y (down) along -z: the world is z-up
    R = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    with Viewer(ViewerConfig(mode="save"), recording_path=rrd) as v:
        v.log_frame(0, INTR, make_T(R, [0, 0, 1.5]))
        v.log_frame(1, INTR, make_T(np.eye(3), [0, 0, 1.5]))  # later cameras change nothing
    coords = [c for c in _columns(rrd, paths.WORLD)["ViewCoordinates:xyz"] if c is not None]
    assert coords == [[list(rr.ViewCoordinates.RIGHT_HAND_Z_UP.as_arrow_array().to_pylist()[0])]], coords


def _sphere_sdf(centre, radius):
    def sdf(points):
        return np.linalg.norm(np.asarray(points) - centre, axis=-1) - radius
    return sdf


def _inside_box(points_map: np.ndarray, centre, half, quat_xyzw) -> np.ndarray:
    x, y, z, w = quat_xyzw
    R = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                  [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                  [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    local = (points_map - centre) @ R  # box frame
    return np.all(np.abs(local) <= np.asarray(half) + 1e-4, axis=1)


def test_subspace_boxes_enclose_their_networks_meshes(tmp_path):
    """Each box is where its network is: a mesh extracted over the network's (grown) bounds, moved
    to the map frame as the mapper worker sends it, lies inside its own box and not in the other."""
    from semslam.mapping.meshing import extract_mesh

    T = make_T(ROT, [0.5, -1.0, 0.2])
    cubes = {(0, (0, 0, 0)): Cube((0, 0, 0), [0.1, -0.1, 0.0], 2.0, 0.25, T),
             (0, (1, 0, 0)): Cube((1, 0, 0), [2.1, -0.1, 0.0], 2.0, 0.25, T)}
    meshes = {}
    for wk, cube in cubes.items():
        lo, hi = cube.bounds(grown=True)
        # a surface filling the network's bounds up to the margin (a sphere clipped by the box)
        mesh = extract_mesh(_sphere_sdf(cube.center, 1.3), lo, hi, 0.1)
        assert len(mesh.vertices)
        meshes[wk] = transform_points(cube.T_map_grid, np.asarray(mesh.vertices))  # what MeshMsg carries
    rrd = tmp_path / "recording.rrd"
    with Viewer(ViewerConfig(mode="save"), recording_path=rrd) as v:
        v.log_subspaces(cubes, active_map=0, frame_index=0)
    got = _columns(rrd, paths.SUBSPACES)
    centers, halves = np.array(got["Boxes3D:centers"][0]), np.array(got["Boxes3D:half_sizes"][0])
    quats = np.array(got["Boxes3D:quaternions"][0])
    assert got["Boxes3D:labels"][0] == ["map 0 / 0_0_0 (active)", "map 0 / 1_0_0 (active)"]
    assert got["Boxes3D:fill_mode"][0] == [1]  # outlines (MajorWireframe), never filled
    for i, wk in enumerate(sorted(cubes)):
        verts = meshes[wk]
        assert _inside_box(verts, centers[i], halves[i], quats[i]).all(), wk
        # the sub-mesh reaches the box (the box is no bigger than the network's bounds)
        lo, hi = cubes[wk].bounds(grown=True)
        grid = cubes[wk].map_to_grid(verts)
        assert np.all(grid.max(0) - grid.min(0) > 0.9 * (hi - lo) - 0.2)
        other = 1 - i
        assert not _inside_box(verts, centers[other], halves[other], quats[other]).all()


def test_subspace_boxes_highlight_the_active_map():
    cubes = {(0, (0, 0, 0)): Cube((0, 0, 0), [0.0, 0.0, 0.0], 5.0, 0.5),
             (1, (0, 0, 0)): Cube((0, 0, 0), [0.0, 0.0, 0.0], 5.0, 0.5, make_T(ROT, [3.0, 0.0, 0.0]))}
    b = subspace_boxes(cubes, active_map=1)
    assert b["labels"] == ["map 0 / 0_0_0", "map 1 / 0_0_0 (active)"]
    assert b["radii"][1] > b["radii"][0]
    assert list(b["colors"][0]) == [128, 128, 128] and list(b["colors"][1]) != [128, 128, 128]
    np.testing.assert_allclose(b["centers"][1], [3.0, 0.0, 0.0])
    assert b["half_sizes"][0] == [3.0, 3.0, 3.0]  # 5 m cube + 0.5 m margin on each side


def test_semantic_mesh_is_its_own_entity(tmp_path):
    rrd = tmp_path / "recording.rrd"
    v3 = np.random.default_rng(0).random((4, 3))
    rgb, sem = np.full((4, 3), 200, np.uint8), np.tile(np.array([[10, 20, 30]], np.uint8), (4, 1))
    with Viewer(ViewerConfig(mode="save"), recording_path=rrd) as v:
        v.log_mesh(0, (0, 0, 0), v3, np.array([[0, 1, 2], [1, 2, 3]]), vertex_colors=rgb, semantic_colors=sem,
                   frame_index=3)
    a = _columns(rrd, paths.mesh_path(0, (0, 0, 0)))
    b = _columns(rrd, paths.mesh_path(0, (0, 0, 0), semantic=True))
    assert a["Mesh3D:vertex_positions"] == b["Mesh3D:vertex_positions"] and a["frame"] == b["frame"] == [3]
    assert a["Mesh3D:vertex_colors"] != b["Mesh3D:vertex_colors"]


def test_batched_logging_writes_the_same_rows_as_row_by_row(tmp_path):
    batched, single = tmp_path / "batched.rrd", tmp_path / "single.rrd"
    with Viewer(ViewerConfig(mode="save"), recording_path=batched) as v:
        _two_workers(v)
    v = Viewer(ViewerConfig(mode="save"), recording_path=single, batching=False)
    _two_workers(v)
    v.close(compact=False)
    entities = {str(c.entity_path).lstrip("/") for c in _chunks(single)} - {"__properties"}  # its start time
    assert entities == {str(c.entity_path).lstrip("/") for c in _chunks(batched)} - {"__properties"}
    for entity in entities:
        assert _rows(batched, entity) == _rows(single, entity), entity
    n_single, n_batched = len(_chunks(single)), len(_chunks(batched))
    assert n_single > 150 and n_batched <= 40, (n_single, n_batched)


def test_compaction_keeps_the_rows_in_fewer_chunks(tmp_path):
    from semslam.viz.recording import compact_recording

    rrd = tmp_path / "single.rrd"
    v = Viewer(ViewerConfig(mode="save"), recording_path=rrd, batching=False)
    _two_workers(v)
    v.close(compact=False)
    before = {e: _rows(rrd, e) for e in {str(c.entity_path).lstrip("/") for c in _chunks(rrd)}}
    n_before = len(_chunks(rrd))
    assert compact_recording(rrd)
    assert [p.name for p in tmp_path.iterdir()] == ["single.rrd"]  # no temporary file left
    assert len(_chunks(rrd)) < n_before / 4
    assert len(rr.chunk.RrdReader(str(rrd)).blueprints()) == 1
    for entity, rows in before.items():
        assert _rows(rrd, entity) == rows, entity


def test_compaction_failure_leaves_the_recording(tmp_path):
    from semslam.viz.recording import compact_recording

    bad = tmp_path / "recording.rrd"
    bad.write_bytes(b"not a recording")
    with pytest.warns(RuntimeWarning, match="could not compact") as caught:
        assert not compact_recording(bad)
    message = str(caught[0].message)
    assert "\n" not in message and "\x1b" not in message, message  # one line for run.log
    assert bad.read_bytes() == b"not a recording" and [p.name for p in tmp_path.iterdir()] == ["recording.rrd"]
