"""Supervision tells starvation from death (state and CPU time from /proc), the idle policy is for
realtime runs only, and a worker that cannot write stops the run instead of being restarted."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pytest

from semslam.config.runtime import RuntimeConfig
from semslam.ipc.node import EXIT_WRITE_FAILED
from semslam.ipc.procinfo import ProcSample, parse_stat, pid_alive, sample
from semslam_app.supervisor import Action, Liveness, Supervisor, judge_liveness, scheduling_for

W = "mapper/0/0_0_0"


def _sup(probe_s: float = 5.0) -> Supervisor:
    s = Supervisor(10.0, 3, worker_heartbeat_timeout_s=120.0, startup_grace_s=60.0, probe_s=probe_s)
    s.started(W, 4242, 0.0)
    s.heartbeat(W, 1.0)
    return s


def test_parse_stat_counts_fields_after_the_last_parenthesis():
    line = "4242 (semslam-mapper) (x) R 1 2 3 0 -1 4194560 10 0 0 0 250 50 0 0 39 19 5 0 100 0 0"
    state, cpu = parse_stat(line)
    assert state == "R" and cpu == pytest.approx(300 / os.sysconf("SC_CLK_TCK"))


def test_judge_liveness():
    sleeping = ProcSample("S", False, 10.0)
    assert judge_liveness(sleeping, ProcSample("S", False, 10.0)) is Liveness.HUNG
    assert judge_liveness(sleeping, ProcSample("T", False, 10.0)) is Liveness.HUNG  # stopped (SIGSTOP)
    assert judge_liveness(sleeping, ProcSample("S", False, 10.5)) is Liveness.SLOW  # working between looks
    assert judge_liveness(sleeping, ProcSample("R", True, 10.0)) is Liveness.SLOW  # runnable, not scheduled
    assert judge_liveness(sleeping, ProcSample("S", True, 10.0)) is Liveness.SLOW  # a thread of it runnable
    assert judge_liveness(sleeping, ProcSample("S", False, 10.005)) is Liveness.HUNG  # idle threads' noise
    assert judge_liveness(sleeping, None) is Liveness.GONE
    assert judge_liveness(sleeping, ProcSample("Z", False, 10.0)) is Liveness.GONE


def test_a_starved_worker_gets_another_timeout_and_a_hung_one_is_killed():
    s = _sup()
    assert s.silent(100.0) == []
    assert s.silent(122.0) == [W]
    starved = ProcSample("R", True, 3.0)
    assert s.probe(W, starved, 122.0).liveness is Liveness.PROBING
    assert s.probe(W, starved, 125.0).liveness is Liveness.PROBING
    v = s.probe(W, starved, 127.5)
    assert v.liveness is Liveness.SLOW and "starved" in v.message and "slow, not dead" in v.message
    assert s.silent(128.0) == [] and s.silent(127.5 + 121) == [W]  # a whole timeout more
    # now it hangs: asleep, no CPU spent over the probe
    hung = ProcSample("S", False, 3.0)
    assert s.probe(W, hung, 250.0).liveness is Liveness.PROBING
    v = s.probe(W, hung, 255.5)
    assert v.liveness is Liveness.HUNG and "sleeping" in v.message
    # a heartbeat during a probe ends it
    s2 = _sup()
    s2.probe(W, hung, 122.0)
    s2.heartbeat(W, 123.0)
    assert s2.records[W].probe is None and s2.silent(124.0) == []


def test_real_processes_are_judged_from_proc():
    if not os.path.isdir("/proc/self/task"):
        pytest.skip("needs Linux /proc")
    busy = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    idle = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    stopped = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        time.sleep(0.5)  # the interpreters are up
        os.kill(stopped.pid, signal.SIGSTOP)
        before = {p.pid: sample(p.pid) for p in (busy, idle, stopped)}
        time.sleep(0.4)
        after = {p.pid: sample(p.pid) for p in (busy, idle, stopped)}
        assert judge_liveness(before[busy.pid], after[busy.pid]) is Liveness.SLOW
        assert judge_liveness(before[idle.pid], after[idle.pid]) is Liveness.HUNG
        assert after[stopped.pid].state == "T"
        assert judge_liveness(before[stopped.pid], after[stopped.pid]) is Liveness.HUNG
        assert pid_alive(idle.pid)
    finally:
        for p in (busy, idle, stopped):
            p.kill()
            p.wait()
    assert not pid_alive(idle.pid) and sample(idle.pid) is None


def test_idle_policy_in_realtime_runs_only():
    lossless, realtime = RuntimeConfig(), RuntimeConfig(realtime=True)
    s = scheduling_for(W, lossless)
    assert s.nice == 0 and not s.sched_idle and s.cpu_capability is None
    s = scheduling_for(W, realtime)
    assert s.nice == realtime.worker_nice and s.sched_idle and s.cpu_capability == "avx2"
    assert scheduling_for("tracker", realtime).nice == 0 and not scheduling_for("tracker", realtime).sched_idle
    assert not scheduling_for(W, RuntimeConfig(realtime=True, worker_sched_idle=False)).sched_idle


def test_a_write_failure_stops_the_run_with_the_path():
    s = _sup()
    s.failed(W, "CheckpointWriteError: cannot write /runs/x/maps/0/0_0_0/checkpoint.pt: No space left on device")
    d = s.exited(W, EXIT_WRITE_FAILED, stopping=False)
    assert d.action is Action.FATAL
    assert d.message == "cannot write /runs/x/maps/0/0_0_0/checkpoint.pt: No space left on device"
    assert s.restart_count == 0
    # any other failure of a worker still restarts it
    s.started(W, 4243, 2.0)
    assert s.exited(W, 1, stopping=False).action is Action.RESTART
