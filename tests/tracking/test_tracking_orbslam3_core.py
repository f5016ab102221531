"""The orbslam3 bookkeeping on a recorded binding run (no binding needed).

Fixture ``data/orbslam3_kitchen_steps.npz``: what ``orbslam3-python`` 2.0.0 reported (state, frame
pose, active-map keyframe list; no pixels) on the 7-Scenes redkitchen frames 0-129, then 95 blank
frames (tracking lost for > 3 s with 18 keyframes: ORB-SLAM3 starts a new map), frames 200-239,
10 blank frames (lost with 6 keyframes: the map is reset), frames 260-299; timestamps k / 30.
Recorded with ``OrbSlam3Tracker(..., record=True)`` and ``save_steps(path, tracker.steps)``.

Fixture ``data/orbslam3_room0_loss_steps.npz``: the same binding on ``synthetic/room0_loss`` (400
frames, frames 80-179 covered: a blank image and no depth while the camera goes on along its
orbit), with its loop-closing announcements counted: ORB-SLAM3 lost track at frame 80, started map
1 at frame 180 (the first frame after the cover, on ground map 0 did not see), announced
"*Merge detected" when the orbit came back over map 0's ground at frame 306 and welded map 1 into
map 0 (keeping map 0's frame).

Fixture ``data/orbslam3_room0_mono_loop_steps.npz``: the same binding, monocular, on the whole
``synthetic/room0`` (300 frames, one lap and a quarter; fed every 0.1 s as the app's lossless mode
paces it, with the announcements counted): "*Loop detected" at frame 226, where the keyframes were
0.9 cm from the reference (Sim(3) ATE); ORB-SLAM3's Sim(3) correction and global BA left them 5.1 cm off.
"""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import pytest

from semslam.geometry import invert_T, make_T
from semslam.tracking.base import MapEventKind, TrackState
from semslam.tracking.orbslam3_core import BindingStep, CoreParams, OrbSlam3Core, load_steps, save_steps

FIXTURE = Path(__file__).parent / "data" / "orbslam3_kitchen_steps.npz"
LOSS_FIXTURE = Path(__file__).parent / "data" / "orbslam3_room0_loss_steps.npz"
MONO_LOOP_FIXTURE = Path(__file__).parent / "data" / "orbslam3_room0_mono_loop_steps.npz"


@pytest.fixture(scope="module")
def steps():
    return load_steps(FIXTURE)


def _run(steps, params=None):
    core = OrbSlam3Core(params)
    return core, [core.step(s) for s in steps]


def test_fixture_round_trip(steps, tmp_path):
    save_steps(tmp_path / "again.npz", steps)
    again = load_steps(tmp_path / "again.npz")
    assert len(again) == len(steps) == 315
    for a, b in zip(steps, again):
        assert a.state == b.state and len(a.keyframes) == len(b.keyframes)
        for (ta, Ta), (tb, Tb) in zip(a.keyframes, b.keyframes):
            assert ta == tb
            np.testing.assert_allclose(Ta, Tb, atol=1e-6)


def test_keyframes_match_frames(steps):
    core, outs = _run(steps)
    kf_outs = [o for o in outs if o.is_keyframe]
    assert kf_outs[0].frame_index == 0 and kf_outs[0].keyframe_id == 0
    # every keyframe id is a frame whose timestamp the binding listed, reported a frame or so late
    listed = {round(t * 30) for s in steps for t, _ in s.keyframes}
    assert {o.keyframe_id for o in kf_outs} == listed
    lags = [o.frame_index - o.keyframe_id for o in kf_outs]
    assert min(lags) >= 0 and max(lags) <= 3 and lags.count(1) > len(lags) // 2
    assert len(kf_outs) == len(set(o.keyframe_id for o in kf_outs))


def test_map_events(steps):
    core, outs = _run(steps)
    events = [(o.frame_index, e) for o in outs for e in o.events]
    kinds = [e.kind for _, e in events]
    assert kinds == [MapEventKind.NEW_MAP, MapEventKind.MAP_RESET]
    (f_new, new), (f_reset, reset) = events
    assert new.map_id == 1 and 225 <= f_new <= 227  # first frame back after the long blank run
    assert reset.map_id == 1 and f_reset > 265
    removed = next(o.removed_keyframes for o in outs if o.frame_index == f_reset)
    map1_kfs = {o.keyframe_id for o in outs if o.is_keyframe and f_new <= o.frame_index < f_reset}
    assert set(removed) == map1_kfs and len(removed) == 6
    assert [o.map_id for o in outs] == sorted(o.map_id for o in outs)
    kp = core.keyframe_poses()
    assert {m for _, _, m in kp.values()} == {0, 1}
    assert not set(removed) & set(kp)
    assert sum(1 for _, _, m in kp.values() if m == 0) == 18


def test_lost_frames_have_no_pose(steps):
    _, outs = _run(steps)
    for s, o in zip(steps, outs):
        assert (o.T_world_cam is not None) == (s.state == TrackState.OK and s.T_cam_world is not None)
        if o.T_world_cam is not None:
            np.testing.assert_allclose(o.T_world_cam, invert_T(s.T_cam_world), atol=1e-9)
            assert o.T_world_cam.dtype == np.float64


def test_pose_updates_follow_binding(steps):
    core, outs = _run(steps)
    n_updates = sum(len(o.pose_updates) for o in outs)
    assert n_updates > 50  # local BA keeps refining keyframes
    born = set()
    for s, o in zip(steps, outs):
        listed = {round(t * 30): T for t, T in s.keyframes}
        if o.keyframe_id is not None:
            born.add(o.keyframe_id)
        for k, T in o.pose_updates.items():
            assert k in born and k != o.keyframe_id
            np.testing.assert_array_equal(T, listed[k])
    # the final keyframe poses are the last listed ones of each map
    last_map0 = max(i for i, s in enumerate(steps) if any(t == 0.0 for t, _ in s.keyframes))
    last0 = {round(t * 30): T for t, T in steps[last_map0].keyframes}
    for k, (t, T, m) in core.keyframe_poses().items():
        if m == 0:
            np.testing.assert_allclose(T, last0[k])
    # a coarser threshold reports fewer, never more
    _, coarse = _run(steps, CoreParams(pose_update_translation=5e-3, pose_update_rotation_deg=0.5))
    assert sum(len(o.pose_updates) for o in coarse) < n_updates


def test_trajectory_composition(steps):
    core, outs = _run(steps)
    traj = core.trajectory()
    tracked = [o for o in outs if o.tracked]
    reset_map = next(o.frame_index for o in outs for e in o.events if e.kind == MapEventKind.MAP_RESET)
    new_map = next(o.frame_index for o in outs for e in o.events if e.kind == MapEventKind.NEW_MAP)
    # frames of the discarded map leave the trajectory; the others stay, in order, with their map id
    kept = [o for o in tracked if not (new_map <= o.frame_index < reset_map and o.map_id == 1)]
    assert len(traj) == len(kept)
    assert [t for t, _, _ in traj] == [o.timestamp for o in kept]
    assert [m for _, _, m in traj] == [o.map_id for o in kept]
    # BA moved the keyframes, so final poses differ a little from the online ones
    diffs = np.array([np.linalg.norm(T[:3, 3] - o.T_world_cam[:3, 3]) for (_, T, _), o in zip(traj, kept)])
    assert diffs.max() < 0.05 and diffs.max() > 1e-4
    assert diffs[0] == pytest.approx(0.0, abs=1e-9)  # frame 0 is the fixed origin keyframe


def _with_correction(steps, at: int, shift: np.ndarray, first_kf_time: float):
    """Copy of ``steps`` where, from step ``at`` on, keyframes after ``first_kf_time`` are moved by
    ``shift`` in the world (as a loop correction would)."""
    out = copy.deepcopy(steps)
    C = make_T(np.eye(3), shift)
    for s in out[at:]:
        if s.state == TrackState.OK and s.frame_index < 130:
            s.keyframes = [(t, C @ T if t > first_kf_time else T) for t, T in s.keyframes]
            if s.T_cam_world is not None:
                s.T_cam_world = invert_T(C @ invert_T(s.T_cam_world))
    return out


def test_loop_closure_detected_once(steps):
    corrected = _with_correction(steps, 100, np.array([0.05, 0.0, -0.03]), first_kf_time=1.0)
    core, outs = _run(corrected)
    loops = [(o, e) for o in outs for e in o.events if e.kind == MapEventKind.LOOP_CLOSURE]
    assert len(loops) == 1 and core.loop_closures == 1
    o, e = loops[0]
    assert o.frame_index == 100
    moved = [k for k in o.pose_updates if k > 30]
    assert len(moved) >= 5 and f"moved {len(o.pose_updates)} keyframes" in e.detail
    # the unmodified run has no loop closure
    assert _run(steps)[0].loop_closures == 0


def test_culled_keyframe(steps):
    culled = copy.deepcopy(steps)
    victim_t = 26 / 30.0
    for s in culled[60:130]:
        s.keyframes = [(t, T) for t, T in s.keyframes if abs(t - victim_t) > 1e-6]
    core, outs = _run(culled)
    removed = [(o.frame_index, k) for o in outs for k in o.removed_keyframes]
    assert (60, 26) in removed
    assert 26 not in core.keyframe_poses()
    # frames that referred to keyframe 26 are still in the trajectory
    assert any(abs(t - 27 / 30.0) < 1e-9 for t, _, _ in core.trajectory())


def test_keyframe_culled_as_a_nearer_one_is_born():
    """ORB-SLAM3 may cull a keyframe in the very snapshot that lists a new one nearer to it in
    frame index (seen monocular on room0: a KeyError ended the run): the culled keyframe's stand-in
    parent is then the nearest keyframe already known, and its final pose is unchanged."""
    T = {k: make_T(np.eye(3), np.array([0.1 * k, 0.0, 0.0])) for k in range(12)}
    core = OrbSlam3Core()
    core.step(_step(0, {0: T[0]}, invert_T(T[0])))
    for i in range(1, 10):
        core.step(_step(i, {0: T[0], 5: T[5]} if i >= 5 else {0: T[0]}, invert_T(T[i])))
    # frame 10: keyframe 5 is culled while keyframe 9 (nearer to 5 than 0 is) appears
    out = core.step(_step(10, {0: T[0], 9: T[9]}, invert_T(T[10])))
    assert out.removed_keyframes == [5] and out.keyframe_id == 9
    np.testing.assert_allclose(core.keyframe_pose(5), T[5], atol=1e-12)
    traj = {round(t * 30): P for t, P, _ in core.trajectory()}
    np.testing.assert_allclose(traj[7], T[7], atol=1e-12)


def test_timestamps_must_increase(steps):
    core = OrbSlam3Core()
    core.step(steps[0])
    with pytest.raises(ValueError, match="not after"):
        core.step(BindingStep(1, steps[0].timestamp, TrackState.OK, None, []))


def test_loop_closure_from_binding_signal(steps):
    corrected = _with_correction(steps, 100, np.array([0.05, 0.0, -0.03]), first_kf_time=1.0)
    for s in corrected:
        s.loop_signals = 0
    corrected[97].loop_signals = 1  # ORB-SLAM3 announced the loop; the correction lands at step 100
    core, outs = _run(corrected)
    loops = [(o.frame_index, e) for o in outs for e in o.events if e.kind == MapEventKind.LOOP_CLOSURE]
    assert [f for f, _ in loops] == [100] and core.loop_closures == 1
    # with signals listened to, a big move that ORB-SLAM3 did not announce is no loop closure
    for s in corrected:
        s.loop_signals = 0
    assert _run(corrected)[0].loop_closures == 0


def test_signal_without_correction_still_reported(steps):
    quiet = copy.deepcopy(steps[:130])
    for s in quiet:
        s.loop_signals = 0
    quiet[20].loop_signals = 2
    core, outs = _run(quiet, CoreParams(loop_cooldown_frames=30))
    # reported with the first batch of >= 5 keyframe updates after the signal, or 30 frames later
    expected = next((o.frame_index for o in outs[20:] if len(o.pose_updates) >= 5), None)
    expected = 50 if expected is None or expected > 50 else expected
    assert [o.frame_index for o in outs for e in o.events if e.kind == MapEventKind.LOOP_CLOSURE] == [expected]


def test_refresh_after_the_last_frame_lands_a_late_loop_correction(steps):
    """ORB-SLAM3 often closes the loop in the last frames: the correction arrives after the stream."""
    head = copy.deepcopy(steps[:120])
    for s in head:
        s.loop_signals = 0
    head[-1].loop_signals = 1  # announced at the last frame, nothing moved yet
    core, outs = _run(head)
    assert core.loop_closures == 0
    traj_before = {t: T for t, T, _ in core.trajectory()}
    C = make_T(np.eye(3), np.array([0.04, 0.0, 0.02]))
    last_kfs = [(t, C @ T if t > 1.0 else T) for t, T in head[-1].keyframes]
    moved_ids = {round(t * 30) for t, _ in head[-1].keyframes if t > 1.0}
    # a snapshot with no change says nothing; the corrected one carries the updates and the loop
    assert core.refresh(head[-1].keyframes, 0).pose_updates == {}
    out = core.refresh(last_kfs, 0)
    assert out.frame_index == head[-1].frame_index and out.T_world_cam is None and not out.is_keyframe
    assert set(out.pose_updates) == moved_ids and len(moved_ids) >= 5
    assert [e.kind for e in out.events] == [MapEventKind.LOOP_CLOSURE] and core.loop_closures == 1
    # the frames after the first corrected keyframe follow the correction; none was added
    traj_after = core.trajectory()
    assert len(traj_after) == len(traj_before)
    late = [(T, traj_before[t]) for t, T, _ in traj_after if t > 2.0]
    assert late and all(np.allclose(T[:3, 3] - B[:3, 3], C[:3, 3], atol=1e-6) for T, B in late)


def test_final_refresh_reports_an_announced_loop_whose_correction_never_showed(steps):
    head = copy.deepcopy(steps[:120])
    for s in head:
        s.loop_signals = 0
    core, _ = _run(head)
    assert core.refresh(head[-1].keyframes, 1).events == []  # announced: waits for the correction
    out = core.refresh(head[-1].keyframes, 0, final=True)
    assert [e.kind for e in out.events] == [MapEventKind.LOOP_CLOSURE]
    assert OrbSlam3Core().refresh([], 0) is None  # before any frame


def test_a_revisit_announced_twice_is_one_loop_closure(steps):
    corrected = _with_correction(steps, 100, np.array([0.05, 0.0, -0.03]), first_kf_time=1.0)
    for s in corrected:
        s.loop_signals = 0
    corrected[97].loop_signals = 1
    corrected[110].loop_signals = 1  # ORB-SLAM3 matched the same place again from a later keyframe
    core, outs = _run(corrected[:150], CoreParams(loop_cooldown_frames=30))
    assert core.loop_closures == 1
    corrected[140].loop_signals = 1  # past the cooldown: a new loop, reported 30 frames later at the latest
    core, outs = _run(corrected[:175], CoreParams(loop_cooldown_frames=30))
    assert core.loop_closures == 2


def _merge_of_the_recording(steps, absorbed: str):
    """The recording up to map 1's reset, then ORB-SLAM3 welding map 1 and map 0: the active list
    holds both maps' keyframes, ``absorbed`` ('new': map 1's moved by ``T`` into map 0's frame, as
    ORB-SLAM3 keeps the older map; 'old': map 0's moved into map 1's). Returns (steps, T, cut)."""
    core, outs = _run(steps)
    f_new, f_reset = [o.frame_index for o in outs for e in o.events]
    idx = {s.frame_index: i for i, s in enumerate(steps)}
    cut = idx[f_reset]
    map0 = next(s.keyframes for s in reversed(steps[:idx[f_new]]) if s.keyframes)  # map 0 as last listed
    last1 = next(s for s in reversed(steps[:cut]) if s.keyframes and s.T_cam_world is not None)
    map1 = last1.keyframes
    assert len(map0) == 18 and len(map1) == 6
    Rz = np.array([[np.cos(0.5), -np.sin(0.5), 0.0], [np.sin(0.5), np.cos(0.5), 0.0], [0.0, 0.0, 1.0]])
    T = make_T(Rz, [0.4, -0.2, 0.1])
    if absorbed == "new":
        listed = list(map0) + [(t, T @ P) for t, P in map1]
        T_cw = invert_T(T @ invert_T(last1.T_cam_world))
    else:
        listed = [(t, invert_T(T) @ P) for t, P in map0] + list(map1)
        T_cw = last1.T_cam_world
    tail = [BindingStep(s.frame_index, s.timestamp, TrackState.OK, T_cw, listed, 1 if i == 0 else 0)
            for i, s in enumerate(steps[cut:cut + 4])]
    return list(steps[:cut]) + tail, T, cut


def test_a_merge_welds_the_new_map_into_the_old_one(steps):
    merged, T, cut = _merge_of_the_recording(steps, absorbed="new")
    core, outs = _run(merged)
    events = [(o.frame_index, e) for o in outs for e in o.events]
    assert [e.kind for _, e in events] == [MapEventKind.NEW_MAP, MapEventKind.MAP_MERGE]
    f, ev = events[1]
    assert f == merged[cut].frame_index and (ev.map_id, ev.from_map) == (0, 1)
    assert ev.detail == "map 1 merged into map 0: 6 keyframes moved"
    out = outs[cut]
    map1 = {k for o in outs[:cut] if o.is_keyframe and o.map_id == 1 for k in [o.keyframe_id]}
    assert set(out.pose_updates) == map1 and out.map_id == 0 and core.loop_closures == 0
    before = {k: T for k, (_, T, _) in _run(merged[:cut])[0].keyframe_poses().items()}
    for k in map1:  # the absorbed keyframes now sit in map 0's frame
        np.testing.assert_allclose(out.pose_updates[k], T @ before[k], atol=1e-5)
    assert all(o.map_id == 0 for o in outs[cut:])
    # one map in one frame: every keyframe and frame of map 1 belongs to map 0, moved by T
    assert {m for _, _, m in core.keyframe_poses().values()} == {0}
    final = core.trajectory()
    assert {m for _, _, m in final} == {0}
    head = {round(t, 6): P for t, P, m in _run(merged[:cut])[0].trajectory() if m == 1}
    moved = [(T @ head[round(t, 6)], P) for t, P, _ in final if round(t, 6) in head]
    assert len(moved) > 10
    for a, b in moved:
        np.testing.assert_allclose(a, b, atol=1e-6)


def test_a_merge_can_keep_the_active_maps_frame(steps):
    merged, T, cut = _merge_of_the_recording(steps, absorbed="old")
    core, outs = _run(merged)
    ev = [e for o in outs for e in o.events][-1]
    assert ev.kind is MapEventKind.MAP_MERGE and (ev.map_id, ev.from_map) == (1, 0)
    assert ev.detail == "map 0 merged into map 1: 18 keyframes moved"
    assert {m for _, _, m in core.keyframe_poses().values()} == {1} and core.map_of(0) == 1
    # a later new map is map 2, not an id already used
    assert core.map_of(2) == 2 and core._next_map == 2


def test_a_real_merge_after_a_tracking_loss():
    """ORB-SLAM3's own merge on synthetic/room0_loss: lost during the cover, a new map after it,
    then its keyframes listed in map 0 in map 0's frame: one map, in the reference's shape."""
    from semslam.data.synthetic import SyntheticScene
    from semslam.eval.trajectory import Trajectory, ate, from_tracker

    steps = load_steps(LOSS_FIXTURE)
    assert len(steps) == 400
    core, outs = _run(steps)
    states = [s.state for s in steps]
    assert all(st == TrackState.OK for st in states[:80]) and all(st == TrackState.OK for st in states[180:])
    assert all(st != TrackState.OK for st in states[80:180])  # relocalising, then lost: no pose while covered
    assert all(o.T_world_cam is None for o in outs[80:180])
    events = [(o.frame_index, e) for o in outs for e in o.events]
    assert [e.kind for _, e in events] == [MapEventKind.NEW_MAP, MapEventKind.MAP_MERGE]
    (f_new, new), (f_merge, merge) = events
    assert f_new == 180 and new.map_id == 1
    # the merge lands when the orbit comes back over its start (frame 307), map 0 keeps its frame
    assert 307 <= f_merge < 340 and (merge.map_id, merge.from_map) == (0, 1)
    map1 = {o.keyframe_id for o in outs if o.is_keyframe and o.map_id == 1}
    kept = map1 - {k for o in outs[:f_merge + 1] for k in o.removed_keyframes}  # less those ORB-SLAM3 culled
    assert len(kept) >= 12 and merge.detail == f"map 1 merged into map 0: {len(kept)} keyframes moved"
    assert kept <= set(outs[f_merge].pose_updates)
    assert core.loop_closures == 0  # its "*Merge detected" is the merge, not a loop closure
    assert [o.map_id for o in outs[f_new:f_merge]] == [1] * (f_merge - f_new)
    assert all(o.map_id == 0 for o in outs[f_merge:])
    # one map in one frame at the end: every keyframe and tracked frame is map 0's
    assert {m for _, _, m in core.keyframe_poses().values()} == {0}
    traj = core.trajectory()
    assert len(traj) == 300 and {m for _, _, m in traj} == {0}
    poses = SyntheticScene("room0_loss").poses()
    ref = Trajectory(np.arange(400) / 30.0, poses)
    assert ate(ref, from_tracker(traj)).stats.rmse < 0.02
    # before the merge the two maps' frames differ by metres: one alignment cannot fit both
    before, _ = _run(steps[:f_merge])
    assert ate(ref, from_tracker(before.trajectory())).stats.rmse > 0.2


def test_frames_localised_afterwards_join_the_trajectory_and_follow_their_keyframe():
    """A monocular start: frames 0-2 untracked, frame 3 the first tracked one (ORB-SLAM3 lists
    keyframes 0 and 3). Frames 0-2 given poses afterwards are in the trajectory, in time order,
    and move with keyframe 0 when a bundle adjustment moves it."""
    def T_at(i):
        return make_T(np.eye(3), np.array([0.1 * i, 0.0, 0.0]))

    core = OrbSlam3Core()
    for i in range(3):
        core.step(BindingStep(i, i / 30, TrackState.NOT_INITIALIZED, None, [], None))
    kfs = [(0.0, T_at(0)), (3 / 30, T_at(3))]
    for i in (3, 4):
        core.step(BindingStep(i, i / 30, TrackState.OK, invert_T(T_at(i)), kfs, None))
    assert [round(t * 30) for t, _, _ in core.trajectory()] == [3, 4]
    for i in (2, 0, 1):
        core.add_localized(i, i / 30, T_at(i))
    traj = core.trajectory()
    assert [round(t * 30) for t, _, _ in traj] == [0, 1, 2, 3, 4]
    for (t, T, m), i in zip(traj, range(5)):
        np.testing.assert_allclose(T, T_at(i), atol=1e-12)
        assert m == 0
    # a BA moves keyframe 0 by 5 cm (and keyframe 3 with it): the localised frames follow it
    shift = make_T(np.eye(3), np.array([0.0, 0.05, 0.0]))
    core.refresh([(t, shift @ T) for t, T in kfs])
    for (t, T, _), i in zip(core.trajectory()[:3], range(3)):
        np.testing.assert_allclose(T, shift @ T_at(i), atol=1e-12)
    with pytest.raises(ValueError, match="frame 3: not a fed frame without a pose"):
        core.add_localized(3, 0.1, T_at(3))
    with pytest.raises(ValueError, match="frame 9"):
        core.add_localized(9, 0.3, T_at(9))


def _sim3_rmse(entries, reference):
    """Sim(3)-aligned RMSE (m) of ``[(timestamp, T_world_cam, map), ...]`` against ``reference (N, 4, 4)``
    (frame k at k / 30 s)."""
    from semslam.eval.trajectory import umeyama

    idx = np.array([round(t * 30) for t, _, _ in entries])
    P = np.stack([T[:3, 3] for _, T, _ in entries])
    G = reference[idx, :3, 3]
    a = umeyama(P, G, with_scale=True)
    return float(np.sqrt(np.mean(np.sum((a.apply_points(P) - G) ** 2, axis=1))))


def test_rejected_loop_correction_keeps_the_map_before_it():
    """Monocular ORB-SLAM3's loop correction on synthetic/room0 (recorded): applied, the trajectory
    is over 4 cm off; rejected, the keyframes keep their poses from before the announcement and the
    later ones follow them, under 2 cm (measured 5.1 against 1.4 cm). Both report the loop."""
    from semslam.data.synthetic import SyntheticScene

    steps = load_steps(MONO_LOOP_FIXTURE)
    reference = SyntheticScene("room0").poses()
    signal = next(i for i, s in enumerate(steps) if s.loop_signals)
    results = {}
    for reject in (False, True):
        core, outs = _run(steps, CoreParams(reject_loop_corrections=reject))
        core.refresh(steps[-1].keyframes, 0, final=True)
        loops = [(o.frame_index, e) for o in outs for e in o.events if e.kind == MapEventKind.LOOP_CLOSURE]
        assert len(loops) == 1 and core.loop_closures == 1
        if reject:  # reported at the announcement itself: no correction is waited for
            assert loops[0][0] == steps[signal].frame_index and "rejected" in loops[0][1].detail
        results[reject] = (core, _sim3_rmse(core.trajectory(), reference))
    assert results[False][1] > 0.04, results[False][1]
    assert results[True][1] < 0.02, results[True][1]
    # the keyframes known before the announcement kept their poses of two snapshots before it
    core = results[True][0]
    before = {round(t * 30): T for t, T in steps[signal - 2].keyframes}
    kept = core.keyframe_poses()
    common = [k for k in before if k in kept and k in {round(t * 30) for t, _ in steps[signal - 1].keyframes}]
    assert len(common) > 50
    for k in common:
        np.testing.assert_allclose(kept[k][1], before[k], atol=1e-9)


def _step(i, kfs, T_cam_world=None, signals=0):
    return BindingStep(i, i / 30.0, TrackState.OK, T_cam_world, [(k / 30.0, T) for k, T in kfs.items()], signals)


def test_rejected_correction_carries_later_poses_by_the_nearest_kept_keyframe():
    """A correction that moves the whole map rigidly by ``W`` (and everything tracked after it):
    rejected, every pose comes out as before it, the keyframes' and the frames' alike; applied, they
    are ``W`` off. The snapshot that announces it may already hold its start: that one is skipped."""
    true = {k: make_T(np.eye(3), np.array([0.1 * k, 0.0, 0.0])) for k in range(8)}
    W = make_T(np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]), np.array([0.3, -0.2, 0.1]))
    for reject in (False, True):
        core = OrbSlam3Core(CoreParams(reject_loop_corrections=reject))
        for i in range(5):  # keyframes 0..4, one a frame, each listed from its own frame on
            core.step(_step(i, {k: true[k] for k in range(i + 1)}, invert_T(true[i])))
        # frame 5: the correction has started landing (keyframe 4 moved) but is not yet announced
        warped_4 = {k: (W @ true[k] if k == 4 else true[k]) for k in range(5)}
        core.step(_step(5, warped_4, invert_T(true[4])))
        # frame 6: announced, the whole map moved; frames 6-7 are tracked and keyframed in the moved map
        core.step(_step(6, {k: W @ true[k] for k in range(5)}, invert_T(W @ true[5]), signals=1))
        out = core.step(_step(7, {k: W @ true[k] for k in range(8) if k != 5 and k != 6},
                              invert_T(W @ true[7])))
        want = np.eye(4) if reject else W
        np.testing.assert_allclose(out.T_world_cam, want @ true[7], atol=1e-9)
        kp = core.keyframe_poses()
        for k in (0, 3, 4, 7):
            np.testing.assert_allclose(kp[k][1], want @ true[k], atol=1e-9)
        traj = {round(t * 30): T for t, T, _ in core.trajectory()}
        np.testing.assert_allclose(traj[6], want @ true[5], atol=1e-9)
