"""A person's view: a short recording opened in rerun's web viewer in headless Chromium, looked at."""

from __future__ import annotations

import io

import numpy as np
import pytest
import trimesh

from semslam.geometry import Intrinsics, make_T
from semslam.keyframes.cube import Cube
from semslam.semantics.palette import Palette
from semslam.viz.browser import PANELS, check_screenshot, find_browser, open_recording
from semslam.viz.config import ViewerConfig
from semslam.viz.viewer import Viewer

INTR = Intrinsics(fx=160.0, fy=160.0, cx=159.5, cy=119.5, width=320, height=240)


def _png(image: np.ndarray) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(image).save(buf, format="PNG")
    return buf.getvalue()


def test_check_screenshot_tells_filled_from_empty_panels():
    h, w = 900, 1600
    shot = np.full((h, w, 3), (13, 16, 17), np.uint8)  # rerun's dark background everywhere
    x0, y0, x1, y1 = PANELS["camera rgb"]
    rng = np.random.default_rng(0)
    ys, xs = slice(int(y0 * h), int(y1 * h)), slice(int(x0 * w), int(x1 * w))
    shot[ys, xs] = rng.integers(0, 255, shot[ys, xs].shape, dtype=np.uint8)
    bg = np.array([13, 16, 17], float)

    def blend(alpha, colour):  # anti-aliased strokes: every mix of one colour with the background
        return (bg + alpha[..., None] * (np.asarray(colour, float) - bg)).astype(np.uint8)

    x0, y0, x1, y1 = PANELS["camera depth"]  # "No data available": a line of light anti-aliased text
    ys, xs = slice(int((y0 + y1) / 2 * h), int((y0 + y1) / 2 * h) + 12), slice(int(x0 * w) + 20, int(x0 * w) + 150)
    shot[ys, xs] = blend(rng.random(shot[ys, xs].shape[:2]), (200, 200, 200))
    x0, y0, x1, y1 = PANELS["network rgb"]  # a bare 3D grid: lines of one colour, fading
    for y in range(int(y0 * h), int(y1 * h), 12):
        shot[y, int(x0 * w):int(x1 * w)] = blend(rng.random(int(x1 * w) - int(x0 * w)), (90, 90, 90))
    x0, y0, x1, y1 = PANELS["world"]  # a textured room seen from afar: 10 % of the view, many colours
    cy, cx = int((y0 + y1) / 2 * h), int((x0 + x1) / 2 * w)
    room = shot[cy - 120:cy + 120, cx - 140:cx + 140]
    room[:] = rng.integers(0, 255, room.shape, dtype=np.uint8)
    x0, y0, x1, y1 = PANELS["network semantic"]  # a label image: a few flat class colours, no blending
    ys, xs = slice(int(y0 * h), int(y1 * h)), slice(int(x0 * w), int(x1 * w))
    shot[ys, xs] = (40, 200, 40)
    shot[ys, xs][: (ys.stop - ys.start) // 3] = (20, 20, 220)
    shot[ys, xs][:, :20] = (230, 30, 60)
    x0, y0, x1, y1 = PANELS["network depth"]  # one flat block (a placeholder) is not an image
    shot[int(y0 * h) + 10:int(y1 * h) - 10, int(x0 * w) + 10:int(x1 * w) - 10] = (0, 0, 0)
    looks = check_screenshot(_png(shot))
    assert looks["camera rgb"].filled and looks["world"].filled, looks
    assert looks["network semantic"].filled and looks["network semantic"].colours == 3
    assert not looks["network depth"].filled and looks["network depth"].busy >= 0.15  # busy, but in one colour
    assert 0.05 < looks["world"].busy < 0.15
    for empty in ("camera depth", "network rgb", "camera semantic"):
        assert not looks[empty].filled, (empty, looks[empty])
    assert looks["network rgb"].busy > 0.05  # the grid covers as much of its panel as the room, in few colours


def _short_recording(path) -> None:
    rng = np.random.default_rng(0)
    pal = Palette.create(6, ["unknown", "floor", "wall", "table", "chair", "lamp"])
    # a textured room: a box seen from inside, vertex colours by height
    room = trimesh.creation.box(extents=[4.0, 3.0, 2.5])
    room.apply_translation([0.0, 0.0, 1.25])
    room = room.subdivide().subdivide().subdivide()
    v = np.asarray(room.vertices)
    colours = np.clip(np.stack([80 + 40 * v[:, 2], 120 + 20 * v[:, 0], 90 + 25 * v[:, 1]], 1), 0, 255).astype(np.uint8)
    cube = Cube((0, 0, 0), [0.0, 0.0, 1.25], 5.0, 0.5)
    with Viewer(ViewerConfig(mode="save"), recording_path=path) as viewer:
        viewer.log_classes(pal.colours, pal.names)
        viewer.log_subspaces({(0, (0, 0, 0)): cube}, active_map=0, frame_index=0)
        positions = []
        # cameras looking along +x, y (image down) along -z: a z-up world
        R = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
        for i in range(40):
            T = make_T(R, [-1.0 + 0.03 * i, 0.2 * np.sin(i / 6), 1.4])
            positions.append(T[:3, 3])
            viewer.log_frame(i, INTR, T, timestamp=i / 30)
            if i % 5 == 0:
                viewer.log_frame(i, INTR, None, rgb=rng.integers(0, 255, (120, 160, 3), dtype=np.uint8),
                                 depth=rng.uniform(0.5, 3.0, (120, 160)).astype(np.float32),
                                 semantic=rng.integers(0, 6, (120, 160)).astype(np.int32))
                viewer.log_keyframes({k: make_T(R, positions[k]) for k in range(0, i + 1, 5)}, frame_index=i)
                viewer.log_trajectory({0: np.array(positions)}, frame_index=i)
            for w, key in enumerate(((0, 0, 0), (1, 0, 0))):
                viewer.log_stats(0, key, 10 * i + w, {"loss": 1.0 / (i + 1) + 0.01 * w, "keyframes": i // 5},
                                 frame_index=i)
                if i % 10 == 9:
                    viewer.log_preview(0, key, 10 * i, rgb=rng.integers(0, 255, (30, 40, 3), dtype=np.uint8),
                                       depth=rng.uniform(0.5, 3.0, (30, 40)), frame_index=i,
                                       semantic=pal.colours[rng.integers(0, 6, (30, 40))])
        viewer.log_mesh(0, (0, 0, 0), room.vertices, room.faces, vertex_colors=colours,
                        semantic_colors=pal.colours[np.arange(len(v)) % 6], frame_index=39)
        viewer.log_text("mapping finished", frame_index=39)


@pytest.mark.slow
@pytest.mark.skipif(find_browser() is None,
                    reason="chromium and chromedriver are not installed (tools/install.sh --test installs them)")
def test_recording_opens_in_the_web_viewer_with_every_panel_filled(tmp_path):
    rrd = tmp_path / "recording.rrd"
    _short_recording(rrd)
    shot = tmp_path / "screenshot.png"
    # the bar is 60 s for the Quick-start recording on a quiet 2-core machine; a test on a
    # CPU shared with other work allows twice that (a screenshot waits while the page decodes)
    res = open_recording(rrd, shot, timeout_s=120.0)
    empty = [name for name, p in res.panels.items() if not p.filled]
    assert res.ok, f"not every panel filled within 120 s: empty {empty}, screenshots {res.shots} ({shot})"
    assert res.seconds < 120.0
