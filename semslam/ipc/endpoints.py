"""Addresses of the runtime's channels, built once by the orchestrator and passed to children.

Channels (who binds -> who connects):

- ``frames``: source PUSH (binds) -> tracker PULL
- ``tracker``: tracker PUSH (binds) -> keyframe manager PULL (track, keyframe, pose updates, map events)
- ``workers_out``: mapper workers PUSH -> keyframe manager PULL (binds)
- ``viewer``: viewer SUB (binds) <- every publisher PUB connects (many publishers, one viewer)
- ``control``: orchestrator PUB (binds) -> every child SUB (stop requests)
- ``heartbeat``: every child PUSH -> orchestrator PULL (binds) (heartbeats, done)
- ``worker(map, subspace)``: keyframe manager PUSH -> that mapper worker PULL (binds); one per
  worker because PUSH would round-robin across several connected workers.

``ipc://`` sockets live in a short temp folder (a Unix socket path may not exceed ~100 bytes,
and run folders are often deeper). ``tcp://`` uses ``host`` (loopback unless
``transport.allow_remote``) with consecutive ports from ``port_base`` or free ports.

A run leaves nothing behind even when its orchestrator is killed: the run id names the
orchestrator's pid (``<8 hex>-p<pid>``), so ``sweep_stale_runs`` at the next start finds the
segments and folders of a run whose owner is gone; and while the run is alive each of its nodes
holds a shared lock on the run's lock file (``join_run``), so the last one out of an orphaned run
can tell it is the last and remove the run's segments and folder (``leave_run``).
"""

from __future__ import annotations

import fcntl
import json
import os
import re
import shutil
import socket
import tempfile
import uuid
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable, Dict, List, Optional

from semslam.ipc.config import TransportConfig
from semslam.ipc.errors import TransportError
from semslam.ipc.procinfo import pid_alive
from semslam.ipc.segment import list_segments, sweep_segments

#: Longest ipc:// path accepted (Linux sun_path is 108 bytes including the terminator; zmq wants less).
MAX_IPC_PATH = 100
CHANNELS = ("frames", "tracker", "workers_out", "viewer", "control", "heartbeat")
_WORKER_PORT_BASE_OFFSET = len(CHANNELS)
#: the run's lock file, in its ipc folder (every live node of the run holds a shared lock on it)
RUN_LOCK = "run.lock"
#: where the run's ipc folder goes when ``transport.ipc_dir`` is empty
DEFAULT_IPC_ROOT = "/tmp"
#: a run id made by ``make_run_id``: 8 hex digits, then the owner's (orchestrator's) pid
_RUN_ID = r"(?P<id>[0-9a-f]{8}-p(?P<pid>[0-9]+))"


def make_run_id(pid: Optional[int] = None) -> str:
    """A new run id ``<8 hex>-p<pid>``: unique, and naming the process that owns the run."""
    return f"{uuid.uuid4().hex[:8]}-p{os.getpid() if pid is None else int(pid)}"


def free_tcp_port(host: str = "127.0.0.1") -> int:
    """A port the OS says is free on ``host`` now (bind to port 0, read it back)."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def check_ipc_address(address: str) -> str:
    """Reject ipc:// addresses whose path is too long for a Unix socket."""
    path = address[len("ipc://"):]
    if len(path.encode()) > MAX_IPC_PATH:
        raise TransportError(
            f"ipc path '{path}' is {len(path.encode())} bytes, over the {MAX_IPC_PATH}-byte limit of Unix sockets; "
            "set transport.ipc_dir to a shorter folder"
        )
    return address


def _zmq_host(host: str) -> str:
    return f"[{host}]" if ":" in host else host


@dataclass
class Endpoints:
    """One address per channel (see the module docstring), plus what peers need to know.

    Plain data: ``to_dict``/``from_dict`` pass it to spawned children. ``run_id`` names the run;
    ``shm_prefix`` starts every shared-memory segment of the run (sweep it at exit);
    ``inline_arrays`` tells senders to put array bytes in messages (remote peers).
    """

    run_id: str
    scheme: str
    host: str
    frames: str
    tracker: str
    workers_out: str
    viewer: str
    control: str
    heartbeat: str
    shm_prefix: str
    inline_arrays: bool = False
    ipc_dir: str = ""
    owns_ipc_dir: bool = False
    port_base: int = 0
    registry: str = ""
    workers: Dict[str, str] = field(default_factory=dict)
    lock_path: str = ""

    @classmethod
    def create(cls, config: TransportConfig, run_id: Optional[str] = None) -> "Endpoints":
        """Addresses for a new run. ``run_id`` defaults to ``make_run_id()`` (owned by this process).

        With ``scheme: ipc`` and no ``ipc_dir``, makes a fresh folder under /tmp (removed by
        ``cleanup``). With ``scheme: tcp`` and ``port_base: 0`` every channel gets a free port.
        Either way the folder holds the run's lock file (see ``join_run``).
        """
        run_id = run_id or make_run_id()
        if not run_id.replace("-", "").replace("_", "").isalnum():
            raise TransportError(f"run id {run_id!r} must be letters, digits, '-' or '_'")
        shm_prefix = f"{config.shm_prefix}-{run_id}-"
        addresses: Dict[str, str] = {}
        ipc_dir, owns = "", False
        if config.scheme == "ipc":
            if config.ipc_dir:
                ipc_dir = str(Path(config.ipc_dir) / f"ss-{run_id}")
                Path(ipc_dir).mkdir(parents=True, exist_ok=True)
            else:
                ipc_dir = tempfile.mkdtemp(prefix=f"ss-{run_id}-", dir=DEFAULT_IPC_ROOT)
            owns = True
            for ch in CHANNELS:
                addresses[ch] = check_ipc_address(f"ipc://{ipc_dir}/{ch}")
        else:
            # tcp keeps a tiny folder too: the worker-port registry shared by the run's processes
            ipc_dir, owns = tempfile.mkdtemp(prefix=f"ss-{run_id}-", dir=DEFAULT_IPC_ROOT), True
            h = _zmq_host(config.host)
            for i, ch in enumerate(CHANNELS):
                port = config.port_base + i if config.port_base else free_tcp_port(config.host)
                addresses[ch] = f"tcp://{h}:{port}"
        lock_path = Path(ipc_dir) / RUN_LOCK
        lock_path.touch(mode=0o600)
        return cls(
            run_id=run_id,
            lock_path=str(lock_path),
            scheme=config.scheme,
            host=config.host,
            shm_prefix=shm_prefix,
            inline_arrays=config.arrays_inline,
            ipc_dir=ipc_dir,
            owns_ipc_dir=owns,
            port_base=config.port_base,
            registry=str(Path(ipc_dir) / "workers.json") if config.scheme == "tcp" else "",
            **addresses,
        )

    def worker(self, map_id: int, subspace: str) -> str:
        """The address mapper worker (``map_id``, ``subspace``) binds for its keyframe feed.

        ipc: a path derived from the key. tcp: a port chosen on the first call in any process of
        the run (free, or the next after the channels when ``port_base`` is set) and recorded in
        the run's registry file (under a file lock), so every process gets the same address.
        """
        key = f"{int(map_id)}/{subspace}"
        addr = self.workers.get(key)
        if addr is not None:
            return addr
        if self.scheme == "ipc":
            safe = "".join(c if c.isalnum() or c in "_-" else "_" for c in subspace)
            addr = check_ipc_address(f"ipc://{self.ipc_dir}/w{int(map_id)}-{safe}")
        else:
            addr = self._registered_worker_address(key)
        self.workers[key] = addr
        return addr

    def _registered_worker_address(self, key: str) -> str:
        if not self.registry:
            raise TransportError("tcp endpoints without a worker registry (made by Endpoints.create)")
        fd = os.open(self.registry, os.O_RDWR | os.O_CREAT, 0o600)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX)
            with os.fdopen(os.dup(fd), "r+") as f:
                text = f.read()
                table = json.loads(text) if text.strip() else {}
                if key not in table:
                    if self.port_base:
                        port = self.port_base + _WORKER_PORT_BASE_OFFSET + len(table)
                    else:
                        taken = {int(a.rsplit(":", 1)[1]) for a in table.values()}
                        port = free_tcp_port(self.host)
                        while port in taken:  # a port handed out but not bound yet
                            port = free_tcp_port(self.host)
                    table[key] = f"tcp://{_zmq_host(self.host)}:{port}"
                    f.seek(0)
                    f.truncate()
                    json.dump(table, f)
                    f.flush()
                return table[key]
        finally:
            os.close(fd)  # releases the lock

    def channel(self, name: str) -> str:
        """Address of channel ``name`` (one of ``CHANNELS``)."""
        if name not in CHANNELS:
            raise KeyError(f"unknown channel {name!r}; channels: {', '.join(CHANNELS)}")
        return getattr(self, name)

    def ring_name(self, what: str = "frames") -> str:
        """Shared-memory name of a ring of this run."""
        return f"{self.shm_prefix}ring-{what}"

    @property
    def keyframe_prefix(self) -> str:
        """Segment-name prefix of the run's keyframe store."""
        return f"{self.shm_prefix}kfs-"

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> "Endpoints":
        return cls(**data)

    def cleanup(self) -> None:
        """Remove the ipc socket folder this run created (orchestrator, at exit)."""
        if self.owns_ipc_dir and self.ipc_dir:
            shutil.rmtree(self.ipc_dir, ignore_errors=True)

    def join_run(self) -> Optional["RunLock"]:
        """This process's share of the run: a shared lock on the run's lock file, held until
        ``leave_run``. None when the run is over (its lock file is gone, or the last process out
        is removing it): the caller must not make anything for the run. Endpoints without a
        lock file (made by hand) give a lock that holds nothing."""
        if not self.lock_path:
            return RunLock(None, "")
        try:
            fd = os.open(self.lock_path, os.O_RDONLY)
        except FileNotFoundError:
            return None
        try:
            fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except OSError:
            os.close(fd)
            return None  # held exclusively: the last process out is sweeping the run
        if not _same_file(fd, self.lock_path):
            os.close(fd)  # swept between our open and our lock
            return None
        return RunLock(fd, self.lock_path)

    def leave_run(self, lock: Optional["RunLock"], sweep: bool) -> List[str]:
        """Give up ``lock`` (None: this process leaves before it joined); with ``sweep``, if no
        other process holds the run's lock any more, remove the run's segments and its ipc
        folder (the last process out of a run whose orchestrator died). Returns the segments
        removed."""
        if not self.lock_path:
            return []
        if lock is None:
            if not sweep:
                return []
            try:
                lock = RunLock(os.open(self.lock_path, os.O_RDONLY), self.lock_path)
            except OSError:
                return []  # already removed
        if lock.fd is None:
            return []
        removed: List[str] = []
        try:
            if sweep:
                try:
                    # converting our shared lock to an exclusive one succeeds only when no other
                    # process of the run still holds its share
                    fcntl.flock(lock.fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                except OSError:
                    return []
                if _same_file(lock.fd, self.lock_path):
                    removed = sweep_segments(self.shm_prefix)
                    self.cleanup()
        finally:
            lock.close()
        return removed


def _same_file(fd: int, path: str) -> bool:
    """Whether ``path`` still names the file open as ``fd`` (it was not removed and made again)."""
    try:
        a, b = os.fstat(fd), os.stat(path)
    except OSError:
        return False
    return (a.st_dev, a.st_ino) == (b.st_dev, b.st_ino)


@dataclass
class RunLock:
    """A process's shared lock on its run's lock file (see ``Endpoints.join_run``): an open file
    descriptor (None: nothing held). The kernel drops the lock when the process dies, however it
    dies."""

    fd: Optional[int]
    path: str

    def close(self) -> None:
        if self.fd is not None:
            os.close(self.fd)
            self.fd = None


@dataclass
class StaleRun:
    """What a run whose owner died left behind: its segments and folders."""

    run_id: str
    owner_pid: int
    segments: List[str] = field(default_factory=list)
    folders: List[str] = field(default_factory=list)


def find_stale_runs(config: TransportConfig, alive: Callable[[int], bool] = pid_alive,
                    ipc_root: str = DEFAULT_IPC_ROOT) -> List[StaleRun]:
    """Runs of this ``transport.shm_prefix`` whose owner pid is gone and whose lock nobody holds
    (an orphaned process still stopping cleans up after itself): their segments (``<prefix>-<run
    id>-...``) and ipc folders (``ss-<run id>-...`` under /tmp or ``transport.ipc_dir``).
    Segments and folders of ids not made by ``make_run_id`` are never touched."""
    runs: Dict[str, StaleRun] = {}

    def add(run_id: str, pid: int) -> StaleRun:
        return runs.setdefault(run_id, StaleRun(run_id, pid))

    seg_re = re.compile(re.escape(f"{config.shm_prefix}-") + _RUN_ID + "-")
    for name in list_segments(f"{config.shm_prefix}-"):
        m = seg_re.match(name)
        if m:
            add(m.group("id"), int(m.group("pid"))).segments.append(name)
    dir_re = re.compile("ss-" + _RUN_ID + "(-|$)")
    for root in {ipc_root, config.ipc_dir} - {""}:
        try:
            entries = sorted(Path(root).iterdir())
        except OSError:
            continue
        for d in entries:
            m = dir_re.match(d.name)
            if m and d.is_dir():
                add(m.group("id"), int(m.group("pid"))).folders.append(str(d))
    return [r for r in runs.values() if not alive(r.owner_pid) and not any(_lock_held(f) for f in r.folders)]


def _lock_held(folder: str) -> bool:
    """Whether some process holds the lock file of the run folder ``folder``."""
    try:
        fd = os.open(str(Path(folder) / RUN_LOCK), os.O_RDONLY)
    except OSError:
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        return False
    except OSError:
        return True
    finally:
        os.close(fd)


def sweep_stale_runs(config: TransportConfig, alive: Callable[[int], bool] = pid_alive,
                     ipc_root: str = DEFAULT_IPC_ROOT) -> List[StaleRun]:
    """Remove what ``find_stale_runs`` finds; returns it (for a line per run in the log)."""
    stale = find_stale_runs(config, alive, ipc_root)
    for run in stale:
        run.segments = sweep_segments(f"{config.shm_prefix}-{run.run_id}-")
        for f in run.folders:
            shutil.rmtree(f, ignore_errors=True)
    return stale
