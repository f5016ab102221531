"""ScanNet loader (NICE-SLAM layout) on a tiny scene written in ScanNet's on-disk format."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from semslam.data.io import write_depth, write_rgb
from semslam.errors import DatasetError
from semslam.geometry import Intrinsics, make_T, quat_to_rot

FORMAT = "scannet"
W, H = 32, 24  # depth size; colour is twice as large, as in ScanNet (1296x968 vs 640x480)
N = 5


def _pose(i: int) -> np.ndarray:
    q = np.array([0.1 * i, 0.2, -0.1, 1.0])
    return make_T(quat_to_rot(q), [1.0 + i, 2.0, -0.5 * i])


def _mat_text(M: np.ndarray) -> str:
    return "\n".join(" ".join(f"{x:.9g}" for x in row) for row in M) + "\n"


def write_scannet(folder: Path, numbers=(0, 1, 2, 10, 11), color_scale: int = 2) -> Path:
    for sub in ("color", "depth", "pose"):
        (folder / "frames" / sub).mkdir(parents=True, exist_ok=True)
    (folder / "intrinsic").mkdir()
    K = np.eye(4)
    K[0, 0], K[1, 1], K[0, 2], K[1, 2] = 28.9, 28.8, 15.7, 11.9
    (folder / "intrinsic" / "intrinsic_depth.txt").write_text(_mat_text(K))
    Kc = K.copy()
    Kc[:2] *= color_scale
    (folder / "intrinsic" / "intrinsic_color.txt").write_text(_mat_text(Kc))
    for i, n in enumerate(numbers):
        rgb = np.zeros((H * color_scale, W * color_scale, 3), np.uint8)
        rgb[..., 0] = 20 * i
        rgb[:, : W * color_scale // 2, 1] = 200  # left half green
        write_rgb(folder / "frames" / "color" / f"{n}.jpg", rgb, jpeg_quality=100)
        d = np.full((H, W), 0.5 + 0.25 * i, np.float32)
        d[0, :] = 0.0
        write_depth(folder / "frames" / "depth" / f"{n}.png", d, 1000.0)
        (folder / "frames" / "pose" / f"{n}.txt").write_text(_mat_text(_pose(i)))
    return folder


SCENE = (write_scannet, "scene0000_00")


def test_values_resize_and_poses(opens_as):
    seq = opens_as(N, Intrinsics(fx=28.9, fy=28.8, cx=15.7, cy=11.9, width=W, height=H))
    assert seq.frame_numbers == [0, 1, 2, 10, 11]  # numeric, not lexicographic, order
    for i, f in enumerate(seq):
        assert f.rgb.shape == (H, W, 3)  # colour resized to the depth grid
        assert abs(int(f.rgb[5, 3, 0]) - 20 * i) <= 2
        assert f.rgb[5, 3, 1] > 190 and f.rgb[5, W - 3, 1] < 10
        assert f.depth[5, 5] == pytest.approx(0.5 + 0.25 * i, abs=1e-6)  # raw / 1000
        assert np.all(f.depth[0] == 0)
        np.testing.assert_allclose(f.T_world_cam, _pose(i), atol=1e-8)
    assert seq[3].timestamp == pytest.approx(10 / 30.0)
    np.testing.assert_allclose(seq.reference_poses(), np.stack([_pose(i) for i in range(N)]), atol=1e-8)


def test_stride_max_frames_sparsity(open_scene):
    seq = open_scene(stride=2, max_frames=2)
    assert len(seq) == 2 and seq[1].depth[5, 5] == pytest.approx(1.0)
    np.testing.assert_allclose(seq.reference_poses()[1], _pose(2), atol=1e-8)
    a = open_scene(depth_sparsity=0.25, seed=3)
    b = open_scene(depth_sparsity=0.25, seed=3)
    np.testing.assert_array_equal(a[1].depth, b[1].depth)
    valid = open_scene()[1].depth > 0
    assert 0.15 < np.mean(a[1].depth[valid] == 0) < 0.35


def test_invalid_poses_skipped_or_error(scene, open_scene):
    bad = np.full((4, 4), -np.inf)
    (scene / "frames" / "pose" / "2.txt").write_text(_mat_text(bad))
    seq = open_scene()
    assert len(seq) == N - 1 and seq.frame_numbers == [0, 1, 10, 11]
    assert seq[2].depth[5, 5] == pytest.approx(1.25)
    with pytest.raises(DatasetError, match=r"pose '.*2\.txt' is not finite"):
        open_scene(invalid_poses="error")


def test_intrinsics_override(open_scene):
    seq = open_scene(intrinsics={"fx": 30.0})
    assert seq.intrinsics.fx == 30.0 and seq.intrinsics.fy == 28.8


def _not_rigid(scene):
    M = _pose(1)
    M[:3, :3] *= 1.5
    (scene / "frames" / "pose" / "1.txt").write_text(_mat_text(M))


@pytest.mark.parametrize(
    "corrupt, match",
    [
        (lambda s: [p.unlink() for p in (s / "frames" / "color").iterdir()], "no frames in"),
        (
            lambda s: (s / "frames" / "depth" / "10.png").unlink(),
            r"5 colour but 4 depth files \('.*10\.jpg' has no matching depth",
        ),
        (lambda s: (s / "frames" / "pose" / "11.txt").unlink(), r"5 colour but 4 pose files"),
        (
            lambda s: (s / "frames" / "pose" / "1.txt").write_text("1 0 0\n0 1 0\n0 0 1\n0 0 0\n"),
            r"1\.txt:1: expected 4 numbers",
        ),
        (lambda s: (s / "frames" / "pose" / "1.txt").write_text("1 0 0 0\n0 1 0 0\n"), r"1\.txt' has 2 rows"),
        (
            lambda s: (s / "frames" / "pose" / "1.txt").write_text("1 0 0 x\n0 1 0 0\n0 0 1 0\n0 0 0 1\n"),
            r"1\.txt:1: 'x' is not a number",
        ),
        (_not_rigid, r"pose '.*1\.txt' is not a rigid"),
        (lambda s: (s / "intrinsic" / "intrinsic_depth.txt").unlink(), "has no intrinsic/intrinsic_depth.txt"),
        (lambda s: (s / "frames" / "pose").rename(s / "frames" / "poses"), "has no frames/pose folder"),
    ],
)
def test_bad_input(rejects_corrupt, corrupt, match):
    rejects_corrupt(corrupt, match)


def test_unreadable_and_mismatched_images(scene, open_scene):
    seq = open_scene()
    (scene / "frames" / "color" / "1.jpg").write_bytes(b"\xff\xd8 broken")
    with pytest.raises(DatasetError, match=r"cannot read image '.*1\.jpg'"):
        seq[1]
    write_rgb(scene / "frames" / "color" / "2.jpg", np.zeros((H * 2, W * 3, 3), np.uint8))
    with pytest.raises(DatasetError, match=r"colour '.*2\.jpg' is 96x48 but depth '.*2\.png' is 32x24"):
        seq[2]
    with pytest.raises(DatasetError, match=r"'dataset\.options\.invalid_poses' must be one of 'skip', 'error', got"):
        open_scene(invalid_poses="drop")
