"""Azure Kinect / Apartment loader on a tiny folder in its on-disk format (Open3D .log trajectory)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from semslam.data import open_dataset
from semslam.data.azure import AZURE_DEFAULT, read_trajectory_log
from semslam.data.io import write_depth, write_rgb
from semslam.errors import DatasetError
from semslam.geometry import Intrinsics, make_T, quat_to_rot

FORMAT = "azure"
W, H = 32, 24
N = 4


def _pose(i: int) -> np.ndarray:
    return make_T(quat_to_rot([0.0, 0.1 * i, 0.05, 1.0]), [2.0 * i, -1.0, 0.25 * i])


def write_log(path: Path, poses) -> None:
    lines = []
    for i, T in enumerate(poses):
        lines.append(f"{i} {i} {i + 1}")
        lines += [" ".join(f"{x:.10f}" for x in row) for row in T]
    path.write_text("\n".join(lines) + "\n")


def write_azure(folder: Path, n: int = N, log: bool = True, intrinsic_json: bool = True) -> Path:
    (folder / "color").mkdir(parents=True)
    (folder / "depth").mkdir()
    (folder / "scene").mkdir()
    for i in range(n):
        rgb = np.full((H, W, 3), 40 * i, np.uint8)
        rgb[:, :, 1] = 99
        write_rgb(folder / "color" / f"{i:05d}.png", rgb)
        d = np.full((H, W), 1.5 + 0.5 * i, np.float32)
        d[-1] = 0.0
        write_depth(folder / "depth" / f"{i:05d}.png", d, 1000.0)
    if log:
        write_log(folder / "scene" / "trajectory.log", [_pose(i) for i in range(n)])
    if intrinsic_json:
        K = np.array([[30.5, 0, 15.2], [0, 30.25, 11.7], [0, 0, 1]])
        (folder / "intrinsic.json").write_text(
            json.dumps({"width": W, "height": H, "intrinsic_matrix": K.T.reshape(-1).tolist()})  # column-major
        )
    return folder


SCENE = (write_azure, "apartment")


def test_values_units_poses(opens_as):
    seq = opens_as(N, Intrinsics(fx=30.5, fy=30.25, cx=15.2, cy=11.7, width=W, height=H))
    for k, f in enumerate(seq):
        assert f.rgb[3, 3].tolist() == [40 * k, 99, 40 * k]
        assert f.depth[3, 3] == pytest.approx(1.5 + 0.5 * k)  # raw / 1000
        assert np.all(f.depth[-1] == 0)
        np.testing.assert_allclose(f.T_world_cam, _pose(k), atol=1e-9)
        assert f.timestamp == pytest.approx(k / 30.0)
    np.testing.assert_allclose(seq.reference_poses(), np.stack([_pose(k) for k in range(N)]), atol=1e-9)


def test_stride_max_frames_sparsity(open_scene):
    seq = open_scene(stride=3)
    assert len(seq) == 2 and seq[1].depth[3, 3] == pytest.approx(3.0)
    np.testing.assert_allclose(seq.reference_poses()[1], _pose(3), atol=1e-9)
    assert len(open_scene(max_frames=1)) == 1
    a = open_scene(depth_sparsity=0.5, seed=11)[2].depth
    b = open_scene(depth_sparsity=0.5, seed=11)[2].depth
    np.testing.assert_array_equal(a, b)
    assert 0.4 < np.mean(a[:-1] == 0) < 0.6


def test_defaults_without_json_and_log(tmp_path):
    d = write_azure(tmp_path / "a", n=2, log=False, intrinsic_json=False)
    # the Azure Kinect 1280x720 defaults do not fit 32x24 images: a clear error, fixed by an override
    seq = open_dataset(d, format="azure")
    assert not seq.has_poses and seq.reference_poses() is None
    assert seq.intrinsics == AZURE_DEFAULT
    with pytest.raises(DatasetError, match=r"depth '.*00000\.png' is 32x24 but the intrinsics say 1280x720"):
        seq[0]
    seq = open_dataset(d, format="azure", intrinsics={"width": W, "height": H, "fx": 20.0})
    assert seq[1].T_world_cam is None and seq.intrinsics.fx == 20.0 and seq.intrinsics.cy == AZURE_DEFAULT.cy


def _not_rigid(s):
    poses = [_pose(i) for i in range(N)]
    poses[2] = poses[2].copy()
    poses[2][:3, :3] *= 2.0
    write_log(s / "scene" / "trajectory.log", poses)


@pytest.mark.parametrize(
    "corrupt, match",
    [
        (lambda s: (s / "depth").rename(s / "d"), "has no depth/ folder"),
        (lambda s: [p.unlink() for p in (s / "color").iterdir()], "no frames in"),
        (
            lambda s: (s / "depth" / "00002.png").unlink(),
            r"4 colour but 3 depth images \('.*color/00002\.png' has no partner\)",
        ),
        (
            lambda s: write_log(s / "scene" / "trajectory.log", [_pose(i) for i in range(N - 1)]),
            r"trajectory\.log' has 3 poses but there are 4 frames",
        ),
        (lambda s: (s / "scene" / "trajectory.log").write_text("0 0 1\n1 0 0 0\n0 1 0 0\n"), "not a multiple of 5"),
        (
            lambda s: (s / "scene" / "trajectory.log").write_text("0 0\n1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n"),
            r"trajectory\.log:1: expected a metadata line",
        ),
        (
            lambda s: (s / "scene" / "trajectory.log").write_text("0 0 1\n1 0 0 0\n0 1 0\n0 0 1 0\n0 0 0 1\n"),
            r"trajectory\.log:3: expected 4 numbers",
        ),
        (_not_rigid, r"trajectory\.log:12: matrix is not a rigid"),
        (
            lambda s: (s / "intrinsic.json").write_text("{\"width\": 32}"),
            r"intrinsic\.json' is not an Open3D intrinsic JSON",
        ),
    ],
)
def test_bad_input(rejects_corrupt, corrupt, match):
    rejects_corrupt(corrupt, match)


def test_bad_images(scene, open_scene):
    seq = open_scene()
    (scene / "color" / "00001.png").write_bytes(b"")
    with pytest.raises(DatasetError, match=r"cannot read image '.*00001\.png'"):
        seq[1]
    write_depth(scene / "depth" / "00002.png", np.ones((H, W - 4), np.float32), 1000.0)
    with pytest.raises(
        DatasetError, match=r"colour '.*color/00002\.png' is 32x24 but depth '.*depth/00002\.png' is 28x24"
    ):
        seq[2]


def test_log_reader_roundtrip(tmp_path):
    p = tmp_path / "t.log"
    write_log(p, [_pose(0), _pose(5)])
    np.testing.assert_allclose(read_trajectory_log(p), np.stack([_pose(0), _pose(5)]), atol=1e-9)
