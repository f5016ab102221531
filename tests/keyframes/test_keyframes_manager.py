"""Keyframe manager core: assignment, re-assignment on pose updates, routing, Atlas transitions."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from semslam.config.typed import from_dict
from semslam.data.frame import RGBDFrame
from semslam.errors import ConfigError, DatasetError
from semslam.geometry import Intrinsics, make_T
from semslam.keyframes.config import KeyframesConfig
from semslam.keyframes.manager import KeyframeManagerCore, Routing
from semslam.tracking.base import MapEvent, MapEventKind
from semslam.tracking.config import GtTrackerConfig
from semslam.tracking.gt import GtTracker

NARROW = Intrinsics(fx=20.0, fy=20.0, cx=3.5, cy=2.5, width=8, height=6)
R_LOOK_X = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
CFG = KeyframesConfig(subspace_size=5.0, near=0.1, far=4.0, stride=1, margin=0.0, placement="lattice")


def _depth(value: float) -> np.ndarray:
    return np.full((NARROW.height, NARROW.width), value, np.float32)


def _at(x: float, y: float = 2.5, z: float = 2.5) -> np.ndarray:
    return make_T(R_LOOK_X, [x, y, z])


def test_add_routes_to_touched_subspaces_and_starts_workers():
    m = KeyframeManagerCore(CFG)
    r = m.add_keyframe(0, 0, 1.0, _at(2.5), NARROW, _depth(7.0), images={"slot": 3})
    assert r.added == {(0, (0, 0, 0)): [0], (0, (1, 0, 0)): [0]}
    assert r.start_workers == [(0, (0, 0, 0)), (0, (1, 0, 0))]
    assert m.subspaces_of(0) == [(0, 0, 0), (1, 0, 0)]
    assert m.keyframe(0).images == {"slot": 3}
    r = m.add_keyframe(1, 0, 2.0, _at(3.0), NARROW, _depth(1.0))
    assert r.added == {(0, (0, 0, 0)): [1]} and r.start_workers == []  # that worker exists already
    assert m.keyframes_of(0, (0, 0, 0)) == [0, 1] and m.keyframes_of(0, (1, 0, 0)) == [0]
    assert m.workers() == [(0, (0, 0, 0)), (0, (1, 0, 0))]
    np.testing.assert_allclose(m.cube(0, (1, 0, 0)).center, [7.5, 2.5, 2.5])


def test_pose_update_reassigns():
    m = KeyframeManagerCore(CFG)
    m.add_keyframe(0, 0, 1.0, _at(2.5), NARROW, _depth(7.0))
    # small move: same cubes, pose updated
    r = m.update_poses({0: _at(2.6)})
    assert r.updated == {(0, (0, 0, 0)): [0], (0, (1, 0, 0)): [0]} and not r.added and not r.removed
    # move by one cube along +x: leaves (0,0,0), keeps (1,0,0), gains (2,0,0)
    r = m.update_poses({0: _at(7.5)})
    assert r.removed == {(0, (0, 0, 0)): [0]}
    assert r.updated == {(0, (1, 0, 0)): [0]}
    assert r.added == {(0, (2, 0, 0)): [0]} and r.start_workers == [(0, (2, 0, 0))]
    assert m.keyframes_of(0, (0, 0, 0)) == [] and m.keyframes_of(0, (2, 0, 0)) == [0]
    np.testing.assert_allclose(m.keyframe(0).T_world_cam, _at(7.5))
    # the emptied worker still exists (it holds a trained network)
    assert (0, (0, 0, 0)) in m.workers()
    r = m.update_poses({42: _at(0.0)})
    assert r.unknown == [42] and not r.added
    with pytest.raises(DatasetError, match="keyframe 0"):
        m.update_poses({0: np.ones((4, 4))})


def test_remove_keyframe():
    m = KeyframeManagerCore(CFG)
    m.add_keyframe(0, 0, 1.0, _at(2.5), NARROW, _depth(7.0))
    r = m.remove_keyframe(0)
    assert r.removed == {(0, (0, 0, 0)): [0], (0, (1, 0, 0)): [0]}
    assert 0 not in m and len(m) == 0
    assert m.remove_keyframe(0).unknown == [0]


def test_new_map_parks_active_map():
    m = KeyframeManagerCore(CFG)
    m.add_keyframe(0, 0, 1.0, _at(2.5), NARROW, _depth(7.0))
    with pytest.raises(ValueError, match="map 1"):
        m.add_keyframe(5, 1, 2.0, _at(2.5), NARROW, _depth(1.0))
    ch = m.on_map_event(MapEvent(MapEventKind.NEW_MAP, 1, 5))
    assert (ch.previous_active, ch.active) == (0, 1)
    assert ch.stop_workers == [(0, (0, 0, 0)), (0, (1, 0, 0))] and ch.start_workers == []
    assert m.active_map == 1 and m.atlas.non_active_maps == [0]
    r = m.add_keyframe(5, 1, 2.0, _at(2.5), NARROW, _depth(1.0))
    assert r.start_workers == [(1, (0, 0, 0))]  # same cube, new map: a new worker
    assert m.keyframes_of(0, (0, 0, 0)) == [0] and m.keyframes_of(1, (0, 0, 0)) == [5]
    # a correction of a parked map's keyframe is routed to it but starts no worker
    r = m.update_poses({0: _at(7.5)})
    assert r.added == {(0, (2, 0, 0)): [0]} and r.start_workers == []
    assert r.new_parked_workers == [(0, (2, 0, 0))]
    # loop closure: nothing changes in the Atlas
    ch = m.on_map_event(MapEvent(MapEventKind.LOOP_CLOSURE, 1, 9))
    assert not ch.changed and m.active_map == 1
    # re-activating the parked map resumes its workers
    ch = m.on_map_event(MapEvent(MapEventKind.NEW_MAP, 0, 12))
    assert ch.stop_workers == [(1, (0, 0, 0))]
    assert ch.start_workers == [(0, (0, 0, 0)), (0, (1, 0, 0)), (0, (2, 0, 0))]


def test_map_reset_discards():
    m = KeyframeManagerCore(CFG)
    m.add_keyframe(0, 0, 1.0, _at(2.5), NARROW, _depth(1.0))
    m.add_keyframe(3, 0, 1.5, _at(2.5), NARROW, _depth(7.0))
    ch = m.on_map_event(MapEvent(MapEventKind.MAP_RESET, 0, 4))
    assert ch.removed_keyframes == [0, 3] and ch.stop_workers == []
    assert ch.discard_workers == [(0, (0, 0, 0)), (0, (1, 0, 0))]
    assert len(m) == 0 and m.workers() == []
    assert m.add_keyframe(6, 0, 2.0, _at(2.5), NARROW, _depth(1.0)).start_workers == [(0, (0, 0, 0))]


def test_routing_merge():
    a = Routing(added={(0, (0, 0, 0)): [1]}, start_workers=[(0, (0, 0, 0))])
    b = Routing(added={(0, (0, 0, 0)): [2]}, removed={(0, (1, 0, 0)): [3]}, start_workers=[(0, (0, 0, 0))])
    a.merge(b)
    assert a.added == {(0, (0, 0, 0)): [1, 2]} and a.start_workers == [(0, (0, 0, 0))]
    assert a.workers() == [(0, (0, 0, 0)), (0, (1, 0, 0))] and not a.empty and Routing().empty


@pytest.mark.parametrize("placement", ["lattice", "auto"])
def test_driven_by_gt_tracker_outputs(feed, placement):
    """The gt tracker's scripted loss and loop closure, fed as the app feeds the tracker's messages.
    With ``auto`` placement map 0 ends with fewer keyframes than placement waits for: its grid is
    placed when the new map starts, so its workers exist to be stopped."""
    frames = []
    for i in range(30):
        frames.append(RGBDFrame(index=i, timestamp=float(i), rgb=np.zeros((6, 8, 3), np.uint8), depth=_depth(3.0),
                                T_world_cam=_at(2.5 + 0.3 * i)))
    tr = GtTracker(GtTrackerConfig(keyframe_every=5, keyframe_translation=0, keyframe_rotation_deg=0,
                                   drift_translation=0.2, seed=2, lose_tracking=[(10, 12)], loop_closures=[27]))
    m = KeyframeManagerCore(dataclasses.replace(CFG, placement=placement))
    assert m.config.placement_keyframes > 2
    changes, routings = [], []
    for f in frames:
        atlas_changes, routing = feed(m, tr.track(f), NARROW, f.depth, images=f.index)
        changes += [c for c in atlas_changes if c.changed]
        routings.append(routing)
    assert len(changes) == 1 and (changes[0].previous_active, changes[0].active) == (0, 1)
    assert changes[0].stop_workers == m.workers(0) and m.workers(0)
    assert m.keyframe_ids(0) == [0, 5] and m.keyframe_ids(1) == [12, 17, 22, 27]
    lc = routings[27]
    moved = set(k for ids in list(lc.updated.values()) + list(lc.added.values()) for k in ids)
    assert moved >= {12, 17, 22}
    for k, (_, T, map_id) in tr.keyframe_poses().items():
        np.testing.assert_allclose(m.keyframe(k).T_world_cam, T)
        assert m.keyframe(k).map_id == map_id and m.keyframe(k).images == k


def test_a_scripted_return_resumes_the_earlier_maps_workers(feed):
    """Loss -> map 1 -> return to map 0: map 1 is parked, map 0's workers resume, and map 0's new
    keyframes go to them; a pose update of a parked map's keyframe is applied while it is parked,
    so its workers get the new pose when they come back."""
    frames = [RGBDFrame(index=i, timestamp=float(i), rgb=np.zeros((6, 8, 3), np.uint8), depth=_depth(1.0),
                        T_world_cam=_at(1.0 + 0.1 * i)) for i in range(30)]  # all in cube (0, 0, 0)
    tr = GtTracker(GtTrackerConfig(keyframe_every=5, keyframe_translation=0, keyframe_rotation_deg=0,
                                   lose_tracking=[(8, 10), (18, 20)], returns=[(20, 0)]))
    m = KeyframeManagerCore(CFG)
    changes = []
    for f in frames[:21]:
        ch, r = feed(m, tr.track(f), NARROW, f.depth, images=f.index)
        changes += [c for c in ch if c.changed]
        if f.index == 15:  # map 0 is parked: a correction of its keyframe is kept for its return
            up = m.update_poses({5: _at(1.6)})
            assert up.updated == {(0, (0, 0, 0)): [5]} and up.start_workers == []
    assert [(c.previous_active, c.active) for c in changes] == [(0, 1), (1, 0)]
    assert changes[1].stop_workers == m.workers(1) and changes[1].start_workers == m.workers(0) == [(0, (0, 0, 0))]
    np.testing.assert_allclose(m.keyframe(5).T_world_cam, _at(1.6))
    assert r.added == {(0, (0, 0, 0)): [20]} and r.start_workers == []  # its worker exists: it resumed
    assert m.keyframes_of(0, (0, 0, 0)) == [0, 5, 20] and m.keyframe_ids(1) == [10, 15]
    with pytest.raises(ValueError, match="map 7 is unknown"):
        m.on_map_event(MapEvent(MapEventKind.MAP_RETURN, 7, 21))


def test_a_merge_reanchors_the_absorbed_map_and_revives_the_surviving_one():
    m = KeyframeManagerCore(CFG)
    m.add_keyframe(0, 0, 1.0, _at(1.0), NARROW, _depth(1.0))
    m.on_map_event(MapEvent(MapEventKind.NEW_MAP, 1, 5))
    for k, x in ((5, 1.0), (8, 1.5), (11, 2.0)):
        m.add_keyframe(k, 1, float(k), _at(x), NARROW, _depth(1.0))
    cube_before = m.cube(1, (0, 0, 0))
    grid_poses = {k: cube_before.pose_to_grid(m.keyframe(k).T_world_cam) for k in (5, 8, 11)}
    T = make_T(np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]), [0.3, 0.2, 0.0])
    res = m.merge_maps(1, 0, {k: T @ m.keyframe(k).T_world_cam for k in (5, 8, 11)})
    np.testing.assert_allclose(res.T_new_old, T, atol=1e-9)
    assert res.keyframes == 3 and res.rigid == {(1, (0, 0, 0)): True}
    assert (res.change.previous_active, res.change.active) == (1, 0)
    assert res.change.start_workers == [(0, (0, 0, 0))] and res.change.stop_workers == []
    assert m.atlas.is_active(1) and m.workers() == [(0, (0, 0, 0)), (1, (0, 0, 0))]
    cube = m.cube(1, (0, 0, 0))
    np.testing.assert_allclose(cube.T_map_grid, T @ cube_before.T_map_grid, atol=1e-12)
    # moved with their map: the same poses in the re-anchored grid frame, the same subspace
    for k, ids in res.routing.updated.items():
        for kf in ids:
            np.testing.assert_allclose(cube.pose_to_grid(m.keyframe(kf).T_world_cam), grid_poses[kf], atol=1e-9)
    assert m.keyframes_of(1, (0, 0, 0)) == [5, 8, 11] and res.routing.start_workers == []
    # new keyframes are the surviving map's
    assert m.add_keyframe(20, 0, 20.0, _at(2.0), NARROW, _depth(1.0)).added == {(0, (0, 0, 0)): [20]}
    # a keyframe that moved otherwise than its map: its network is told it was not a rigid move
    m2 = KeyframeManagerCore(CFG)
    m2.add_keyframe(0, 0, 1.0, _at(1.0), NARROW, _depth(1.0))
    m2.on_map_event(MapEvent(MapEventKind.NEW_MAP, 1, 5))
    for k, x in ((5, 1.0), (8, 1.5), (11, 2.0)):
        m2.add_keyframe(k, 1, float(k), _at(x), NARROW, _depth(1.0))
    poses = {k: T @ m2.keyframe(k).T_world_cam for k in (5, 8, 11)}
    poses[11] = poses[11] @ make_T(np.eye(3), [0.2, 0.0, 0.0])
    assert m2.merge_maps(1, 0, poses).rigid == {(1, (0, 0, 0)): False}
    with pytest.raises(ValueError, match="one map already"):
        m2.atlas.merge(1, 0)


def test_config_validation():
    assert from_dict(KeyframesConfig, {"subspace_size": 2}).subspace_size == 2.0
    for bad in ({"subspace_size": 0}, {"near": 5.0, "far": 1.0}, {"stride": 0}, {"margin": 3.0}):
        with pytest.raises(ConfigError):
            from_dict(KeyframesConfig, bad)


# five keyframes looking along +x at a surface 1 m ahead: all in cube (0, 0, 0)
FIVE_POSES = np.stack([_at(1.0 + 0.3 * i, 2.0 + 0.2 * (i % 2), 2.5 - 0.1 * i) for i in range(5)])


def _five_keyframes(**cfg) -> KeyframeManagerCore:
    """A manager (``CFG`` with ``cfg``) holding the keyframes of ``FIVE_POSES``, in one cube."""
    m = KeyframeManagerCore(dataclasses.replace(CFG, **cfg))
    for i, T in enumerate(FIVE_POSES):
        m.add_keyframe(i, 0, float(i), T, NARROW, _depth(1.0))
    assert m.workers() == [(0, (0, 0, 0))]
    return m


def test_a_pose_update_that_moves_a_cubes_keyframes_together_moves_the_cube():
    """A loop closure bends a drifted stretch back: a cube whose keyframes all moved by one rigid
    motion moves with them, so in its grid frame (its network's) they did not move; a cube whose
    keyframes moved apart, or barely, stays where it is."""
    from scipy.spatial.transform import Rotation

    wk, poses, core = (0, (0, 0, 0)), FIVE_POSES, _five_keyframes

    T = make_T(Rotation.from_euler("z", 0.6, degrees=True).as_matrix(), [0.02, -0.01, 0.015])
    m = core()
    before = m.cube(*wk)
    r = m.update_poses({i: T @ P for i, P in enumerate(poses)})
    assert list(r.reanchored) == [wk] and r.updated == {wk: [0, 1, 2, 3, 4]}
    np.testing.assert_allclose(r.reanchored[wk], T, atol=1e-9)
    after = m.cube(*wk)
    np.testing.assert_allclose(after.center, before.center)
    for P in poses:  # the worker is sent the same grid-frame poses: its network need not move
        np.testing.assert_allclose(after.pose_to_grid(T @ P), before.pose_to_grid(P), atol=1e-9)

    # two of the five moved by 5 cm, three stayed (where a loop closes): no one motion explains it
    m = core()
    moved = {i: make_T(R_LOOK_X, poses[i][:3, 3] + [0.0, 0.05, 0.0]) for i in (3, 4)}
    r = m.update_poses(moved)
    assert not r.reanchored and r.updated == {wk: [3, 4]}
    np.testing.assert_allclose(m.cube(*wk).T_map_grid, before.T_map_grid)
    # a rigid move of 5 mm (local bundle adjustment): below keyframes.reanchor_min_move_m
    small = make_T(np.eye(3), [0.005, 0.0, 0.0])
    assert not core().update_poses({i: small @ P for i, P in enumerate(poses)}).reanchored
    # turned off, and a bad setting
    assert not core(reanchor_max_residual=0.0).update_poses({i: T @ P for i, P in enumerate(poses)}).reanchored
    with pytest.raises(ConfigError, match="reanchor_min_move_m"):
        KeyframesConfig(reanchor_min_move_m=-1.0)
    # a bad pose anywhere in the message: nothing is applied, no cube moves
    m = core()
    with pytest.raises(DatasetError, match="keyframe 4"):
        m.update_poses({**{i: T @ P for i, P in enumerate(poses[:4])}, 4: np.ones((4, 4))})
    np.testing.assert_allclose(m.cube(*wk).T_map_grid, before.T_map_grid)
    np.testing.assert_allclose(m.keyframe(0).T_world_cam, poses[0])


def test_keyframes_that_a_pose_update_moves_in_their_cubes_frame_are_moved():
    """``Routing.moved``: the keyframes whose seen surface moved by ``relearn_min_move_m`` or more
    in the grid frame of their cube (what its network learnt from them is off by that much); a
    cube re-anchored with its keyframes has none (they did not move in its frame)."""
    from scipy.spatial.transform import Rotation

    wk, poses, core = (0, (0, 0, 0)), FIVE_POSES, _five_keyframes

    # where a loop closes: the last two moved by 3 cm and 2 cm, the first three by 1 mm
    upd = {i: make_T(R_LOOK_X, poses[i][:3, 3] + [0.0, d, 0.0]) for i, d in enumerate([0.001] * 3 + [0.03, 0.02])}
    r = core().update_poses(upd)
    assert not r.reanchored and r.updated == {wk: [0, 1, 2, 3, 4]} and r.moved == {wk: [3, 4]}
    # a rotation of 1 deg about the camera centre moves a surface 1 m ahead by 1.7 cm: moved
    turn = {0: poses[0] @ make_T(Rotation.from_euler("y", 1.0, degrees=True).as_matrix(), [0.0, 0.0, 0.0])}
    assert core().update_poses(turn).moved == {wk: [0]}
    assert core(relearn_min_move_m=0.02).update_poses(turn).moved == {}
    # all five moved together: the cube moves with them, none moved in its frame
    T = make_T(Rotation.from_euler("z", 0.6, degrees=True).as_matrix(), [0.02, -0.01, 0.015])
    r = core().update_poses({i: T @ P for i, P in enumerate(poses)})
    assert list(r.reanchored) == [wk] and r.moved == {}
    # ... unless re-anchoring is off: then all five moved in it
    assert core(reanchor_max_residual=0.0).update_poses({i: T @ P for i, P in enumerate(poses)}).moved == {
        wk: [0, 1, 2, 3, 4]}
    assert core(relearn_min_move_m=0.0).update_poses(upd).moved == {}
    with pytest.raises(ConfigError, match="relearn_min_move_m"):
        KeyframesConfig(relearn_min_move_m=-0.01)
