"""7-Scenes loader: tiny fixtures in the 7-Scenes on-disk format, and the real redkitchen frames."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from semslam.data import open_dataset
from semslam.data.io import write_rgb
from semslam.errors import DatasetError
from semslam.geometry import Intrinsics, invert_T, make_T, quat_to_rot, transform_points
from semslam.geometry.camera import backproject_depth, project_points

FORMAT = "7scenes"
W, H = 32, 24
FIRST = 5  # frame numbers need not start at 0


def _pose(i: int) -> np.ndarray:
    return make_T(quat_to_rot([0.05 * i, -0.1, 0.2, 1.0]), [0.1 * i, 0.3, 1.0 - 0.2 * i])


def _mat_text(M: np.ndarray) -> str:
    return "\n".join(" ".join(f"{x:.9e}" for x in row) for row in M) + "\n"


def write_7scenes(folder: Path, n: int = 5, ext: str = "png", K: np.ndarray | None = None) -> Path:
    folder.mkdir(parents=True)
    for k in range(n):
        num = FIRST + k
        stem = folder / f"frame-{num:06d}"
        rgb = np.zeros((H, W, 3), np.uint8)
        rgb[..., 2] = 30 * k
        rgb[H // 2 :, :, 0] = 255
        write_rgb(Path(f"{stem}.color.{ext}"), rgb, jpeg_quality=100)
        raw = np.full((H, W), 800 + 100 * k, np.uint16)  # millimetres
        raw[0, 0] = 65535  # invalid
        raw[1, 1] = 0  # invalid
        cv2.imwrite(f"{stem}.depth.png", raw)
        Path(f"{stem}.pose.txt").write_text(_mat_text(_pose(k)))
    if K is not None:
        (folder / "camera-intrinsics.txt").write_text(_mat_text(K))
    return folder


SCENE = (write_7scenes, "chess")


def test_values_units_poses_and_order(opens_as):
    seq = opens_as(5, Intrinsics(fx=585.0, fy=585.0, cx=320.0, cy=240.0, width=W, height=H))
    assert seq.frame_numbers == [5, 6, 7, 8, 9]
    for k, f in enumerate(seq):
        assert f.timestamp == pytest.approx((FIRST + k) / 30.0)
        assert f.depth[5, 5] == pytest.approx(0.8 + 0.1 * k)  # mm -> m
        assert f.depth[0, 0] == 0.0 and f.depth[1, 1] == 0.0  # 65535 and 0 invalid
        assert f.rgb[0, 0, 2] == 30 * k and f.rgb[H - 1, 0, 0] == 255 and f.rgb[0, 0, 0] == 0
        np.testing.assert_allclose(f.T_world_cam, _pose(k), atol=1e-8)
    np.testing.assert_allclose(seq.reference_poses()[4], _pose(4), atol=1e-8)


def test_jpg_and_intrinsics_file(tmp_path):
    K = np.array([[30.0, 0, 15.5], [0, 31.0, 11.5], [0, 0, 1]])
    seq = open_dataset(write_7scenes(tmp_path / "s", n=3, ext="jpg", K=K), format="7scenes")
    assert (seq.intrinsics.fx, seq.intrinsics.fy, seq.intrinsics.cx, seq.intrinsics.cy) == (30.0, 31.0, 15.5, 11.5)
    assert len(seq) == 3 and abs(int(seq[2].rgb[0, 0, 2]) - 60) <= 2
    seq = open_dataset(tmp_path / "s", format="7scenes", intrinsics={"cx": 16.0})
    assert seq.intrinsics.cx == 16.0 and seq.intrinsics.fx == 30.0


def test_stride_max_frames_sparsity(open_scene):
    seq = open_scene(stride=2, max_frames=2)
    assert len(seq) == 2 and seq[1].timestamp == pytest.approx(7 / 30.0)
    np.testing.assert_allclose(seq.reference_poses(), np.stack([_pose(0), _pose(2)]), atol=1e-8)
    s1 = open_scene(depth_sparsity=0.6, seed=1)[0].depth
    s2 = open_scene(depth_sparsity=0.6, seed=1)[0].depth
    np.testing.assert_array_equal(s1, s2)
    assert 0.5 < np.mean(s1[2:, 2:] == 0) < 0.7


def test_color_registration_resamples_onto_depth_grid(tmp_path):
    """A colour camera with a shorter focal length and shifted centre sees the ray x/z at
    u_c = fx_c x/z + cx_c; after registration the depth pixel u_d must carry that ray's colour."""
    w, h = 64, 48
    fx_d, cx_d, fx_c, cx_c, cy_c = 60.0, 31.5, 45.0, 27.5, 23.0
    folder = tmp_path / "reg"
    folder.mkdir()
    u_c = np.arange(w, dtype=np.float64)
    ray_x = (u_c - cx_c) / fx_c  # x/z seen by each colour column
    rgb = np.zeros((h, w, 3), np.uint8)
    rgb[..., 0] = np.clip(np.round(128 + 150 * ray_x), 0, 255).astype(np.uint8)[None, :]
    write_rgb(folder / "frame-000000.color.png", rgb)
    cv2.imwrite(str(folder / "frame-000000.depth.png"), np.full((h, w), 1000, np.uint16))
    (folder / "frame-000000.pose.txt").write_text(_mat_text(np.eye(4)))
    K = np.array([[fx_d, 0, cx_d], [0, fx_d, 23.5], [0, 0, 1]])
    (folder / "camera-intrinsics.txt").write_text(_mat_text(K))
    as_given = open_dataset(folder, format="7scenes")[0].rgb
    np.testing.assert_array_equal(as_given, rgb)
    reg = open_dataset(folder, format="7scenes", color_intrinsics={"fx": fx_c, "cx": cx_c, "cy": cy_c})[0].rgb
    u_d = np.arange(w, dtype=np.float64)
    expect = 128 + 150 * (u_d - cx_d) / fx_d
    inside = (expect > 2) & (expect < 253) & (fx_c * (u_d - cx_d) / fx_d + cx_c < w - 1)
    np.testing.assert_allclose(reg[h // 2, inside, 0], expect[inside], atol=1.0)
    with pytest.raises(DatasetError, match="color_intrinsics needs fx"):
        open_dataset(folder, format="7scenes", color_intrinsics={"cx": 300.0})


def _not_rigid(s):
    M = _pose(2)
    M[0, 1] += 0.2
    (s / "frame-000007.pose.txt").write_text(_mat_text(M))


@pytest.mark.parametrize(
    "corrupt, match",
    [
        (lambda s: [p.unlink() for p in s.glob("*.color.png")], "has no frame-NNNNNN.color.png/jpg files"),
        (lambda s: (s / "frame-000006.depth.png").unlink(), r"colour '.*frame-000006\.color\.png' has no depth image"),
        (lambda s: (s / "frame-000008.pose.txt").unlink(), r"colour '.*frame-000008\.color\.png' has no pose file"),
        (
            lambda s: cv2.imwrite(str(s / "frame-000042.depth.png"), np.zeros((H, W), np.uint16)),
            "5 colour images but 6 depth",
        ),
        (
            lambda s: (s / "frame-000007.pose.txt").write_text("1 0 0 0\n0 1 0 0\n0 0 1 0\n"),
            r"frame-000007\.pose\.txt' has 3 rows",
        ),
        (
            lambda s: (s / "frame-000007.pose.txt").write_text("1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 nope\n"),
            r"pose\.txt:4: 'nope' is not a number",
        ),
        (_not_rigid, r"pose '.*frame-000007\.pose\.txt' is not a rigid"),
        (lambda s: (s / "camera-intrinsics.txt").write_text("1 2\n"), r"camera-intrinsics\.txt' has 1 rows"),
        (
            lambda s: write_rgb(s / "frame-000005.color.jpg", np.zeros((H, W, 3), np.uint8)),
            r"^two files for frame 5: '.*frame-000005\.color\.jpg' and '.*frame-000005\.color\.png'$",
        ),
    ],
)
def test_bad_input(rejects_corrupt, corrupt, match):
    rejects_corrupt(corrupt, match)


def test_bad_images(scene, open_scene):
    seq = open_scene()
    (scene / "frame-000006.color.png").write_bytes(b"garbage")
    with pytest.raises(DatasetError, match=r"cannot read image '.*frame-000006\.color\.png'"):
        seq[1]
    cv2.imwrite(str(scene / "frame-000007.depth.png"), np.zeros((H, W + 8), np.uint16))
    with pytest.raises(
        DatasetError, match=r"colour '.*000007\.color\.png' is 32x24 but depth '.*000007\.depth\.png' is 40x24"
    ):
        seq[2]
    (scene / "frame-000008.depth.png").unlink()
    with pytest.raises(DatasetError, match=r"cannot read image '.*frame-000008\.depth\.png' \(missing\)"):
        seq[3]


def test_unknown_option(open_scene):
    with pytest.raises(DatasetError, match=r"format '7scenes': unknown config key 'dataset\.options\.colour_fx'.*"
                                            r"known keys here: color_intrinsics, depth_sparsity, intrinsics"):
        open_scene(colour_fx=530)


# --- the real frames ------------------------------------------------------------------------
def test_real_redkitchen_loads(redkitchen_dir):
    seq = open_dataset(redkitchen_dir, format="7scenes")
    assert len(seq) == 300 and seq.has_poses
    assert (seq.intrinsics.fx, seq.intrinsics.cx, seq.intrinsics.width, seq.intrinsics.height) == (
        585.0,
        320.0,
        640,
        480,
    )
    f = seq[0]
    valid = f.depth > 0
    assert f.rgb.shape == (480, 640, 3)
    assert 0.05 < 1 - valid.mean() < 0.2  # PROVENANCE: 10.8 % invalid
    assert 0.7 < f.depth[valid].min() and f.depth.max() < 3.6  # 0.80 - 3.49 m
    poses = seq.reference_poses()
    steps = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    assert steps.sum() == pytest.approx(2.11, abs=0.02)  # PROVENANCE: 2.11 m long
    assert seq[299].timestamp == pytest.approx(299 / 30.0)


def depth_reprojection_errors(seq, i: int, j: int, T_world_i: np.ndarray, T_world_j: np.ndarray) -> np.ndarray:
    """|z| differences (m) between frame i's valid depth moved into frame j and frame j's depth,
    at pixels where j's depth is valid and not more than 10 cm in front (occlusion)."""
    intr = seq.intrinsics
    di, dj = seq[i].depth, seq[j].depth
    P = backproject_depth(di, intr)[di > 0]
    Pj = transform_points(invert_T(T_world_j) @ T_world_i, P)
    uv, z = project_points(Pj, intr)
    u, v = np.round(uv[:, 0]), np.round(uv[:, 1])
    ok = (z > 0.1) & (u >= 0) & (u < intr.width) & (v >= 0) & (v < intr.height)
    d = dj[v[ok].astype(int), u[ok].astype(int)]
    z = z[ok]
    seen = (d > 0) & (z - d < 0.10)
    return np.abs(z[seen] - d[seen])


def test_real_redkitchen_multiview_consistency(redkitchen_dir):
    seq = open_dataset(redkitchen_dir, format="7scenes")
    poses = seq.reference_poses()
    errs = np.concatenate(
        [depth_reprojection_errors(seq, i, i + 7, poses[i], poses[i + 7]) for i in (0, 100, 200, 290)]
    )
    assert errs.size > 500_000
    assert np.median(errs) < 0.03  # measured 6.4 mm over 12 pairs (see the loaders report)
    assert np.mean(errs < 0.05) > 0.5  # measured 98.8 %
    # the same pairs with frame i's pose for both are clearly worse: the check can fail
    wrong = np.concatenate([depth_reprojection_errors(seq, i, i + 7, poses[i], poses[i]) for i in (0, 100)])
    assert np.median(wrong) > 2 * np.median(errs)


def _edge_distance(seq, indices) -> float:
    """Median distance (px) from depth discontinuities to the nearest colour (Canny) edge."""
    out = []
    for i in indices:
        f = seq[i]
        d = f.depth
        e = np.zeros(d.shape, bool)
        for ax in (0, 1):
            b = np.roll(d, -1, axis=ax)
            jump = (d > 0) & (b > 0) & (np.abs(d - b) > 0.1)
            e |= jump & (d < b)
            e |= np.roll(jump & (b < d), 1, axis=ax)
        e[:16], e[-16:], e[:, :16], e[:, -16:] = False, False, False, False
        grey = cv2.GaussianBlur(cv2.cvtColor(f.rgb, cv2.COLOR_RGB2GRAY), (5, 5), 1.0)
        dist = cv2.distanceTransform((cv2.Canny(grey, 30, 90) == 0).astype(np.uint8), cv2.DIST_L2, 5)
        out.append(dist[e])
    return float(np.median(np.concatenate(out)))


def test_real_redkitchen_color_registration_aligns_edges(redkitchen_dir):
    frames = (0, 60, 120, 180, 240)
    given = _edge_distance(open_dataset(redkitchen_dir, format="7scenes"), frames)
    reg = _edge_distance(
        open_dataset(redkitchen_dir, format="7scenes", color_intrinsics={"fx": 530.0, "cx": 312.5, "cy": 239.0}), frames
    )
    # measured over 30 frames: 5.0 px as given, 1.6 px registered with the fitted colour camera
    assert reg < 0.6 * given
    assert reg < 2.5
