import numpy as np
import pytest

from semslam.errors import DatasetError
from semslam.geometry import (
    Intrinsics,
    T_from_tum,
    check_rigid,
    invert_T,
    is_rigid,
    make_T,
    quat_to_rot,
    rot_to_quat,
    transform_points,
    tum_from_T,
)
from semslam.geometry.camera import backproject_depth, frames_world_points, project_points


def random_T(rng):
    q = rng.normal(size=4)
    return make_T(quat_to_rot(q), rng.normal(size=3))


def test_invert_and_compose():
    rng = np.random.default_rng(0)
    for _ in range(20):
        T = random_T(rng)
        assert np.allclose(invert_T(T) @ T, np.eye(4), atol=1e-12)
        assert is_rigid(T)
    Ts = np.stack([random_T(rng) for _ in range(5)])
    assert np.allclose(np.einsum("nij,njk->nik", invert_T(Ts), Ts), np.eye(4), atol=1e-12)


def test_quaternion_round_trip_covers_all_branches():
    rng = np.random.default_rng(1)
    rots = [quat_to_rot(rng.normal(size=4)) for _ in range(50)]
    # 180-degree rotations about each axis exercise the non-trace branches
    rots += [np.diag([1.0, -1.0, -1.0]), np.diag([-1.0, 1.0, -1.0]), np.diag([-1.0, -1.0, 1.0])]
    for R in rots:
        q = rot_to_quat(R)
        assert q[3] >= 0 and np.isclose(np.linalg.norm(q), 1.0)
        assert np.allclose(quat_to_rot(q), R, atol=1e-9)


def test_tum_round_trip_and_known_rotation():
    # 90 degrees about z: x axis goes to y
    row = np.array([1.0, 2.0, 3.0, 0.0, 0.0, np.sin(np.pi / 4), np.cos(np.pi / 4)])
    T = T_from_tum(row)
    assert np.allclose(T[:3, :3] @ [1, 0, 0], [0, 1, 0])
    assert np.allclose(tum_from_T(T), row)
    assert np.allclose(transform_points(T, np.array([[1.0, 0, 0]])), [[1.0, 3.0, 3.0]])


def test_rigidity_check_names_the_culprit():
    bad = np.eye(4)
    bad[0, 0] = 2.0
    assert not is_rigid(bad)
    with pytest.raises(DatasetError, match="pose of frame 7"):
        check_rigid(bad, "pose of frame 7")
    assert not is_rigid(np.full((4, 4), np.nan))
    assert not is_rigid(np.diag([1.0, 1.0, -1.0, 1.0]))  # a reflection is not a rotation


def test_backproject_then_project_is_identity():
    intr = Intrinsics(fx=500.0, fy=480.0, cx=31.5, cy=23.5, width=64, height=48)
    depth = np.random.default_rng(2).uniform(0.5, 4.0, size=(48, 64)).astype(np.float32)
    pts = backproject_depth(depth, intr).reshape(-1, 3)
    uv, z = project_points(pts, intr)
    v, u = np.mgrid[0:48, 0:64]
    assert np.allclose(uv[:, 0], u.ravel()) and np.allclose(uv[:, 1], v.ravel())
    assert np.allclose(z, depth.ravel(), atol=1e-6)


def test_frames_world_points_strides_filters_and_moves():
    intr = Intrinsics(fx=10.0, fy=10.0, cx=1.5, cy=1.5, width=4, height=4)
    depth = np.full((4, 4), 2.0, np.float32)
    depth[0, 0], depth[2, 2] = 0.0, 50.0  # invalid, and beyond max_depth
    T = make_T(np.eye(3), [1.0, 2.0, 3.0])
    (near,) = frames_world_points(depth[None], T[None], intr, max_depth=10.0)
    assert near.shape == (14, 3) and near.dtype == np.float64
    assert np.allclose(near[:, 2], 5.0)  # z = 2 m in front of a camera at z = 3
    (every,) = frames_world_points([depth], T[None], intr)
    assert len(every) == 15 and every[:, 2].max() == pytest.approx(53.0)
    (strided,) = frames_world_points(depth[None], T[None], intr, pixel_stride=2)
    assert len(strided) == 3  # rows and columns 0 and 2, less the invalid (0, 0)
    with pytest.raises(ValueError, match=r"\(K, 4, 4\)"):
        frames_world_points(depth[None], T, intr)
    with pytest.raises(ValueError, match="2 depth maps but 1 poses"):
        frames_world_points(np.stack([depth, depth]), T[None], intr)
    with pytest.raises(ValueError, match="depth map 0 is 4x2, intrinsics say 4x4"):
        frames_world_points(depth[None, :2], T[None], intr)


def test_intrinsics_validation_and_scaling():
    with pytest.raises(DatasetError, match="focal"):
        Intrinsics(fx=0.0, fy=1.0, cx=0.0, cy=0.0, width=4, height=4)
    intr = Intrinsics(fx=600.0, fy=600.0, cx=599.5, cy=339.5, width=1200, height=680)
    half = intr.scaled(0.5)
    assert (half.width, half.height) == (600, 340)
    assert np.isclose(half.cx, 299.5) and np.isclose(half.fx, 300.0)
    assert Intrinsics.from_dict(intr.to_dict()) == intr
