"""Pure orchestration pieces, driven without processes: supervisor, worker schedule, training cap,
run-folder writers, mesh merging and held-out compositing."""

from __future__ import annotations

import json

import numpy as np
import pytest

from semslam.eval.heldout import clip_to_cube, composite_nearest, heldout_indices
from semslam.eval.trajectory import read_tum
from semslam.geometry import T_from_tum
from semslam.keyframes.grid import backfill_budget, budget_split, final_split
from semslam.mapping.worker_core import StreamGate, TurnTable, WorkerSchedule
from semslam_app import runfolder
from semslam_app.supervisor import Action, Supervisor, mapper_role, parse_mapper_role


def test_supervisor_restarts_mapper_and_fails_on_critical():
    sup = Supervisor(heartbeat_timeout_s=5.0, max_restarts=1)
    role = mapper_role(0, "1_0_0")
    assert parse_mapper_role(role) == (0, "1_0_0")
    for r, pid in (("source", 10), ("tracker", 11), ("viewer", 12), (role, 13)):
        sup.started(r, pid, now=0.0)
    assert sup.pids() == {"source": 10, "tracker": 11, "viewer": 12, role: 13}
    d = sup.exited(role, -9, stopping=False)
    assert d.action is Action.RESTART and d.message.startswith(f"restart {role}")
    sup.started(role, 14, now=1.0)
    assert sup.pids()[role] == 14 and sup.restart_count == 1
    # a second death is beyond max_restarts
    assert sup.exited(role, -9, stopping=False).action is Action.FATAL
    assert sup.exited("viewer", 1, stopping=False).action is Action.NOTHING
    assert sup.exited("tracker", -15, stopping=False).action is Action.FATAL
    assert "viewer" not in sup.pids()


def test_a_parked_worker_is_not_restarted_and_comes_back_when_asked_for():
    sup = Supervisor(heartbeat_timeout_s=5.0, max_restarts=1)
    role = mapper_role(0, "0_0_0")
    assert sup.revive(role).action is Action.START  # never started: its first start
    sup.started(role, 20, now=0.0)
    assert sup.revive(role).action is Action.NOTHING  # running: a repeated request
    sup.park(role)
    # asked for again while it still saves its state: it starts once it exited
    assert sup.revive(role).action is Action.WAIT
    d = sup.exited(role, -9, stopping=False)  # SIGKILL while parked: no restart, no restart counted
    assert d.action is Action.NOTHING and "non-active" in d.message and sup.restart_count == 0
    d = sup.revive(role)
    assert d.action is Action.START and "revive" in d.message and "signal 9" in d.message
    sup.started(role, 21, now=1.0)
    rec = sup.records[role]
    assert not rec.parked and rec.alive and sup.pids()[role] == 21
    # revived, it is an ordinary worker again: a crash restarts it
    assert sup.exited(role, -9, stopping=False).action is Action.RESTART
    sup.started(role, 22, now=2.0)
    sup.park(role)
    assert sup.exited(role, 0, stopping=False).message.endswith("exited (its map is non-active)")
    assert "revive" in sup.revive(role).message and "died" not in sup.revive(role).message


def test_supervisor_silence_and_stop_order():
    sup = Supervisor(heartbeat_timeout_s=5.0, max_restarts=3, startup_grace_s=30.0)
    for r in ("viewer", "source", "mapper/0/0_0_0", "tracker", "keyframes"):
        sup.started(r, 1, now=0.0)
    for r in ("viewer", "mapper/0/0_0_0", "tracker", "keyframes"):
        sup.heartbeat(r, 1.0)
    # the source has not finished its setup yet: within its start-up grace it is not silent
    assert set(sup.silent(9.0)) == {"viewer", "mapper/0/0_0_0", "tracker", "keyframes"}
    assert "source" in sup.silent(31.0)
    sup.mark_done("tracker")
    assert "tracker" not in sup.silent(9.0)
    assert sup.stop_groups() == [["mapper/0/0_0_0"], ["keyframes"], ["tracker"], ["source"], ["viewer"]]
    # anything exiting while stopping is fine, done + exit 0 is fine
    assert sup.exited("source", -15, stopping=True).action is Action.NOTHING
    assert sup.exited("tracker", 0, stopping=False).action is Action.NOTHING


def _sched(realtime=False, idle=False):
    return WorkerSchedule(realtime=realtime, checkpoint_every_s=5, preview_every_s=2, mesh_every_s=3,
                          idle_training=idle, now=0.0)


def test_worker_schedule_lossless_budget_and_acks():
    s = _sched()
    assert s.iterations_allowed(4) == 0  # no keyframe yet
    assert s.on_keyframe(7, is_new=True, added=True, iterations=10) == []
    assert s.iterations_allowed(4) == 4 and s.owed == 10
    assert s.ran(4) == []
    assert s.ran(6) == [7]
    assert s.iterations_allowed(4) == 0  # budget spent, no idle training: wait for the next keyframe
    assert s.on_keyframe(7, is_new=False, added=False, iterations=10) == [7]  # sent again: ack at once
    assert s.on_keyframe(9, is_new=True, added=True, iterations=0) == [9]  # owes nothing: ack at once
    s.on_keyframe(8, is_new=True, added=True, iterations=3)
    s.park()  # not its turn: nothing is waived
    assert s.iterations_allowed(4) == 0 and s.owed == 3
    s.finish(5)
    assert s.finishing and not s.finished and s.owed == 8
    assert s.iterations_allowed(10) == 0  # parked, even when finishing
    s.unpark()
    assert s.iterations_allowed(10) == 3  # the owed keyframe first
    assert s.ran(3) == [8]
    assert s.iterations_allowed(10) == 5
    s.ran(5)
    assert s.finished and s.iterations == 18


def test_a_moved_keyframe_is_owed_its_budget_again():
    s = _sched()
    s.on_keyframe(1, is_new=True, added=True, iterations=4)
    assert s.ran(4) == [1]
    assert s.owe_again(1, 6) == [] and s.owed == 6  # a loop closure moved it in this network's frame
    s.on_keyframe(2, is_new=True, added=True, iterations=3)  # a new keyframe queues behind it
    assert s.iterations_allowed(10) == 6
    assert s.ran(7) == [1] and s.owed == 2
    assert s.owe_again(5, 6, held=False) == [5]  # removed meanwhile: acked, nothing owed
    assert s.owe_again(2, 0) == [2] and s.owed == 2
    assert s.ran(2) == [2] and s.iterations == 13


def test_while_a_moved_keyframes_budget_runs_the_moved_ones_are_the_focus():
    s = _sched()
    s.on_keyframe(1, is_new=True, added=True, iterations=4)
    assert s.relearning == set()  # a new keyframe's budget: the newest are favoured, as ever
    s.owe_again(2, 3)
    s.owe_again(3, 3)
    assert s.relearning == set()  # not yet: keyframe 1's own budget runs first
    s.ran(4)
    assert s.relearning == {2, 3}
    s.on_keyframe(4, is_new=True, added=True, iterations=2)
    assert s.ran(3) == [2] and s.relearning == {3}
    assert s.ran(3) == [3] and s.relearning == set()  # keyframe 4's new budget runs now
    assert s.ran(2) == [4] and s.relearning == set() and s.owed == 0


def test_idle_training_trains_on_with_nothing_owed():
    s = _sched(idle=True)
    s.on_keyframe(1, is_new=True, added=True, iterations=2)
    assert s.iterations_allowed(8) == 2
    assert s.ran(2) == [1]
    assert s.iterations_allowed(8) == 8  # nothing owed: trains on
    s.park()
    assert s.iterations_allowed(8) == 0


def test_restarted_worker_in_the_final_phase_trains_its_resent_keyframes():
    # killed during its final refinement, restarted from a checkpoint: the manager sends its
    # (already trained) keyframes again and repeats the finish command; it must train and finish
    s = _sched()
    assert s.on_keyframe(3, is_new=False, added=True, iterations=0) == [3]
    assert s.on_keyframe(4, is_new=False, added=True, iterations=0) == [4]
    s.finish(6)
    assert s.iterations_allowed(10) == 6
    s.ran(6)
    assert s.finished


def test_worker_schedule_realtime_and_due():
    s = _sched(realtime=True)
    assert s.on_keyframe(1, is_new=True, added=True, iterations=3) == []
    assert s.iterations_allowed(8) == 3
    assert s.due(10.0) == set()  # nothing trained yet
    assert s.ran(3) == [1]  # realtime acks too once the share ran (the manager's turns count them)
    assert s.iterations_allowed(8) == 8  # realtime trains on
    s.ran(8)
    assert s.due(1.0) == set()
    assert s.due(3.5) == {"preview", "mesh"}
    assert s.due(6.0) == {"preview", "mesh", "checkpoint"}
    s.did("checkpoint", 6.0)
    assert "checkpoint" not in s.due(7.0)
    s.park()
    assert s.iterations_allowed(8) == 0


def test_stream_gate_holds_training_while_frames_arrive():
    g = StreamGate(idle_s=0.3)
    assert not g.may_train(0.0, 0)  # first sight of the stream: wait for it to be still
    assert not g.may_train(0.2, 0)
    assert g.may_train(0.31, 0)  # no frame for 0.3 s: train
    assert not g.may_train(0.35, 1)  # a new frame: hold again
    assert not g.may_train(0.6, 1) and g.may_train(0.66, 1)
    assert g.may_train(0.7, None)  # no ring to watch: never held back


def test_turns_go_to_the_most_owed_and_none_starves():
    t = TurnTable(max_training=2)
    for r in ("a", "b", "c"):
        t.add(r)
    t.owe("a", 30)
    t.owe("b", 10)
    t.owe("c", 20)
    assert t.turns() == ([], ["a", "c"])
    t.paid("a", 30)  # a's keyframes are acknowledged: b's debt now counts more than a's nothing
    assert t.turns() == (["a"], ["b"])
    assert t.training == {"b", "c"}
    t.paid("c", 20)
    t.paid("b", 10)
    # nobody owes anything: the most recently fed train on (idle training)
    assert t.training == {"b", "c"} and t.turns() == ([], [])
    t.owe("a", 5)
    assert t.turns() == (["b"], ["a"])
    t.settle("a")
    t.retire("c")
    assert "c" not in t.turns()[1] and t.owed("a") == 0


def test_backfill_budget_is_the_share_of_a_keyframe_budget():
    assert backfill_budget(50, 0.3) == 15
    assert backfill_budget(50, 0.001) == 1  # acknowledged after at least one step
    assert backfill_budget(0, 0.5) == 0 and backfill_budget(50, 1.0) == 50


def test_budget_split_adds_up_and_reaches_everyone():
    assert budget_split(40, {"a": 0.7, "b": 0.3}) == {"a": 28, "b": 12}
    assert sum(budget_split(41, {"a": 0.5, "b": 0.25, "c": 0.25}).values()) == 41
    assert budget_split(10, {"a": 0.99, "b": 0.01}) == {"a": 9, "b": 1}  # a share gets at least one
    assert budget_split(0, {"a": 1.0}) == {"a": 0}
    # the final refinement by keyframes: every network gets its part
    parts = budget_split(600, {"w0": 65.0, "w1": 32.0, "w2": 3.0})
    assert parts == {"w0": 390, "w1": 192, "w2": 18}


def test_final_split_reaches_everyone_and_evens_out_iterations_per_keyframe():
    """The apartment run's three networks (126/129/129 keyframes) left at 6172/10221/4551 iterations:
    half the final refinement by keyframes, the other half to the one furthest behind."""
    kf = {"a": 126, "b": 129, "c": 129}
    parts = final_split(3000, kf, {"a": 6172, "b": 10221, "c": 4551})
    assert sum(parts.values()) == 3000 and min(parts.values()) > 0
    assert parts["c"] > parts["a"] > 0 and parts["b"] == budget_split(1500, {k: float(v) for k, v in kf.items()})["b"]
    # filled to a common level: whoever got more than its part by keyframes ends at that level,
    # the others are above it
    base = budget_split(1500, {k: float(v) for k, v in kf.items()})
    level = {k: (it + parts[k]) / kf[k] for k, it in {"a": 6172, "b": 10221, "c": 4551}.items()}
    topped = [k for k in kf if parts[k] > base[k]]
    assert topped == ["c"] and all(level[k] >= level["c"] - 0.01 for k in kf)
    # balance 0 is the split by keyframes; equal networks split evenly whatever the balance
    assert final_split(3000, kf, {"a": 6172, "b": 10221, "c": 4551}, balance=0.0) == budget_split(
        3000, {k: float(v) for k, v in kf.items()})
    assert final_split(100, {"a": 10, "b": 10}, {"a": 500, "b": 500}) == {"a": 50, "b": 50}
    # an unknown count (no report yet) counts as 0: that network is behind
    assert final_split(100, {"a": 10, "b": 10}, {"a": 500}, balance=1.0) == {"a": 0, "b": 100}


def test_tum_writer_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    rows = []
    for t in (2.0, 0.5, 1.0):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        T = T_from_tum(np.concatenate([rng.normal(size=3), q]))
        rows.append((t, T))
    p = tmp_path / "traj.txt"
    assert runfolder.write_tum(p, rows) == 3
    back = read_tum(p)
    assert back.timestamps.tolist() == [0.5, 1.0, 2.0]
    for (t, T), Tb in zip(sorted(rows, key=lambda r: r[0]), back.poses):
        assert np.allclose(Tb, T, atol=1e-6)


def test_atomic_json_and_shm_size(tmp_path):
    p = tmp_path / "processes.json"
    runfolder.write_json_atomic(p, {"source": 1})
    runfolder.write_json_atomic(p, {"source": 1, "tracker": 2})
    assert json.loads(p.read_text()) == {"source": 1, "tracker": 2}
    assert [x.name for x in tmp_path.iterdir()] == ["processes.json"]  # no temp file left
    from semslam.ipc.shm import FrameRing

    ring = FrameRing.nbytes_for(8, 480, 640, True)
    assert ring >= 8 * 480 * 640 * 15
    kf = runfolder.keyframe_bytes(480, 640)
    assert runfolder.shm_bytes(8, 480, 640, 2 * 2**30) == ring + 2 * 2**30
    assert runfolder.shm_bytes(8, 480, 640, 2 * 2**30, num_keyframes=50) == ring + 50 * kf
    assert runfolder.shm_bytes(8, 480, 640, 10 * kf, num_keyframes=50) == ring + 10 * kf  # the budget caps it


def test_run_block_values():
    b = runfolder.run_block(frames=100, tracked=90, keyframes=10, maps=1, subspaces=2, restarts=0,
                            wall_s=50.0, map_mb=1.5)
    assert b["fps"] == 2.0 and b["tracked"] == 90 and set(b) == {
        "frames", "tracked", "keyframes", "maps", "subspaces", "restarts", "wall_s", "fps", "map_mb"}


def test_composite_takes_nearest_surface():
    h, w = 4, 5
    near = {"rgb": np.full((h, w, 3), 255, np.uint8), "depth": np.full((h, w), 1.0, np.float32),
            "acc": np.ones((h, w), np.float32)}
    far = {"rgb": np.zeros((h, w, 3), np.uint8), "depth": np.full((h, w), 3.0, np.float32),
           "acc": np.ones((h, w), np.float32)}
    near["acc"][:, :2] = 0.1  # the near network sees nothing in the left columns
    out = composite_nearest([far, near])
    assert np.all(out["depth"][:, 2:] == 1.0) and np.all(out["depth"][:, :2] == 3.0)
    assert np.all(out["rgb"][:, 2:] == 1.0) and np.all(out["rgb"][:, :2] == 0.0)
    assert np.all(out["source"][:, 2:] == 1)


def test_surfaces_outside_a_networks_cube_are_dropped():
    from semslam.geometry import Intrinsics, make_T

    intr = Intrinsics(fx=50.0, fy=50.0, cx=19.5, cy=14.5, width=40, height=30)
    T = make_T(np.eye(3), np.array([0.0, 0.0, 0.0]))  # looking down +z
    depth = np.full((30, 40), 2.0, np.float32)
    depth[:, 30:] = 4.0  # a farther surface on the right, behind the cube
    depth[0, 0] = 0.0  # no surface
    r = {"rgb": np.zeros((30, 40, 3), np.float32), "depth": depth, "acc": np.ones((30, 40), np.float32)}
    out = clip_to_cube(r, T, intr, lo=np.array([-5.0, -5.0, 0.5]), hi=np.array([5.0, 5.0, 3.0]))
    assert np.all(out["acc"][1:, :30] == 1.0) and np.all(out["acc"][:, 30:] == 0.0) and out["acc"][0, 0] == 0.0
    assert np.all(out["depth"] == depth) and np.all(r["acc"] == 1.0)  # only acc changes; the input is kept
    # composited with a network whose cube holds the far surface, the far one wins there
    other = {"rgb": np.ones((30, 40, 3), np.float32), "depth": depth.copy(), "acc": np.ones((30, 40), np.float32)}
    other = clip_to_cube(other, T, intr, lo=np.array([-5.0, -5.0, 3.0]), hi=np.array([5.0, 5.0, 6.0]))
    comp = composite_nearest([out, other])
    assert np.all(comp["source"][1:, :30] == 0) and np.all(comp["source"][:, 30:] == 1)


def test_heldout_indices_skip_keyframes_and_lost_frames():
    # the grid is every other frame from 1; frame 5 was lost, so 7 onwards stand (nothing is free)
    idx = heldout_indices(20, keyframe_ids=[0, 10], tracked=[i for i in range(20) if i != 5], every=2, max_frames=100)
    assert idx == [1, 3, 7, 9, 11, 13, 15, 17, 19]
    few = heldout_indices(300, keyframe_ids=range(0, 300, 10), tracked=range(300), every=5, max_frames=4)
    assert few == [4, 104, 199, 299]


def test_heldout_indices_are_the_same_views_whatever_the_keyframes():
    # two runs of one 300-frame sequence whose trackers chose different keyframes
    a = heldout_indices(300, keyframe_ids=range(0, 300, 7), tracked=range(300), every=5, max_frames=10)
    b = heldout_indices(300, keyframe_ids=range(3, 300, 11), tracked=range(300), every=5, max_frames=10)
    assert len(a) == len(b) == 10
    assert len(set(a) & set(b)) >= 8  # only a target that one run made a keyframe moves, to its grid neighbour
    assert all(abs(x - y) <= 5 for x, y in zip(a, b))
    assert not set(a) & set(range(0, 300, 7)) and not set(b) & set(range(3, 300, 11))
    assert all(i % 5 == 4 for i in a + b)


def test_slow_outputs_are_spaced_to_their_share_of_the_time():
    s = _sched(realtime=True)
    s.on_keyframe(1, is_new=True, added=True, iterations=0)
    s.ran(1)
    assert "preview" in s.due(2.0)
    s.did("preview", 2.0, cost_s=3.0)  # a 3 s render: at most output_share of the time
    assert "preview" not in s.due(2.0 + 3.0 / s.output_share - 0.1)
    assert "preview" in s.due(2.0 + 3.0 / s.output_share + 0.1)
    s.did("preview", 30.0, cost_s=0.01)  # fast again: back to the configured period
    assert "preview" in s.due(32.0)


def test_late_keyframes_take_the_frame_they_name():
    from semslam.data.frame import RGBDFrame
    from semslam.tracking.base import TrackingOutput, TrackState
    from semslam_app.tracker_node import RecentFrames

    def frame(i):
        return RGBDFrame(index=i, timestamp=i / 30.0, rgb=np.full((4, 5, 3), i, np.uint8),
                         depth=np.full((4, 5), 1.0 + i, np.float32))

    def pose(x):
        T = np.eye(4)
        T[0, 3] = x
        return T

    recent = RecentFrames(size=3)
    for i in range(6):
        recent.add(frame(i), pose(0.1 * i) if i != 4 else None)
    now = TrackingOutput(frame_index=5, timestamp=5 / 30.0, state=TrackState.OK, map_id=0, T_world_cam=pose(0.5))
    assert recent.keyframe_source(now, lambda k: None) is None  # not a keyframe
    now.keyframe_id = 5
    f, T = recent.keyframe_source(now, lambda k: pose(9.0))
    assert f.index == 5 and T[0, 3] == 0.5  # this frame: its own pose
    now.keyframe_id = 3  # reported two frames late
    f, T = recent.keyframe_source(now, lambda k: None)
    assert f.index == 3 and f.rgb[0, 0, 0] == 3 and T[0, 3] == pytest.approx(0.3)
    f, T = recent.keyframe_source(now, lambda k: pose(7.0) if k == 3 else None)
    assert f.index == 3 and T[0, 3] == 7.0  # the backend's current keyframe pose wins
    now.keyframe_id = 4  # held, but never tracked and unknown to the backend
    assert recent.keyframe_source(now, lambda k: None) is None
    now.keyframe_id = 2  # fell out of the last 3 frames
    assert recent.keyframe_source(now, lambda k: pose(1.0)) is None
