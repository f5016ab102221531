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
"""

from __future__ import annotations

import fcntl
import json
import os
import shutil
import socket
import tempfile
import uuid
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Dict, Optional

from semslam.ipc.config import TransportConfig
from semslam.ipc.errors import TransportError

#: Longest ipc:// path accepted (Linux sun_path is 108 bytes including the terminator; zmq wants less).
MAX_IPC_PATH = 100
CHANNELS = ("frames", "tracker", "workers_out", "viewer", "control", "heartbeat")
_WORKER_PORT_BASE_OFFSET = len(CHANNELS)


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

    @classmethod
    def create(cls, config: TransportConfig, run_id: Optional[str] = None) -> "Endpoints":
        """Addresses for a new run. ``run_id`` defaults to a random 8-hex id.

        With ``scheme: ipc`` and no ``ipc_dir``, makes a fresh folder under /tmp (removed by
        ``cleanup``). With ``scheme: tcp`` and ``port_base: 0`` every channel gets a free port.
        """
        run_id = run_id or uuid.uuid4().hex[:8]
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
                ipc_dir = tempfile.mkdtemp(prefix=f"ss-{run_id[:8]}-", dir="/tmp")
            owns = True
            for ch in CHANNELS:
                addresses[ch] = check_ipc_address(f"ipc://{ipc_dir}/{ch}")
        else:
            # tcp keeps a tiny folder too: the worker-port registry shared by the run's processes
            ipc_dir, owns = tempfile.mkdtemp(prefix=f"ss-{run_id[:8]}-", dir="/tmp"), True
            h = _zmq_host(config.host)
            for i, ch in enumerate(CHANNELS):
                port = config.port_base + i if config.port_base else free_tcp_port(config.host)
                addresses[ch] = f"tcp://{h}:{port}"
        return cls(
            run_id=run_id,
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
