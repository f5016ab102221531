"""TUM RGB-D loader on tiny sequences written in TUM's on-disk format."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from semslam.data import open_dataset
from semslam.data.io import write_depth, write_rgb
from semslam.data.tum import TUM_CAMERAS, associate, interpolate_poses, read_tum_trajectory
from semslam.errors import DatasetError
from semslam.geometry import Intrinsics, is_rigid, make_T, quat_to_rot, rot_to_quat

FORMAT = "tum"
W, H = 32, 24
N = 6


def _pose(k: float) -> np.ndarray:
    """A smooth test trajectory: rotation about a tilted axis plus a translation."""
    axis = np.array([0.3, 1.0, 0.2]) / np.linalg.norm([0.3, 1.0, 0.2])
    ang = 0.1 * k
    q = np.concatenate([axis * np.sin(ang / 2), [np.cos(ang / 2)]])
    return make_T(quat_to_rot(q), [0.5 + 0.1 * k, -0.2 * k, 1.0 + 0.05 * k])


def _depth(i: int) -> np.ndarray:
    d = np.full((H, W), 1.0 + 0.1 * i, np.float32)
    d[:4, :4] = 0.0
    d[10, 10] = 2.5002  # a value representable in 1/5000 m steps
    return d


def _rgb(i: int) -> np.ndarray:
    img = np.zeros((H, W, 3), np.uint8)
    img[..., 0] = 10 * i
    img[..., 1] = np.arange(W, dtype=np.uint8)[None, :] * 5
    img[..., 2] = 200
    return img


def write_tum(folder: Path, n: int = N, gt: bool = True, rgb_ext: str = "png") -> Path:
    """A TUM sequence: colour at t0 + i/30, depth 5 ms later, ground truth at 100 Hz."""
    (folder / "rgb").mkdir(parents=True)
    (folder / "depth").mkdir()
    t0 = 1305031102.175304
    rgb_lines, depth_lines = ["# color images", "# file: 'x.bag'", "# timestamp filename"], ["# depth maps"]
    for i in range(n):
        tr, td = t0 + i / 30.0, t0 + i / 30.0 + 0.005
        write_rgb(folder / "rgb" / f"{tr:.6f}.{rgb_ext}", _rgb(i))
        write_depth(folder / "depth" / f"{td:.6f}.png", _depth(i), 5000.0)
        rgb_lines.append(f"{tr:.6f} rgb/{tr:.6f}.{rgb_ext}")
        depth_lines.append(f"{td:.6f} depth/{td:.6f}.png")
    (folder / "rgb.txt").write_text("\n".join(rgb_lines) + "\n")
    (folder / "depth.txt").write_text("\n".join(depth_lines) + "\n")
    if gt:
        lines = ["# ground truth trajectory", "# timestamp tx ty tz qx qy qz qw"]
        # 100 Hz samples starting 3 ms before the first frame; pose k is _pose(time * 30)
        t = t0 - 0.003
        while t < t0 + n / 30.0 + 0.02:
            T = _pose((t - t0) * 30.0)
            lines.append(" ".join(f"{x:.9f}" for x in [t, *T[:3, 3], *rot_to_quat(T[:3, :3])]))
            t += 0.01
        (folder / "groundtruth.txt").write_text("\n".join(lines) + "\n")
    return folder


SCENE = (write_tum, "rgbd_dataset_freiburg1_desk")  # the folder name says fr1


def test_values_units_and_poses(open_scene):
    seq = open_scene()
    assert len(seq) == N and seq.has_poses
    intr = seq.intrinsics
    # the 640x480 calibration scaled to the 32x24 fixture
    fx, fy, cx, cy, _ = TUM_CAMERAS["fr1"]
    assert (intr.width, intr.height) == (W, H)
    np.testing.assert_allclose(
        [intr.fx, intr.fy, intr.cx, intr.cy], [fx / 20, fy / 20, (cx + 0.5) / 20 - 0.5, (cy + 0.5) / 20 - 0.5]
    )
    assert intr.distortion == TUM_CAMERAS["fr1"][4]
    for i, f in enumerate(seq):
        assert f.index == i
        assert f.rgb.shape == (H, W, 3) and f.rgb.dtype == np.uint8
        assert f.rgb[0, 0, 0] == 10 * i and f.rgb[0, 3, 1] == 15
        assert f.depth.dtype == np.float32
        assert f.depth[20, 20] == pytest.approx(1.0 + 0.1 * i, abs=1e-4)  # raw / 5000
        assert f.depth[10, 10] == pytest.approx(2.5002, abs=1e-4)
        assert np.all(f.depth[:4, :4] == 0)
        # pose interpolated at the colour timestamp: close to the analytic trajectory
        np.testing.assert_allclose(f.T_world_cam, _pose(i), atol=2e-3)
        assert is_rigid(f.T_world_cam, 1e-9)
    ref = seq.reference_poses()
    assert ref.shape == (N, 4, 4) and ref.dtype == np.float64
    np.testing.assert_array_equal(ref[2], seq[2].T_world_cam)
    assert seq[1].timestamp - seq[0].timestamp == pytest.approx(1 / 30.0, abs=1e-5)


def test_stride_max_frames_and_sparsity(open_scene):
    seq = open_scene(stride=2, max_frames=2)
    assert len(seq) == 2
    assert seq[1].depth[20, 20] == pytest.approx(1.2, abs=1e-4)  # raw frame 2
    np.testing.assert_allclose(seq.reference_poses()[1], _pose(2), atol=2e-3)
    full = open_scene()[3].depth
    a = open_scene(depth_sparsity=0.4, seed=7)[3].depth
    b = open_scene(depth_sparsity=0.4, seed=7)[3].depth
    c = open_scene(depth_sparsity=0.4, seed=8)[3].depth
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    valid = full > 0
    dropped = np.mean(a[valid] == 0)
    assert 0.3 < dropped < 0.5
    np.testing.assert_array_equal(a[a > 0], full[a > 0])


def test_without_groundtruth_has_no_poses(tmp_path):
    seq = open_dataset(write_tum(tmp_path / "fr3_x", gt=False), format="tum")
    assert not seq.has_poses and seq.reference_poses() is None and seq[0].T_world_cam is None
    assert seq.intrinsics.fx == pytest.approx(TUM_CAMERAS["fr3"][0] / 20)


def test_frames_without_a_pose_are_dropped(scene, open_scene):
    gt = scene / "groundtruth.txt"
    lines = gt.read_text().splitlines()
    # delete the ground truth around frame 2 (t0 + 2/30 = t0 + 0.0667 s): samples 5..9 -> nearest 30 ms away
    keep = [ln for k, ln in enumerate(lines) if not (2 + 5 <= k <= 2 + 9)]
    gt.write_text("\n".join(keep) + "\n")
    seq = open_scene()
    assert len(seq) == N - 1
    assert [round(f.depth[20, 20], 3) for f in seq] == [1.0, 1.1, 1.3, 1.4, 1.5]


def test_association_bound(open_scene):
    # colour frames 5 ms from their depth: dropped when the bound is tighter than that
    with pytest.raises(DatasetError, match="no rgb.txt entry has a depth.txt entry within 0.001"):
        open_scene(max_dt=0.001)


def test_associate_is_one_to_one():
    pairs = associate(np.array([0.0, 0.01, 0.1]), np.array([0.004, 0.2]), 0.02)
    np.testing.assert_array_equal(pairs, [[0, 0]])  # 0.01 is farther from 0.004 than 0.0 is; 0.1 has none


def test_interpolation_halfway():
    T0, T1 = _pose(0), _pose(1)
    rows = np.stack([np.concatenate([T[:3, 3], rot_to_quat(T[:3, :3])]) for T in (T0, T1)])
    (T,) = interpolate_poses(np.array([0.0, 0.01]), rows, np.array([0.005]), 0.02)
    np.testing.assert_allclose(T[:3, 3], (T0[:3, 3] + T1[:3, 3]) / 2)
    np.testing.assert_allclose(T, _pose(0.5), atol=1e-3)
    assert interpolate_poses(np.array([0.0]), rows[:1], np.array([0.5]), 0.02) == [None]


def test_intrinsics_override_and_unknown_camera(tmp_path):
    d = write_tum(tmp_path / "my_recording", n=2)
    with pytest.raises(DatasetError, match="cannot tell the TUM camera"):
        open_dataset(d, format="tum")
    seq = open_dataset(d, format="tum", camera="fr2")
    assert seq.intrinsics.fx == pytest.approx(520.9 / 20)
    seq = open_dataset(
        d, format="tum", intrinsics={"fx": 100.0, "fy": 101.0, "cx": 15.5, "cy": 11.5, "width": W, "height": H}
    )
    assert (seq.intrinsics.fx, seq.intrinsics.width) == (100.0, W)
    assert seq[0].depth.shape == (H, W)


@pytest.mark.parametrize(
    "corrupt, match",
    [
        (lambda d: (d / "depth.txt").unlink(), "has no depth.txt"),
        (lambda d: (d / "rgb.txt").write_text("# nothing\n"), "lists no frames"),
        (lambda d: (d / "rgb.txt").write_text("1305031102.17 \n"), r"rgb.txt:1: expected 'timestamp filename'"),
        (lambda d: (d / "rgb.txt").write_text("abc rgb/x.png\n"), r"rgb.txt:1: 'abc' is not a number"),
        (
            lambda d: _edit_line(d / "groundtruth.txt", 4, "1305031102.2 1 2 3 0 0 0"),
            r"groundtruth.txt:4: expected 8 numbers",
        ),
        (
            lambda d: _edit_line(d / "groundtruth.txt", 4, "1305031102.2 1 2 3 0 0 0.5 0.5"),
            r"groundtruth.txt:4: quaternion norm",
        ),
        (lambda d: next((d / "rgb").iterdir()).unlink(), r"cannot read image '.*rgb.*\.png' \(missing\)"),
    ],
)
def test_bad_input(rejects_corrupt, corrupt, match):
    rejects_corrupt(corrupt, match)


def test_unreadable_and_mismatched_images(open_scene):
    seq = open_scene()
    bad = seq._rgb_paths[1]
    bad.write_bytes(b"not a png")
    with pytest.raises(DatasetError, match=f"cannot read image '{bad}'"):
        seq[1]
    d = seq._depth_paths[2]
    write_depth(d, np.ones((H - 2, W), np.float32), 5000.0)
    with pytest.raises(DatasetError, match=r"colour '.*' is 32x24 but depth '.*' is 32x22"):
        seq[2]


def test_unknown_option(open_scene):
    with pytest.raises(DatasetError, match=r"^dataset format 'tum': unknown config key 'dataset\.options\.strides'"):
        open_scene(strides=2)
    # a value of the wrong type is named too, on one line, before any file is read
    with pytest.raises(DatasetError, match=r"^dataset format 'tum': config key 'dataset\.options\.max_dt' must be a "
                                           r"number, got 'x'$"):
        open_scene(max_dt="x")


def test_trajectory_reader_sorts(tmp_path):
    p = tmp_path / "gt.txt"
    p.write_text("2.0 0 0 0 0 0 0 1\n# c\n1.0 1 0 0 0 0 0 1\n")
    t, rows = read_tum_trajectory(p)
    np.testing.assert_array_equal(t, [1.0, 2.0])
    assert rows[0, 0] == 1.0


def _edit_line(path: Path, k: int, text: str) -> None:
    lines = path.read_text().splitlines()
    lines[k - 1] = text
    path.write_text("\n".join(lines) + "\n")


def test_image_size_not_matching_the_camera(tmp_path):
    d = tmp_path / "fr1_odd"
    d.mkdir()
    (d / "rgb").mkdir()
    (d / "depth").mkdir()
    write_rgb(d / "rgb" / "1.png", np.zeros((20, 32, 3), np.uint8))
    write_depth(d / "depth" / "1.png", np.ones((20, 32), np.float32), 5000.0)
    (d / "rgb.txt").write_text("1.0 rgb/1.png\n")
    (d / "depth.txt").write_text("1.0 depth/1.png\n")
    with pytest.raises(DatasetError, match=r"depth '.*1\.png' is 32x20, not the 640x480 of the camera"):
        open_dataset(d, format="tum")
    seq = open_dataset(d, format="tum", intrinsics={"width": 32, "height": 20, "cx": 15.5, "cy": 9.5})
    assert seq[0].depth.shape == (20, 32) and seq.intrinsics.fx == 517.3


def test_undistort_moves_pixels_as_opencv_predicts(tmp_path):
    """A bright dot written at the DISTORTED position of an ideal pixel must land on that ideal
    pixel after undistortion, in colour and depth alike."""
    import cv2

    w, h = 64, 48
    d = tmp_path / "rgbd_dataset_freiburg1_xyz"
    (d / "rgb").mkdir(parents=True)
    (d / "depth").mkdir()
    fx, fy, cx, cy, dist = TUM_CAMERAS["fr1"]
    intr = Intrinsics(fx, fy, cx, cy, 640, 480, dist).scaled(w / 640)
    ideal = np.array([[8.0, 6.0]])  # near a corner, where fr1's distortion is large
    norm = (ideal - [intr.cx, intr.cy]) / [intr.fx, intr.fy]
    distorted, _ = cv2.projectPoints(
        np.array([[norm[0, 0], norm[0, 1], 1.0]]), np.zeros(3), np.zeros(3), intr.K, np.array(intr.distortion)
    )
    ud, vd = np.round(distorted.reshape(2)).astype(int)
    assert abs(ud - 8) + abs(vd - 6) >= 2  # the test would be empty without a visible shift
    rgb = np.zeros((h, w, 3), np.uint8)
    rgb[vd - 1 : vd + 2, ud - 1 : ud + 2] = 255
    depth = np.full((h, w), 2.0, np.float32)
    depth[vd - 1 : vd + 2, ud - 1 : ud + 2] = 1.0
    write_rgb(d / "rgb" / "1.png", rgb)
    write_depth(d / "depth" / "1.png", depth, 5000.0)
    (d / "rgb.txt").write_text("1.0 rgb/1.png\n")
    (d / "depth.txt").write_text("1.0 depth/1.png\n")
    raw = open_dataset(d, format="tum")
    assert raw.intrinsics.distortion is not None and raw[0].rgb[vd, ud, 0] == 255
    seq = open_dataset(d, format="tum", undistort=True)
    assert seq.intrinsics.distortion is None and seq.intrinsics.fx == raw.intrinsics.fx
    f = seq[0]
    assert f.rgb[6, 8, 0] > 200 and f.depth[6, 8] == pytest.approx(1.0)
    assert set(np.unique(f.depth)) <= {0.0, 1.0, 2.0}  # nearest sampling: no invented depths
