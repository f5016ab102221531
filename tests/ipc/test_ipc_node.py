"""Node: stops on a stop message while blocked in a wait, SIGTERM/SIGINT handling, lossless PUSH/PULL."""

from __future__ import annotations

import multiprocessing as mp
import os
import signal
import sys
import threading
import time
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
import ipc_child_procs as child

from semslam.ipc.config import TransportConfig
from semslam.ipc.control import ControlHub
from semslam.ipc.endpoints import Endpoints
from semslam.ipc.errors import SendTimeoutError
from semslam.ipc.messages import DoneMsg, HeartbeatMsg, StatsMsg
from semslam.ipc.node import Node, stop_applies


@pytest.fixture(params=["ipc", "tcp"])
def endpoints(request):
    cfg = TransportConfig(scheme=request.param)
    ep = Endpoints.create(cfg, run_id=f"t{os.getpid()}")
    yield ep
    ep.cleanup()


def _wait_for(hub: ControlHub, kind, timeout_s: float = 30.0, role: str = ""):
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        m = hub.recv(100)
        if isinstance(m, kind) and (not role or m.role == role):
            return m
    raise AssertionError(f"no {kind.__name__} within {timeout_s} s")


def _stop_until(hub: ControlHub, done, reason: str, role: str = "", timeout_s: float = 20.0):
    """Repeat the stop (PUB/SUB may drop the first) until ``done()``."""
    end = time.monotonic() + timeout_s
    while not done() and time.monotonic() < end:
        hub.stop(reason, role)
        time.sleep(0.05)


def test_node_blocked_in_a_long_poll_stops_on_a_stop_message(endpoints):
    # a 60 s poll timeout: only a poll that also watches the control socket can end this quickly
    cfg = TransportConfig(scheme=endpoints.scheme, poll_timeout_ms=60000, heartbeat_period_s=0.2)
    with ControlHub(endpoints, cfg) as hub:
        node = child.CountingNode("counter", endpoints, cfg)
        t = threading.Thread(target=node.run)
        t.start()
        _wait_for(hub, HeartbeatMsg, role="counter")
        _stop_until(hub, lambda: not t.is_alive(), "test over")
        t.join(20)
        assert not t.is_alive(), "the node did not see the stop message"
        assert node.stop_reason == "test over" and not node.finished and node.ctx is None
        done = _wait_for(hub, DoneMsg)
        assert done.ok and done.summary == {"count": 0} and done.role == "counter"


def test_targeted_stops():
    assert stop_applies("", "tracker")
    assert stop_applies("mapper", "mapper/0/1_0_0") and stop_applies("mapper/0", "mapper/0/1_0_0")
    assert not stop_applies("mapper/1", "mapper/0/1_0_0") and not stop_applies("tracker", "mapper/0/1_0_0")
    assert not stop_applies("track", "tracker")


def test_child_ignores_sigint_and_stops_on_sigterm(endpoints):
    cfg = TransportConfig(scheme=endpoints.scheme, heartbeat_period_s=0.2)
    with ControlHub(endpoints, cfg) as hub:
        ctx = mp.get_context("spawn")
        p = ctx.Process(
            target=child.counting_node_main,
            args=(endpoints.to_dict(), {"scheme": endpoints.scheme, "heartbeat_period_s": 0.2}),
        )
        p.start()
        try:
            first = _wait_for(hub, HeartbeatMsg, timeout_s=60)
            assert first.pid == p.pid
            os.kill(p.pid, signal.SIGINT)  # a terminal Ctrl-C: the child must ignore it ...
            _wait_for(hub, HeartbeatMsg)  # ... and keep beating
            _wait_for(hub, HeartbeatMsg)
            assert p.is_alive()
            os.kill(p.pid, signal.SIGTERM)
            done = _wait_for(hub, DoneMsg)
            p.join(20)
        finally:
            if p.is_alive():
                p.kill()
                p.join()
        assert p.exitcode == 0 and done.ok


class _Sender(Node):
    def __init__(self, *a, n: int, address: str, **kw):
        super().__init__(*a, **kw)
        self.n, self.address, self.i = n, address, 0

    def setup(self):
        self.out = self.push(self.address, bind=True, hwm=4)

    def step(self):
        if self.i >= self.n:
            return False
        assert self.send(self.out, StatsMsg("sender", {"i": self.i}), timeout_s=60)
        self.i += 1
        return True


class _Receiver(Node):
    def __init__(self, *a, n: int, address: str, **kw):
        super().__init__(*a, **kw)
        self.n, self.address, self.got = n, address, []

    def setup(self):
        self.inp = self.pull(self.address, hwm=4)

    def step(self):
        m = self.recv(self.inp)
        if m is not None:
            self.got.append((m.seq, m.values["i"]))
            if len(self.got) % 500 == 0:
                time.sleep(0.05)  # a slow consumer: the sender must wait, not drop
        return len(self.got) < self.n


def test_push_pull_over_loopback_loses_nothing(endpoints):
    """A fast sender, a slow receiver, small queues: every message arrives, in order. The sender
    holds its socket open after its last send until it is stopped (closing earlier can drop
    messages in flight: see Node.run)."""
    n = 3000
    cfg = TransportConfig(scheme=endpoints.scheme)
    with ControlHub(endpoints, cfg) as hub:
        sender = _Sender("sender", endpoints, cfg, n=n, address=endpoints.tracker)
        receiver = _Receiver("receiver", endpoints, cfg, n=n, address=endpoints.tracker)
        rt = threading.Thread(target=receiver.run)
        st = threading.Thread(target=sender.run, kwargs={"hold_s": 120})
        rt.start()
        st.start()
        rt.join(120)
        _stop_until(hub, lambda: not st.is_alive(), "receiver has everything", role="sender")
        st.join(20)
    assert sender.finished and receiver.finished and sender.stop_reason == "receiver has everything"
    assert [i for _, i in receiver.got] == list(range(n))
    assert [s for s, _ in receiver.got] == sorted(s for s, _ in receiver.got)


def test_send_times_out_without_a_reader_and_returns_false_on_stop(endpoints):
    cfg = TransportConfig(scheme=endpoints.scheme, poll_timeout_ms=20)
    node = child.CountingNode("lonely", endpoints, cfg)
    node.open()
    try:
        out = node.push(endpoints.workers_out, bind=True, hwm=1)
        with pytest.raises(SendTimeoutError, match="lonely: no room to send 'stats'"):
            node.send(out, StatsMsg("x"), timeout_s=0.2)
        node.request_stop("test")
        assert node.send(out, StatsMsg("x"), timeout_s=60) is False
        assert node.wait(60) is False
    finally:
        node.close()


class _Failing(Node):
    def setup(self):
        self.torn_down = False

    def step(self):
        raise RuntimeError("boom")

    def teardown(self):
        self.torn_down = True


def test_teardown_runs_and_done_reports_the_failure(endpoints):
    cfg = TransportConfig(scheme=endpoints.scheme)
    with ControlHub(endpoints, cfg) as hub:
        node = _Failing("failing", endpoints, cfg)
        with pytest.raises(RuntimeError, match="boom"):
            node.run()
        assert node.torn_down and node.ctx is None
        done = _wait_for(hub, DoneMsg)
        assert not done.ok and "boom" in done.error


def test_a_node_stops_when_its_parent_is_gone(endpoints, monkeypatch):
    cfg = TransportConfig(scheme=endpoints.scheme)
    node = child.CountingNode("orphan", endpoints, cfg)
    parent = os.getppid()
    assert not node.check_stop()
    # what a re-parented child sees: another parent (init, or a subreaper; a test run that is
    # itself an orphan already has init as its parent)
    monkeypatch.setattr(os, "getppid", lambda: 1 if parent != 1 else 2)
    assert node.check_stop() and node.stop_reason == f"parent process {parent} is gone"
    other = child.CountingNode("embedded", endpoints, cfg)
    other.watch_parent = False
    assert not other.check_stop()


def test_killing_the_orchestrator_leaves_no_orphan_node(endpoints, tmp_path):
    pid_path = tmp_path / "node.pid"
    cfg = TransportConfig(scheme=endpoints.scheme, heartbeat_period_s=0.2)
    with ControlHub(endpoints, cfg) as hub:
        p = mp.get_context("spawn").Process(
            target=child.spawn_node_and_hang,
            args=(endpoints.to_dict(), {"scheme": endpoints.scheme, "heartbeat_period_s": 0.2}, str(pid_path)),
        )
        p.start()
        try:
            beat = _wait_for(hub, HeartbeatMsg, timeout_s=120)  # the node runs its loop
            node_pid = int(pid_path.read_text())
            assert beat.pid == node_pid and not child.process_gone(node_pid)
            os.kill(p.pid, signal.SIGKILL)
            p.join(10)
            end = time.monotonic() + 60
            while not child.process_gone(node_pid) and time.monotonic() < end:
                time.sleep(0.05)
            assert child.process_gone(node_pid), "the node outlived its orchestrator"
            done = _wait_for(hub, DoneMsg, timeout_s=10)  # it stopped cleanly, not killed
            assert done.ok and done.role == "counter"
        finally:
            if p.is_alive():
                p.kill()
                p.join()
