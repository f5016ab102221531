"""Transport section of the config (endpoints, shared memory, heartbeats, queue sizes)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from semslam.errors import ConfigError

#: Hosts that count as "this machine": binding them needs no explicit permission.
LOOPBACK_HOSTS = ("127.0.0.1", "localhost", "::1")


@dataclass
class TransportConfig:
    """How processes talk: endpoint scheme and host, shared-memory budget, timing and queue sizes.

    - ``scheme``: ``ipc`` (Unix sockets in a short temp folder) or ``tcp`` (``host`` and ports).
    - ``host``: the tcp address to bind; anything but loopback needs ``allow_remote: true``.
    - ``port_base``: first tcp port (channels take consecutive ports); 0 = free ports chosen at start.
    - ``ipc_dir``: folder for ipc sockets; empty = a fresh short folder under /tmp (the ipc path
      limit is about 100 characters, so run folders are usually too deep).
    - ``inline_arrays``: send arrays inside messages instead of shared-memory references
      (forced on when ``host`` is not loopback: a remote peer cannot map our /dev/shm).
    - ``ring_slots``: frames in the source -> tracker ring; ``ring_policy``: ``overwrite`` drops the
      oldest unread frame (realtime), ``wait`` makes the source wait for the reader's ack
      (lossless), ``auto`` = overwrite with ``runtime.realtime``, else wait.
    - ``keyframe_ram_mb``: shared memory for keyframe images; past it the oldest spill to .npy files.
    - ``shm_prefix``: first part of every segment name (``<prefix>-<run id>-...``; swept at exit).
    - ``heartbeat_period_s`` / ``heartbeat_timeout_s``: how often children beat, and the silence
      after which the orchestrator counts one as dead.
    - ``poll_timeout_ms``: the longest any wait blocks before re-checking for a stop request.
    - ``send_timeout_s``: how long a lossless send waits for room before ``SendTimeoutError``.
    - ``linger_ms``: LINGER of every socket (bounded, so closing never hangs on a dead peer).
    - ``work_hwm`` / ``viewer_hwm``: queue bounds of lossless PUSH/PULL and droppable PUB/SUB.
    - ``ring_wait_timeout_s``: the longest a ``wait`` ring writer waits for a slot.
    """

    scheme: Literal["ipc", "tcp"] = "ipc"
    host: str = "127.0.0.1"
    allow_remote: bool = False
    port_base: int = 0
    ipc_dir: str = ""
    inline_arrays: bool = False
    shm_prefix: str = "semslam"
    heartbeat_period_s: float = 1.0
    heartbeat_timeout_s: float = 10.0
    poll_timeout_ms: int = 100
    send_timeout_s: float = 30.0
    linger_ms: int = 500
    work_hwm: int = 64
    viewer_hwm: int = 8
    ring_slots: int = 8
    ring_policy: Literal["auto", "overwrite", "wait"] = "auto"
    ring_wait_timeout_s: float = 60.0
    keyframe_ram_mb: float = 2048.0

    def __post_init__(self) -> None:
        # Types are checked by the config loader; ranges and combinations are checked here.
        if self.host not in LOOPBACK_HOSTS and not self.allow_remote:
            raise ConfigError(
                f"transport.host '{self.host}' is not loopback; set transport.allow_remote: true to bind it"
            )
        if not (0 <= self.port_base <= 65535 - 16):
            raise ConfigError(f"transport.port_base must be 0 (free ports) or a port below 65520, got {self.port_base}")
        positive = {
            "heartbeat_period_s": self.heartbeat_period_s,
            "heartbeat_timeout_s": self.heartbeat_timeout_s,
            "poll_timeout_ms": self.poll_timeout_ms,
            "send_timeout_s": self.send_timeout_s,
            "work_hwm": self.work_hwm,
            "viewer_hwm": self.viewer_hwm,
            "ring_wait_timeout_s": self.ring_wait_timeout_s,
            "keyframe_ram_mb": self.keyframe_ram_mb,
        }
        for key, value in positive.items():
            if value <= 0:
                raise ConfigError(f"transport.{key} must be positive, got {value}")
        if self.ring_slots < 2:
            raise ConfigError(f"transport.ring_slots must be at least 2, got {self.ring_slots}")
        if self.linger_ms < 0:
            raise ConfigError(f"transport.linger_ms must be 0 or more, got {self.linger_ms}")
        if self.heartbeat_timeout_s <= self.heartbeat_period_s:
            raise ConfigError(
                f"transport.heartbeat_timeout_s ({self.heartbeat_timeout_s}) must exceed "
                f"transport.heartbeat_period_s ({self.heartbeat_period_s})"
            )
        if (
            not self.shm_prefix
            or not all(c.isalnum() or c in "_-" for c in self.shm_prefix)
            or len(self.shm_prefix) > 24
        ):
            raise ConfigError(f"transport.shm_prefix must be 1-24 letters, digits, '_' or '-', got {self.shm_prefix!r}")

    @property
    def is_remote(self) -> bool:
        """True when peers may be on another host (arrays must travel inline)."""
        return self.host not in LOOPBACK_HOSTS

    @property
    def arrays_inline(self) -> bool:
        """Whether messages carry array bytes instead of shared-memory references."""
        return self.inline_arrays or self.is_remote

    def resolved_ring_policy(self, realtime: bool) -> str:
        """``overwrite`` or ``wait``: ``auto`` follows the run's pace."""
        if self.ring_policy == "auto":
            return "overwrite" if realtime else "wait"
        return self.ring_policy

    @property
    def keyframe_ram_bytes(self) -> int:
        return int(self.keyframe_ram_mb * 1024 * 1024)
