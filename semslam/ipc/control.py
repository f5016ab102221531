"""The orchestrator's end of the control and heartbeat channels.

``ControlHub`` binds the ``control`` PUB (stop requests to children) and the ``heartbeat`` PULL
(heartbeats and ``done`` reports from children) of an ``Endpoints``. What to do with what it hears
is the supervisor's business; this only moves messages.
"""

from __future__ import annotations

from typing import Optional

import zmq

from semslam.ipc.codec import decode, encode
from semslam.ipc.config import TransportConfig
from semslam.ipc.endpoints import Endpoints
from semslam.ipc.errors import TransportError
from semslam.ipc.messages import Message, StopMsg


class ControlHub:
    """Orchestrator side: ``stop(reason, role)`` publishes a stop; ``recv`` reads a child report.

    Uses its own context (the orchestrator has no ``Node``); ``close`` terminates it.
    """

    def __init__(self, endpoints: Endpoints, config: TransportConfig) -> None:
        self.ctx = zmq.Context()
        self._seq = 0
        self.control = self.ctx.socket(zmq.PUB)
        self.reports = self.ctx.socket(zmq.PULL)
        for s in (self.control, self.reports):
            s.setsockopt(zmq.LINGER, config.linger_ms)
        self.control.setsockopt(zmq.SNDHWM, 1000)
        try:
            self.control.bind(endpoints.control)
            self.reports.bind(endpoints.heartbeat)
        except zmq.ZMQError as e:
            self.close()
            raise TransportError(
                f"orchestrator: cannot bind the control channels ({endpoints.control}, {endpoints.heartbeat}): {e}"
            ) from None

    def stop(self, reason: str = "", role: str = "") -> None:
        """Ask ``role`` (empty: every child; a prefix such as ``mapper``: a group) to stop.

        PUB/SUB drops messages for subscribers that have not connected yet: call it again until
        the children concerned have reported ``done`` or exited.
        """
        self._seq += 1
        try:
            self.control.send(encode(StopMsg(reason=reason, role=role, seq=self._seq)), zmq.NOBLOCK)
        except zmq.Again:
            pass

    def recv(self, timeout_ms: int = 0) -> Optional[Message]:
        """The next heartbeat/done report within ``timeout_ms``, or None."""
        if not self.reports.poll(timeout_ms):
            return None
        return decode(self.reports.recv())

    def close(self) -> None:
        """Close both sockets and the context (idempotent)."""
        if self.ctx is not None:
            self.control.close()
            self.reports.close()
            self.ctx.term()
            self.ctx = None

    def __enter__(self) -> "ControlHub":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
