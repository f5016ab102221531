"""Transport section of the config (endpoints, shared memory)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class TransportConfig:
    """How processes talk: endpoint scheme and host, shared-memory budget."""

    scheme: str = "ipc"  # ipc | tcp
    host: str = "127.0.0.1"
