"""Subspace placement on ray-cast box rooms: a room gives one cube, a row of rooms several, a
sliver of wall none, user cubes stay where they are given; budgets follow the pixels."""

from __future__ import annotations

import numpy as np
import pytest

from semslam.geometry import Intrinsics, invert_T, make_T, transform_points
from semslam.keyframes.config import KeyframesConfig
from semslam.keyframes.cube import Cube
from semslam.keyframes.manager import KeyframeManagerCore
from semslam.keyframes.placement import SurfaceTally, depth_normals_cam, manhattan_frame

INTR = Intrinsics(fx=40.0, fy=40.0, cx=31.5, cy=23.5, width=64, height=48)


def _rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _look(position, yaw: float, pitch: float = -0.25) -> np.ndarray:
    """``T_world_cam`` at ``position`` looking along ``yaw`` (z-up world, OpenCV camera axes)."""
    f = np.array([np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw), np.sin(pitch)])
    r = np.cross(f, [0.0, 0.0, 1.0])
    r /= np.linalg.norm(r)
    return make_T(np.stack([r, np.cross(f, r), f], axis=1), position)


def _box_depth(T_world_cam: np.ndarray, lo, hi) -> np.ndarray:
    """Depth ``(H, W)`` of the inside of the box ``[lo, hi]`` seen from ``T_world_cam``."""
    v, u = np.mgrid[0:INTR.height, 0:INTR.width].astype(np.float64)
    d_cam = np.stack([(u - INTR.cx) / INTR.fx, (v - INTR.cy) / INTR.fy, np.ones_like(u)], -1).reshape(-1, 3)
    d = d_cam @ T_world_cam[:3, :3].T
    o = T_world_cam[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(d > 0, (np.asarray(hi) - o) / d, np.where(d < 0, (np.asarray(lo) - o) / d, np.inf))
    return (t.min(axis=1) * 1.0).reshape(INTR.height, INTR.width).astype(np.float32)  # z-depth: d_cam has z = 1


def _run(cfg: KeyframesConfig, poses_world, lo, hi, tilt: bool = True) -> KeyframeManagerCore:
    """Feed keyframes in the tracker's frame (the first camera at the origin, tilted against the walls)."""
    m = KeyframeManagerCore(cfg)
    T_map_world = invert_T(poses_world[0]) if tilt else np.eye(4)
    for k, T in enumerate(poses_world):
        m.add_keyframe(k, 0, float(k), T_map_world @ T, INTR, _box_depth(T, lo, hi))
    m.place_pending()
    return m


def _orbit(n: int, centre, radius: float = 0.6):
    return [_look(np.asarray(centre) + [radius * np.cos(a), radius * np.sin(a), 0.0], a + 0.6)
            for a in np.linspace(0, 2 * np.pi, n, endpoint=False)]


def test_manhattan_frame_squares_the_grid_to_the_walls():
    T = _look([0.3, -0.2, 1.4], 0.7, pitch=-0.3)
    depth = _box_depth(T, (-2.5, -2.0, 0.0), (2.5, 2.0, 2.8))
    n_cam = depth_normals_cam(depth, INTR, 2)
    R = manhattan_frame(n_cam @ np.eye(3), up_hint=-np.array([0.0, 1.0, 0.0]))  # map = this camera
    R_grid_world = R @ T[:3, :3].T  # grid axes expressed in the world
    # each grid axis is a world axis (up to sign and order): the cubes stand square to the room
    assert np.allclose(np.sort(np.abs(R_grid_world), axis=1)[:, -1], 1.0, atol=0.02)
    assert abs(R_grid_world[2, 2]) > 0.99  # grid z is the world's up


def test_a_room_that_fits_gets_one_cube_in_the_tracker_frame():
    lo, hi = (-2.6, -2.1, 0.0), (2.6, 2.1, 2.8)  # 5.2 m: fits a 5 m cube with its 0.25 m margin
    m = _run(KeyframesConfig(), _orbit(12, (0.0, 0.0, 1.4)), lo, hi)
    assert m.workers() == [(0, (0, 0, 0))]
    assert m.keyframes_of(0, (0, 0, 0)) == list(range(12))
    assert all(m.keyframe(k).shares == {(0, 0, 0): 1.0} for k in range(12))


def test_a_row_of_rooms_gets_several_cubes_each_fed():
    lo, hi = (-7.0, -2.2, 0.0), (7.0, 2.2, 2.8)  # 14 m long
    walk = [_look([x, -0.6, 1.4], yaw) for x in np.linspace(-6.0, 6.0, 25) for yaw in (0.4, -0.4)]
    m = _run(KeyframesConfig(), walk, lo, hi)
    workers = m.workers()
    assert 3 <= len(workers) <= 4
    assert all(len(m.keyframes_of(*wk)) >= 5 for wk in workers)
    # a keyframe looking across a face feeds both cubes, each by its pixels
    split = [m.keyframe(k).shares for k in range(len(walk)) if len(m.keyframe(k).shares) > 1]
    assert split and all(abs(sum(s.values()) - 1.0) < 1e-9 for s in split)


def test_a_cube_placed_late_gets_the_earlier_keyframes_that_see_it():
    """The camera turns in one room, then walks down a corridor: the corridor's cube is placed only
    once enough of it was seen, and the earlier keyframes that saw its far end go to it too."""
    from semslam.keyframes.manager import Routing

    lo, hi = (-2.4, -2.0, 0.0), (9.0, 2.0, 2.8)
    poses = _orbit(12, (0.0, 0.0, 1.4)) + [_look([x, 0.0, 1.4], 0.0) for x in np.linspace(1.0, 7.0, 8)]
    m = KeyframeManagerCore(KeyframesConfig())
    routing, started = Routing(), {}
    for k, T in enumerate(poses):
        r = m.add_keyframe(k, 0, float(k), T, INTR, _box_depth(T, lo, hi))
        started.update({wk: k for wk in r.start_workers})
        routing.merge(r)
    late = (0, (1, 0, 0))
    assert late in started and started[late] > 10  # placed during the walk, not at the start
    early = [k for k in m.keyframes_of(*late) if k < started[late]]
    assert early and routing.backfilled[late] == early
    assert all(m.keyframe(k).shares[late[1]] > 0 for k in early)
    assert all(abs(sum(m.keyframe(k).shares.values()) - 1.0) < 1e-9 for k in early)
    # each keyframe is sent to each worker once
    assert all(len(ids) == len(set(ids)) for ids in routing.added.values())
    assert sorted(routing.added[late]) == m.keyframes_of(*late)


def test_surface_outside_every_cube_at_the_end_of_the_stream_gets_a_cube():
    """A short run's last views see past the first cube, too little of the surface for a cube
    during the run (here ``min_share`` 0.5): the end of the stream places it anyway and gives it
    the keyframes that see it; ``final_cubes: false`` leaves that surface out of the map."""
    lo, hi = (-2.4, -2.0, 0.0), (9.0, 2.0, 2.8)
    poses = _orbit(12, (0.0, 0.0, 1.4)) + [_look([x, 0.0, 1.4], 0.0) for x in np.linspace(1.0, 7.0, 8)]
    for final_cubes in (True, False):
        m = KeyframeManagerCore(KeyframesConfig(min_share=0.5, final_cubes=final_cubes))
        for k, T in enumerate(poses):
            m.add_keyframe(k, 0, float(k), T, INTR, _box_depth(T, lo, hi))
        before = set(m.workers())
        left = m.grid(0).tally.uncovered
        assert left >= 50  # voxels of surface outside every cube
        r = m.end_of_stream()
        if not final_cubes:
            assert r.empty and set(m.workers()) == before
            continue
        late = sorted(set(m.workers()) - before)
        assert late and set(r.start_workers) == set(late)
        assert m.grid(0).tally.uncovered < 50
        for wk in late:
            assert r.backfilled[wk] == m.keyframes_of(*wk) and len(r.backfilled[wk]) >= 2
        assert m.end_of_stream().empty  # nothing left outside: a second call places nothing


def _wall(x0, x1, y, z0=0.0, z1=2.8, step=0.05):
    """Points ``(N, 3)`` of the wall patch x in [x0, x1], z in [z0, z1] at ``y``."""
    x, z = np.meshgrid(np.arange(x0, x1, step), np.arange(z0, z1, step))
    return np.stack([x.ravel(), np.full(x.size, y), z.ravel()], axis=1)


def test_a_sliver_gets_no_network_a_real_share_does():
    cfg = KeyframesConfig()
    room = np.concatenate([_wall(-2.4, 2.4, -2.0), _wall(-2.4, 2.4, 2.0)])
    for patch, expect in ((_wall(2.8, 3.1, 2.0), None), (_wall(2.8, 5.0, 2.0), (1, 0, 0))):
        tally = SurfaceTally(cfg.subspace_size, cfg.margin, np.array([0.0, 0.0, 1.4]), min_share=cfg.min_share)
        cube = Cube((0, 0, 0), [0.0, 0.0, 1.4], cfg.subspace_size, cfg.margin)
        pts = np.concatenate([room, patch])
        tally.add(pts, cube.contains(pts))
        assert tally.uncovered > 0
        assert tally.best_new([(0, 0, 0)]) == expect
    # at the end of the stream the share no longer counts, the size still does: the sliver stays out
    tally = SurfaceTally(cfg.subspace_size, cfg.margin, np.array([0.0, 0.0, 1.4]), min_share=cfg.min_share)
    pts = np.concatenate([room, _wall(2.8, 3.1, 2.0)])
    tally.add(pts, Cube((0, 0, 0), [0.0, 0.0, 1.4], cfg.subspace_size, cfg.margin).contains(pts))
    assert tally.best_new([(0, 0, 0)], min_share=0.0) is None
    # a strip just past a face counts for the cube beside it, never for a sliver cube beyond the corner
    tally = SurfaceTally(5.0, 0.25, np.zeros(3), min_share=0.0, min_voxels=1)
    pts = _wall(2.8, 7.0, -2.6, -1.0, 1.0)  # past x = 2.75 and just past y = -2.5 (within the margin)
    tally.add(pts, Cube((0, 0, 0), np.zeros(3), 5.0, 0.25).contains(pts))
    assert tally.best_new([(0, 0, 0)]) == (1, 0, 0)


def test_user_cubes_stay_where_given_and_the_lost_keyframe_goes_to_the_nearest():
    cfg = KeyframesConfig(placement="user", cubes=[[0.0, 0.0, 1.4], [5.0, 0.0, 1.4]])
    m = KeyframeManagerCore(cfg)
    T = _look([0.5, 0.0, 1.4], 0.0, pitch=0.0)
    r = m.add_keyframe(0, 0, 0.0, T, INTR, _box_depth(T, (-2.4, -2.0, 0.0), (7.4, 2.0, 2.8)))
    assert r.start_workers and not r.deferred  # placed from the start
    assert np.allclose(m.cube(0, (1, 0, 0)).center, [5.0, 0.0, 1.4]) and np.allclose(
        m.cube(0, (1, 0, 0)).T_map_grid, np.eye(4)
    )
    far = _look([30.0, 0.0, 1.4], 0.0, pitch=0.0)
    r = m.add_keyframe(1, 0, 1.0, far, INTR, _box_depth(far, (25.0, -2.0, 0.0), (35.0, 2.0, 2.8)))
    assert r.nearest == [1] and m.subspaces_of(1) == [(1, 0, 0)]
    with pytest.raises(Exception, match="cubes"):
        KeyframesConfig(placement="user")


def test_keyframes_wait_for_placement_then_are_routed_once():
    cfg = KeyframesConfig(placement_keyframes=3)
    m = KeyframeManagerCore(cfg)
    lo, hi = (-2.5, -2.0, 0.0), (2.5, 2.0, 2.8)
    poses = _orbit(3, (0.0, 0.0, 1.4))
    routings = [m.add_keyframe(k, 0, float(k), T, INTR, _box_depth(T, lo, hi)) for k, T in enumerate(poses)]
    assert routings[0].deferred == [0] and not routings[0].added
    assert routings[2].added == {(0, (0, 0, 0)): [0, 1, 2]} and routings[2].start_workers == [(0, (0, 0, 0))]
    pts = transform_points(m.cube(0, (0, 0, 0)).T_grid_map, np.array([[0.0, 0.0, 1.4]]))
    assert m.cube(0, (0, 0, 0)).contains(pts).all()
