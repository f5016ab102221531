"""A run outlives no orchestrator: run ids name their owner, the last process out of an orphaned
run removes its segments and folder, the next start sweeps what a killed run left, and a node
exits when its parent dies whatever it waits on."""

from __future__ import annotations

import fcntl
import multiprocessing as mp
import os
import signal
import sys
import time
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
import ipc_child_procs as child
import orphan_child_procs as orphan

from semslam.ipc.config import TransportConfig
from semslam.ipc.endpoints import Endpoints, find_stale_runs, make_run_id, sweep_stale_runs
from semslam.ipc.segment import Segment, list_segments, segment_exists, unlink_segment

PREFIX = "sstest"  # a transport.shm_prefix of the tests' own: other runs on the machine are never touched
DEAD, LIVE = 999_999_001, 999_999_002


def _alive(pid: int) -> bool:
    return pid == LIVE


def test_run_ids_name_their_owner():
    rid = make_run_id()
    assert rid.endswith(f"-p{os.getpid()}") and len(rid.split("-")[0]) == 8
    ep = Endpoints.create(TransportConfig(shm_prefix=PREFIX))
    try:
        assert ep.run_id.endswith(f"-p{os.getpid()}") and ep.run_id in ep.ipc_dir
        assert Path(ep.lock_path).is_file() and Path(ep.lock_path).parent == Path(ep.ipc_dir)
    finally:
        ep.cleanup()


def test_stale_runs_are_found_by_prefix_and_dead_owner(tmp_path):
    cfg = TransportConfig(shm_prefix=PREFIX)
    made = []
    try:
        for pid in (DEAD, LIVE):
            made.append(Segment.create(f"{PREFIX}-0123abcd-p{pid}-ring-frames", 4096))
            (tmp_path / f"ss-0123abcd-p{pid}-x1y2").mkdir()
        made.append(Segment.create(f"{PREFIX}-handmade-kf1", 4096))  # an id not made by make_run_id
        # a dead owner whose orphans still hold the run's lock: they clean up after themselves
        held = tmp_path / f"ss-4567cdef-p{DEAD}-z9"
        held.mkdir()
        (held / "run.lock").touch()
        made.append(Segment.create(f"{PREFIX}-4567cdef-p{DEAD}-kf3", 4096))
        fd = os.open(held / "run.lock", os.O_RDONLY)
        fcntl.flock(fd, fcntl.LOCK_SH)
        try:
            stale = find_stale_runs(cfg, alive=_alive, ipc_root=str(tmp_path))
            assert [(r.run_id, r.owner_pid) for r in stale] == [(f"0123abcd-p{DEAD}", DEAD)]
            swept = sweep_stale_runs(cfg, alive=_alive, ipc_root=str(tmp_path))
        finally:
            os.close(fd)
        assert swept[0].segments == [f"{PREFIX}-0123abcd-p{DEAD}-ring-frames"]
        assert swept[0].folders == [str(tmp_path / f"ss-0123abcd-p{DEAD}-x1y2")]
        assert not segment_exists(f"{PREFIX}-0123abcd-p{DEAD}-ring-frames")
        assert not (tmp_path / f"ss-0123abcd-p{DEAD}-x1y2").exists()
        for name in (
            f"{PREFIX}-0123abcd-p{LIVE}-ring-frames",
            f"{PREFIX}-handmade-kf1",
            f"{PREFIX}-4567cdef-p{DEAD}-kf3",
        ):
            assert segment_exists(name), name
        assert (tmp_path / f"ss-0123abcd-p{LIVE}-x1y2").is_dir() and held.is_dir()
        # once the orphans are gone (the lock is free) the run is stale too
        assert [r.run_id for r in sweep_stale_runs(cfg, alive=_alive, ipc_root=str(tmp_path))] == [f"4567cdef-p{DEAD}"]
    finally:
        for seg in made:
            seg.close()
            seg.unlink()


def test_the_last_process_out_removes_the_run():
    ep = Endpoints.create(TransportConfig(shm_prefix=PREFIX))
    seg = Segment.create(ep.ring_name(), 4096)
    try:
        a, b = ep.join_run(), ep.join_run()
        assert a is not None and b is not None
        assert ep.leave_run(a, sweep=True) == []  # b still holds its share
        assert segment_exists(ep.ring_name()) and Path(ep.ipc_dir).is_dir()
        assert ep.leave_run(b, sweep=True) == [ep.ring_name()]
        assert not Path(ep.ipc_dir).exists()
        assert ep.join_run() is None  # the run is over: nothing may be made for it any more
    finally:
        seg.close()
        seg.unlink()
        ep.cleanup()


def test_leaving_without_sweep_keeps_the_run():
    ep = Endpoints.create(TransportConfig(shm_prefix=PREFIX))
    try:
        assert ep.leave_run(ep.join_run(), sweep=False) == [] and Path(ep.ipc_dir).is_dir()
    finally:
        ep.cleanup()


def _gone_within(pid: int, timeout_s: float) -> float:
    t0 = time.monotonic()
    while not child.process_gone(pid) and time.monotonic() - t0 < timeout_s:
        time.sleep(0.02)
    return time.monotonic() - t0


@pytest.mark.parametrize("mode", ["stopping", "never-returns"])
def test_an_orphaned_node_exits_and_the_run_is_removed(tmp_path, mode):
    ep = Endpoints.create(TransportConfig(shm_prefix=PREFIX))
    pid_path = tmp_path / "node.pid"
    config = {"shm_prefix": PREFIX}
    # the loop that asks `stopping` must end by itself: its watchdog would come too late to pass
    grace = 30.0 if mode == "stopping" else 1.0
    p = mp.get_context("spawn").Process(target=orphan.stand_in_orchestrator,
                                        args=(ep.to_dict(), config, mode, grace, str(pid_path)))
    p.start()
    try:
        end = time.monotonic() + 120
        while not (pid_path.is_file() and segment_exists(f"{ep.shm_prefix}owned")) and time.monotonic() < end:
            time.sleep(0.05)
        assert segment_exists(f"{ep.shm_prefix}owned"), "the node never made its segment"
        node_pid = int(pid_path.read_text())
        time.sleep(0.3)  # the node is in its wait now
        os.kill(p.pid, signal.SIGKILL)
        p.join(5)
        took = _gone_within(node_pid, 10.0)
        assert child.process_gone(node_pid), f"the node ({mode}) outlived its orchestrator"
        # a loop that asks `stopping` ends at once; a call that never returns costs the grace
        assert took < (2.0 if mode == "stopping" else grace + 2.0), took
        assert list_segments(ep.shm_prefix) == [] and not Path(ep.ipc_dir).exists()
    finally:
        if p.is_alive():
            p.kill()
            p.join()
        for name in list_segments(ep.shm_prefix):
            unlink_segment(name)
        ep.cleanup()
