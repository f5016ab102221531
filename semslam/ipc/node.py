"""The shell of every runtime process: a ``Node`` with setup / step / teardown and a run loop.

A node owns one ZeroMQ context (made in ``open``, terminated in ``close``). ``run`` connects the
control SUB (stop requests from the orchestrator) and the heartbeat PUSH, calls ``setup``, then
``step`` until it returns False or a stop is requested (stop message, SIGTERM via
``install_signal_handlers``), sends heartbeats every ``transport.heartbeat_period_s`` and a
``done`` message at the end, and always calls ``teardown``.

Blocking is never unbounded: ``recv``/``poll``/``wait`` poll with a timeout and watch the control
socket, and ``send`` on a lossless (PUSH) socket waits for room with a timeout, re-checking stop.
Subclasses keep their pure cores free of sockets: ``step`` reads messages, calls the core, sends.

The control channel is PUB/SUB, so a stop published before a child's subscription has reached
the publisher is lost: the orchestrator repeats its stop until the child reports ``done`` or
exits (``semslam.ipc.control.ControlHub.stop`` is cheap to call on every poll).

LINGER does not make a closing PUSH lossless (libzmq drops what a full peer queue could not take
yet): lossless senders stay open until the receiver confirmed or the orchestrator stops them
(``run(hold_s=...)``).

A node outlives no orchestrator: ``stopping`` is true once the parent is gone, whatever loop asks
it, and a watchdog thread notices the parent's death even while the node is inside a call that
never asks (native code, a blocked library call): it requests the stop, and when the node has
not stopped ``orphan_grace_s`` later it exits the process itself. The last process out of such
an orphaned run removes the run's segments and ipc folder (``Endpoints.leave_run``).
"""

from __future__ import annotations

import logging
import multiprocessing
import os
import signal
import sys
import threading
import time
from typing import Dict, Iterable, List, Optional

import zmq

from semslam.errors import SemslamError
from semslam.ipc.codec import decode, encode
from semslam.ipc.config import TransportConfig
from semslam.ipc.endpoints import Endpoints
from semslam.ipc.errors import SendTimeoutError, TransportError
from semslam.ipc.messages import DoneMsg, HeartbeatMsg, Message, StopMsg
from semslam.writes import WriteError

log = logging.getLogger(__name__)

#: exit status of a node that stopped on a ``SemslamError`` (bad input, a broken resource)
EXIT_ERROR = 1
#: exit status of a node that could not write a file (full disk, read-only, permission): the
#: orchestrator stops the run in order instead of restarting the node into the same wall
EXIT_WRITE_FAILED = 3
#: exit status of a node that its watchdog ended: the parent died and the node did not stop in time
EXIT_ORPHANED = 4
#: how often the watchdog looks for the parent (the stop reaches the node this much later at worst)
PARENT_POLL_S = 0.25


def stop_applies(target: str, role: str) -> bool:
    """Whether a stop for ``target`` concerns ``role``: empty = everyone, ``mapper`` = every
    ``mapper/...`` role, ``mapper/0`` = every worker of map 0, else the exact role."""
    return not target or role == target or role.startswith(target.rstrip("/") + "/")


class Node:
    """Base class of a process shell. Override ``setup``, ``step`` and ``teardown`` (and ``summary``).

    ``role``: the process's role name (``tracker``, ``mapper/0/1_0_0``...), used in heartbeats,
    targeted stop messages and logs.
    """

    def __init__(self, role: str, endpoints: Endpoints, config: TransportConfig) -> None:
        self.role = role
        self.endpoints = endpoints
        self.config = config
        self.ctx: Optional[zmq.Context] = None
        self._sockets: List[zmq.Socket] = []
        self._control: Optional[zmq.Socket] = None
        self._heartbeat: Optional[zmq.Socket] = None
        self._stop_reason: Optional[str] = None
        self._seq = 0
        self._next_heartbeat = 0.0
        self.finished = False  # True when step() said the work is done (not stopped from outside)
        #: stop when the parent process (the orchestrator) is gone, so a killed orchestrator leaves
        #: no orphans; set False for a node run in the main process (tests, benchmarks)
        self.watch_parent = True
        # a spawned child knows its parent's pid from multiprocessing even if the parent already
        # died while the child was still importing (then getppid() is already someone else)
        parent = multiprocessing.parent_process()
        self._parent_pid = parent.pid if parent is not None else os.getppid()
        #: how long an orphaned node may take to stop by itself before its watchdog ends the process
        self.orphan_grace_s = 5.0
        self.orphaned = False  # the parent died while this node ran
        self._watchdog_done = threading.Event()
        self._leave_mutex = threading.Lock()
        self._run_lock = None  # this node's share of the run while it runs (Endpoints.join_run)

    # ---- to override --------------------------------------------------------------------
    def setup(self) -> None:
        """Open sockets, attach shared memory, build the core. Called once inside ``run``."""

    def step(self) -> bool:
        """Do one bounded piece of work (wait at most about one poll timeout); False when done."""
        raise NotImplementedError

    def teardown(self) -> None:
        """Release what ``setup`` made (sockets made by the helpers are closed by ``close``)."""

    def summary(self) -> Dict:
        """What the ``done`` message reports to the orchestrator (msgpack-able values)."""
        return {}

    # ---- stop handling ------------------------------------------------------------------
    @property
    def stopping(self) -> bool:
        # every wait loop asks this: a dead parent must end them all, not only those that read
        # control messages through ``check_stop``
        if self._stop_reason is None and self._parent_gone():
            self._on_orphaned()
        return self._stop_reason is not None

    def _parent_gone(self) -> bool:
        return self.watch_parent and os.getppid() != self._parent_pid

    def _on_orphaned(self) -> None:
        self.orphaned = True
        self.request_stop(f"parent process {self._parent_pid} is gone")

    @property
    def stop_reason(self) -> Optional[str]:
        return self._stop_reason

    def request_stop(self, reason: str = "requested") -> None:
        """Make the run loop end after the current step (safe from a signal handler)."""
        if self._stop_reason is None:
            self._stop_reason = reason

    def install_signal_handlers(self) -> None:
        """For a child's entry point: SIGTERM stops the node; SIGINT is ignored so a terminal's
        Ctrl-C (sent to the whole foreground group) reaches only the orchestrator, which then
        stops the children in order."""
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        signal.signal(signal.SIGTERM, lambda signum, frame: self.request_stop("SIGTERM"))

    def check_stop(self) -> bool:
        """Read pending control messages without waiting; True if the node should stop.

        Also stops the node when its parent died (it was re-parented: ``os.getppid`` changed).
        """
        if self._parent_gone():
            self._on_orphaned()
        if self._control is not None:
            while self._control.poll(0):
                self._on_control(self._control.recv())
        return self.stopping

    def _on_control(self, data: bytes) -> None:
        try:
            msg = decode(data)
        except TransportError as e:
            log.warning("%s: ignoring bad control message: %s", self.role, e)
            return
        if isinstance(msg, StopMsg) and stop_applies(msg.role, self.role):
            self.request_stop(msg.reason or "stop message")

    # ---- lifecycle ----------------------------------------------------------------------
    def open(self) -> None:
        """Make the context, the control SUB and the heartbeat PUSH (``run`` calls it)."""
        if self.ctx is not None:
            return
        self.ctx = zmq.Context()
        self._control = self.socket(zmq.SUB, self.endpoints.control, bind=False, hwm=100)
        self._control.setsockopt(zmq.SUBSCRIBE, b"")
        self._heartbeat = self.socket(zmq.PUSH, self.endpoints.heartbeat, bind=False, hwm=100)

    def close(self) -> None:
        """Close every socket (each has LINGER set) and terminate the context. Idempotent."""
        for s in self._sockets:
            s.close()
        self._sockets.clear()
        self._control = self._heartbeat = None
        if self.ctx is not None:
            self.ctx.term()
            self.ctx = None

    def run(self, hold_s: float = 0.0) -> None:
        """setup, step until done or stopped, teardown; heartbeats and a ``done`` message.

        ``hold_s``: when the work is done, report ``done`` at once but keep the sockets open
        (heartbeating) until a stop arrives or ``hold_s`` passes. A node whose last lossless
        messages may still be in flight must hold: libzmq can drop queued messages when a
        socket closes while its peer's receive queue is full, whatever LINGER says
        (zeromq/libzmq#4660, #1922).

        A watched node (``watch_parent``) holds its share of the run (``Endpoints.join_run``)
        from before ``setup``; it does nothing when the run is already over or its parent
        already gone (nothing made, nothing to undo).
        """
        self._run_lock = self.endpoints.join_run() if self.watch_parent else None
        if self.watch_parent and (self._run_lock is None or self._parent_gone()):
            self.orphaned = True
            self._leave_run()
            return
        if self.watch_parent:
            threading.Thread(target=self._watch_parent, name="parent-watchdog", daemon=True).start()
        try:
            self._run(hold_s)
        finally:
            self._watchdog_done.set()
            self._leave_run()

    def _leave_run(self) -> None:
        """Give up this node's share of the run, once (the main thread or the watchdog); an
        orphan that is the last one out removes the run's segments and ipc folder."""
        with self._leave_mutex:
            lock, self._run_lock = self._run_lock, None
            self.endpoints.leave_run(lock, sweep=self.orphaned or self._parent_gone())

    def _watch_parent(self) -> None:
        """Watchdog thread: stop the node when the parent dies; end the process if it does not stop."""
        while not self._watchdog_done.wait(PARENT_POLL_S):
            if self._parent_gone():
                break
        else:
            return
        self._on_orphaned()
        _leave_idle_policy()  # a starved orphan would not stop in time
        if self._watchdog_done.wait(self.orphan_grace_s):
            return
        print(f"{self.role}: parent process {self._parent_pid} is gone and the node did not stop within "
              f"{self.orphan_grace_s:g} s: exiting", file=sys.stderr, flush=True)
        self._leave_run()
        os._exit(EXIT_ORPHANED)

    def _run(self, hold_s: float) -> None:
        self.open()
        ok, error, done_sent = True, "", False
        try:
            self.setup()
            self.heartbeat(force=True)
            while not self.check_stop():
                self.heartbeat()
                if not self.step():
                    self.finished = True
                    break
            if self.finished and hold_s > 0:
                self._send_done(True, "")
                done_sent = True
                self.wait(hold_s)
        except BaseException as e:
            ok, error = False, f"{type(e).__name__}: {e}"
            raise
        finally:
            try:
                self.teardown()
            finally:
                try:
                    if not done_sent:
                        self._send_done(ok, error)
                finally:
                    self.close()

    def _send_done(self, ok: bool, error: str) -> None:
        if self._heartbeat is None:
            return
        try:
            summary = self.summary() if ok else {}
        except Exception as e:  # a broken summary must not hide the run's outcome
            summary, ok, error = {}, False, f"summary failed: {e}"
        if not self.notify(DoneMsg(role=self.role, summary=summary, ok=ok, error=error)):
            log.warning("%s: could not report done (orchestrator not reading)", self.role)

    def notify(self, msg: Message) -> bool:
        """Send ``msg`` to the supervisor on the heartbeat channel (never blocking; False if dropped)."""
        if self._heartbeat is None:
            return False
        try:
            self._heartbeat.send(self._stamp_encode(msg), zmq.NOBLOCK)
            return True
        except zmq.Again:
            return False

    def heartbeat(self, force: bool = False) -> None:
        """Send a heartbeat if one is due (dropped, never blocking, when nobody reads)."""
        now = time.monotonic()
        if self._heartbeat is None or (not force and now < self._next_heartbeat):
            return
        self._next_heartbeat = now + self.config.heartbeat_period_s
        self.notify(HeartbeatMsg(role=self.role, pid=os.getpid()))

    # ---- socket helpers -----------------------------------------------------------------
    def socket(self, kind: int, address: str, bind: bool, hwm: Optional[int] = None) -> zmq.Socket:
        """A socket of ``kind`` bound or connected to ``address``, with LINGER and both HWMs set."""
        if self.ctx is None:
            raise RuntimeError("Node.open() (or run()) must be called before making sockets")
        s = self.ctx.socket(kind)
        s.setsockopt(zmq.LINGER, self.config.linger_ms)
        if hwm is not None:
            s.setsockopt(zmq.SNDHWM, hwm)
            s.setsockopt(zmq.RCVHWM, hwm)
        try:
            if bind:
                s.bind(address)
            else:
                s.connect(address)
        except zmq.ZMQError as e:
            s.close(0)
            raise TransportError(f"{self.role}: cannot {'bind' if bind else 'connect'} {address}: {e}") from None
        self._sockets.append(s)
        return s

    def push(self, address: str, bind: bool = False, hwm: Optional[int] = None) -> zmq.Socket:
        """Lossless sender (bounded queue: ``transport.work_hwm``); send with ``send``."""
        return self.socket(zmq.PUSH, address, bind, self.config.work_hwm if hwm is None else hwm)

    def pull(self, address: str, bind: bool = False, hwm: Optional[int] = None) -> zmq.Socket:
        """Lossless receiver; read with ``recv``/``poll``."""
        return self.socket(zmq.PULL, address, bind, self.config.work_hwm if hwm is None else hwm)

    def pub(self, address: str, bind: bool = False, hwm: Optional[int] = None) -> zmq.Socket:
        """Droppable feed sender (small HWM: ``transport.viewer_hwm``); send with ``publish``."""
        return self.socket(zmq.PUB, address, bind, self.config.viewer_hwm if hwm is None else hwm)

    def sub(self, address: str, bind: bool = False, hwm: Optional[int] = None) -> zmq.Socket:
        """Droppable feed receiver subscribed to everything."""
        s = self.socket(zmq.SUB, address, bind, self.config.viewer_hwm if hwm is None else hwm)
        s.setsockopt(zmq.SUBSCRIBE, b"")
        return s

    def _stamp_encode(self, msg: Message) -> bytes:
        self._seq += 1
        msg.seq = self._seq
        return encode(msg)

    def send(self, sock: zmq.Socket, msg: Message, timeout_s: Optional[float] = None) -> bool:
        """Send ``msg`` without losing it: wait for queue room, polling so a stop is seen.

        Returns True when sent, False when a stop was requested first. Raises
        ``SendTimeoutError`` after ``timeout_s`` (default ``transport.send_timeout_s``; pass
        ``float('inf')`` to wait until stopped).
        """
        data = self._stamp_encode(msg)
        timeout_s = self.config.send_timeout_s if timeout_s is None else timeout_s
        deadline = time.monotonic() + timeout_s
        poll_ms = self.config.poll_timeout_ms
        while True:
            try:
                sock.send(data, zmq.NOBLOCK)
                return True
            except zmq.Again:
                pass
            if self.check_stop():
                return False
            if time.monotonic() >= deadline:
                raise SendTimeoutError(
                    f"{self.role}: no room to send '{msg.KIND}' for {timeout_s:.1f} s (peer not reading)"
                )
            self.heartbeat()  # a long wait for a slow peer must not look like a hang
            sock.poll(poll_ms, zmq.POLLOUT)

    def publish(self, sock: zmq.Socket, msg: Message) -> bool:
        """Send on a droppable feed; False when the message was dropped."""
        try:
            sock.send(self._stamp_encode(msg), zmq.NOBLOCK)
            return True
        except zmq.Again:
            return False

    def poll(self, sockets: Iterable[zmq.Socket], timeout_ms: Optional[int] = None) -> List[zmq.Socket]:
        """Sockets of ``sockets`` readable within ``timeout_ms`` (default the poll timeout).

        Returns early (possibly empty) when a stop message arrives; check ``stopping``.
        """
        timeout_ms = self.config.poll_timeout_ms if timeout_ms is None else timeout_ms
        poller = zmq.Poller()
        socks = list(sockets)
        for s in socks:
            poller.register(s, zmq.POLLIN)
        if self._control is not None:
            poller.register(self._control, zmq.POLLIN)
        ready = dict(poller.poll(timeout_ms))
        if self._control is not None and self._control in ready:
            self.check_stop()
        return [s for s in socks if s in ready]

    def recv(self, sock: zmq.Socket, timeout_ms: Optional[int] = None) -> Optional[Message]:
        """The next message on ``sock`` within ``timeout_ms``, or None (timeout or stop)."""
        if not self.poll([sock], timeout_ms):
            return None
        return decode(sock.recv())

    def recv_nowait(self, sock: zmq.Socket) -> Optional[Message]:
        """A message already queued on ``sock``, or None."""
        try:
            return decode(sock.recv(zmq.NOBLOCK))
        except zmq.Again:
            return None

    def wait(self, seconds: float) -> bool:
        """Sleep up to ``seconds`` while watching for stop; False if a stop was requested."""
        deadline = time.monotonic() + seconds
        while not self.check_stop():
            left = deadline - time.monotonic()
            if left <= 0:
                return True
            self.heartbeat()
            if self._control is not None:
                self._control.poll(max(1, min(int(left * 1000), self.config.poll_timeout_ms)))
            else:
                time.sleep(min(left, self.config.poll_timeout_ms / 1000))
        return False


def _leave_idle_policy() -> None:
    """Put every thread of this process back under the normal scheduling policy (from SCHED_IDLE,
    where other load can starve it). Best effort: without the right to, nothing changes."""
    if not hasattr(os, "sched_setscheduler"):
        return
    try:
        tids = [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:
        tids = [0]
    for tid in tids:
        try:
            if os.sched_getscheduler(tid) == getattr(os, "SCHED_IDLE", None):
                os.sched_setscheduler(tid, os.SCHED_OTHER, os.sched_param(0))
        except OSError:
            pass


def run_node(node: Node) -> int:
    """A child process's body: signal handlers, ``run``, and an exit status.

    0 when done or stopped cleanly; with a one-line ``<role>: error: ...`` on stderr,
    ``EXIT_WRITE_FAILED`` for a ``WriteError`` and ``EXIT_ERROR`` for any other ``SemslamError``;
    other exceptions propagate (a traceback is a bug).
    """
    node.install_signal_handlers()
    try:
        node.run()
    except WriteError as e:
        print(f"{node.role}: error: {e}", file=sys.stderr)
        return EXIT_WRITE_FAILED
    except SemslamError as e:
        print(f"{node.role}: error: {e}", file=sys.stderr)
        return EXIT_ERROR
    return 0
