"""Replica loader (NICE-SLAM layout) on tiny fixtures written in the real on-disk format."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from semslam.data import open_dataset
from semslam.data.io import read_labels, write_depth, write_labels, write_rgb
from semslam.data.replica import DEFAULT_CAMERA, ReplicaSequence, read_cam_params
from semslam.errors import DatasetError
from semslam.geometry import make_T

W, H = 8, 6


def _pose(k: int) -> np.ndarray:
    a = 0.1 * k
    R = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    return make_T(R, [0.1 * k, -0.2 * k, 1.0 + 0.05 * k])


def write_scene(folder: Path, n: int = 3, cam: bool = True, labels: bool = True, traj_poses=None) -> Path:
    """A Replica scene of ``n`` W x H frames: colour, depth (k + 1 metres + a ramp), traj, labels."""
    (folder / "results").mkdir(parents=True)
    for k in range(n):
        rgb = np.full((H, W, 3), 40 * k, dtype=np.uint8)
        rgb[:, :, 1] = np.arange(W, dtype=np.uint8)[None] * 20
        write_rgb(folder / "results" / f"frame{k:06d}.jpg", rgb)
        depth = (k + 1.0 + 0.01 * np.arange(W)[None, :] * np.ones((H, 1))).astype(np.float32)
        depth[0, 0] = 0.0
        write_depth(folder / "results" / f"depth{k:06d}.png", depth, 6553.5)
        if labels:
            (folder / "semantic_class").mkdir(exist_ok=True)
            (folder / "semantic_instance").mkdir(exist_ok=True)
            write_labels(folder / "semantic_class" / f"semantic_class_{k}.png", np.full((H, W), k + 1))
            inst = np.arange(H * W).reshape(H, W) + 300 * k  # > 255: a 16-bit PNG
            write_labels(folder / "semantic_instance" / f"semantic_instance_{k}.png", inst)
    poses = [_pose(k) for k in range(n)] if traj_poses is None else traj_poses
    with open(folder / "traj.txt", "w") as f:
        for T in poses:
            f.write(" ".join(repr(float(x)) for x in np.asarray(T).ravel()) + "\n")
    if cam:
        (folder / "cam_params.json").write_text(json.dumps(
            {"camera": {"w": W, "h": H, "fx": 7.0, "fy": 7.5, "cx": 3.5, "cy": 2.5, "scale": 6553.5}}))
    return folder


def test_loads_frames_poses_labels(tmp_path):
    folder = write_scene(tmp_path / "room0")
    seq = open_dataset(folder, format="replica")
    assert isinstance(seq, ReplicaSequence)
    assert len(seq) == 3 and seq.has_poses and seq.has_semantics
    assert (seq.intrinsics.fx, seq.intrinsics.fy, seq.intrinsics.cx, seq.intrinsics.cy) == (7.0, 7.5, 3.5, 2.5)
    assert (seq.intrinsics.width, seq.intrinsics.height) == (W, H)
    for k, f in enumerate(seq):
        assert f.index == k and f.timestamp == pytest.approx(k / 30.0)
        assert f.rgb.shape == (H, W, 3) and f.rgb.dtype == np.uint8
        assert f.depth.dtype == np.float32 and f.depth[0, 0] == 0.0
        np.testing.assert_allclose(f.depth[1], k + 1.0 + 0.01 * np.arange(W), atol=1 / 6553.5)
        np.testing.assert_allclose(f.T_world_cam, _pose(k), atol=1e-12)
        assert np.all(f.semantic == k + 1)
        np.testing.assert_array_equal(f.instance, np.arange(H * W).reshape(H, W) + 300 * k)
    np.testing.assert_allclose(seq.reference_poses(), np.stack([_pose(k) for k in range(3)]))


def test_stride_max_frames_and_reference_poses(tmp_path):
    folder = write_scene(tmp_path / "s", n=5)
    seq = open_dataset(folder, format="replica", stride=2, max_frames=2)
    assert len(seq) == 2 and seq.raw_indices == [0, 2]
    np.testing.assert_allclose(seq.reference_poses(), np.stack([_pose(0), _pose(2)]))
    assert seq[1].timestamp == pytest.approx(2 / 30.0)


def test_depth_sparsity_zeroes_a_seeded_fraction(tmp_path):
    folder = write_scene(tmp_path / "s", n=1)
    a = open_dataset(folder, format="replica", depth_sparsity=0.5, seed=3)[0].depth
    b = open_dataset(folder, format="replica", depth_sparsity=0.5, seed=3)[0].depth
    np.testing.assert_array_equal(a, b)
    assert 0.2 < (a == 0).mean() < 0.8


def test_cam_params_one_level_up_defaults_and_override(tmp_path):
    write_scene(tmp_path / "Replica" / "office0", cam=False)
    (tmp_path / "Replica" / "cam_params.json").write_text(json.dumps(
        {"camera": {"w": W, "h": H, "fx": 9.0, "fy": 9.0, "cx": 3.5, "cy": 2.5, "scale": 6553.5}}))
    seq = open_dataset("replica/office0", root=tmp_path)
    assert seq.intrinsics.fx == 9.0 and seq.name == "replica/office0" and len(seq) == 3
    bare = tmp_path / "bare"
    bare.mkdir()
    intr, scale, src = read_cam_params(bare)
    assert src is None and scale == DEFAULT_CAMERA["scale"]
    assert (intr.width, intr.height, intr.fx, intr.fy, intr.cx, intr.cy) == (1200, 680, 600.0, 600.0, 599.5, 339.5)
    other = write_scene(tmp_path / "nocam", cam=False)
    seq = open_dataset(
        other, format="replica", intrinsics={"fx": 5.0, "fy": 5.0, "cx": 3.5, "cy": 2.5, "width": W, "height": H}
    )
    assert seq.intrinsics.fx == 5.0 and seq[0].rgb.shape == (H, W, 3)
    with pytest.raises(DatasetError, match="intrinsics say 1200x680"):
        open_dataset(other, format="replica")[0]


def test_depth_scale_from_cam_params(tmp_path):
    folder = write_scene(tmp_path / "s", n=1)
    cam = json.loads((folder / "cam_params.json").read_text())
    cam["camera"]["scale"] = 3276.75
    (folder / "cam_params.json").write_text(json.dumps(cam))
    d = open_dataset(folder, format="replica")[0].depth
    np.testing.assert_allclose(d[1], 2 * (1.0 + 0.01 * np.arange(W)), atol=2 / 6553.5)


def test_png_colour_accepted_and_no_traj_means_no_poses(tmp_path):
    folder = write_scene(tmp_path / "s", n=2, labels=False)
    for k in range(2):
        jpg = folder / "results" / f"frame{k:06d}.jpg"
        cv2.imwrite(str(jpg.with_suffix(".png")), cv2.imread(str(jpg)))
        jpg.unlink()
    (folder / "traj.txt").unlink()
    seq = open_dataset(folder, format="replica")
    assert len(seq) == 2 and not seq.has_poses and seq.reference_poses() is None
    f = seq[1]
    assert f.T_world_cam is None and f.semantic is None and f.instance is None


def test_label_png_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    for hi in (20, 255, 40000):
        labels = rng.integers(0, hi + 1, size=(H, W))
        path = tmp_path / f"l{hi}.png"
        write_labels(path, labels)
        back = read_labels(path)
        assert back.dtype == np.int32
        np.testing.assert_array_equal(back, labels)


# --- bad input --------------------------------------------------------------------------------
def test_missing_folder(tmp_path):
    with pytest.raises(DatasetError, match="does not exist"):
        open_dataset(tmp_path / "nope", format="replica")
    with pytest.raises(DatasetError, match="does not exist"):
        open_dataset("replica/room0", root=tmp_path)


def test_no_frames(tmp_path):
    (tmp_path / "s" / "results").mkdir(parents=True)
    with pytest.raises(DatasetError, match="no frames in"):
        open_dataset(tmp_path / "s", format="replica")
    (tmp_path / "t").mkdir()
    with pytest.raises(DatasetError, match="no 'results' folder"):
        open_dataset(tmp_path / "t", format="replica")


def test_missing_depth_names_file(tmp_path):
    folder = write_scene(tmp_path / "s")
    (folder / "results" / "depth000001.png").unlink()
    with pytest.raises(DatasetError, match="depth000001.png' is missing"):
        open_dataset(folder, format="replica")


def test_unreadable_image_names_file(tmp_path):
    folder = write_scene(tmp_path / "s")
    (folder / "results" / "frame000002.jpg").write_bytes(b"not a jpeg")
    seq = open_dataset(folder, format="replica")
    seq[0]
    with pytest.raises(DatasetError, match="frame000002.jpg"):
        seq[2]


def test_missing_label_names_file(tmp_path):
    folder = write_scene(tmp_path / "s")
    (folder / "semantic_class" / "semantic_class_1.png").unlink()
    with pytest.raises(DatasetError, match="semantic_class_1.png"):
        open_dataset(folder, format="replica")[1]


def test_colour_depth_size_mismatch_names_both(tmp_path):
    folder = write_scene(tmp_path / "s")
    write_depth(folder / "results" / "depth000001.png", np.ones((H + 2, W), np.float32), 6553.5)
    seq = open_dataset(folder, format="replica")
    with pytest.raises(DatasetError) as e:
        seq[1]
    msg = str(e.value)
    assert "frame000001.jpg" in msg and "depth000001.png" in msg and f"{W}x{H}" in msg and f"{W}x{H + 2}" in msg
    assert "\n" not in msg


def test_traj_row_count_mismatch(tmp_path):
    folder = write_scene(tmp_path / "s", traj_poses=[_pose(0), _pose(1)])
    with pytest.raises(DatasetError, match="has 2 poses but .* has 3 frames"):
        open_dataset(folder, format="replica")


def test_traj_not_rigid_names_line(tmp_path):
    bad = _pose(1).copy()
    bad[:3, :3] *= 2.0
    folder = write_scene(tmp_path / "s", traj_poses=[_pose(0), bad, _pose(2)])
    with pytest.raises(DatasetError, match=r"traj.txt:2: the matrix is not a rigid"):
        open_dataset(folder, format="replica")


def test_traj_malformed_lines(tmp_path):
    folder = write_scene(tmp_path / "s")
    lines = (folder / "traj.txt").read_text().splitlines()
    (folder / "traj.txt").write_text("\n".join([lines[0], " ".join(lines[1].split()[:12]), lines[2]]) + "\n")
    with pytest.raises(DatasetError, match=r"traj.txt:2: expected 16 numbers .* got 12"):
        open_dataset(folder, format="replica")
    (folder / "traj.txt").write_text(
        "\n".join([lines[0], lines[1], lines[2].replace(lines[2].split()[3], "abc", 1)]) + "\n"
    )
    with pytest.raises(DatasetError, match=r"traj.txt:3: not a number"):
        open_dataset(folder, format="replica")


def test_bad_cam_params_and_unknown_option(tmp_path):
    folder = write_scene(tmp_path / "s")
    (folder / "cam_params.json").write_text("{\"camera\": {\"w\": 8}}")
    with pytest.raises(DatasetError, match="cam_params.json"):
        open_dataset(folder, format="replica")
    folder2 = write_scene(tmp_path / "t")
    with pytest.raises(DatasetError, match=r"unknown config key 'dataset\.options\.bogus'"):
        open_dataset(folder2, format="replica", bogus=1)
