"""Fixtures the ipc tests share: a segment prefix of the test's own, and the parent's side of a
spawned child that reports back over zmq."""

from __future__ import annotations

import multiprocessing as mp
import uuid
from pathlib import Path

import pytest
import zmq

from semslam.ipc.codec import decode
from semslam.ipc.segment import sweep_segments


@pytest.fixture
def prefix():
    """A shared-memory name prefix of this test alone; what a failing test left under it is swept."""
    p = f"sstest-{uuid.uuid4().hex[:8]}-"
    yield p
    sweep_segments(p)


class ChildReport:
    """A spawned child that sends one message back to a PULL socket bound at ``endpoint("reply")``.

    ``socket(kind, name)`` binds another socket at ``endpoint(name)`` (``ipc://`` under the test's
    folder); every socket is closed, and the context ended, at teardown (LINGER 0: none blocks it).
    """

    def __init__(self, folder: Path) -> None:
        self.folder = folder
        self.ctx = zmq.Context()
        self._sockets = []
        self.reply = self.socket(zmq.PULL, "reply")

    def endpoint(self, name: str) -> str:
        return f"ipc://{self.folder}/{name}"

    def socket(self, kind: int, name: str) -> zmq.Socket:
        s = self.ctx.socket(kind)
        s.setsockopt(zmq.LINGER, 0)
        s.bind(self.endpoint(name))
        self._sockets.append(s)
        return s

    def run(self, target, *args, parent=None, what: str = "the child"):
        """Spawn ``target(*args)``, run ``parent()`` (the parent's side, if any) meanwhile, then wait up
        to 60 s for the report. Returns ``(decoded report, exit code)``; the child is joined (30 s) even
        when something fails."""
        p = mp.get_context("spawn").Process(target=target, args=args)
        p.start()
        try:
            if parent is not None:
                parent()
            assert self.reply.poll(60000), f"{what} did not report"
            report = decode(self.reply.recv())
        finally:
            p.join(30)
        return report, p.exitcode

    def close(self) -> None:
        for s in self._sockets:
            s.close()
        self.ctx.term()


@pytest.fixture
def child_report(tmp_path):
    """A ``ChildReport`` with its sockets under ``tmp_path``."""
    c = ChildReport(tmp_path)
    yield c
    c.close()
