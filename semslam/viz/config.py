"""Viewer section of the config."""

from __future__ import annotations

import ipaddress
from dataclasses import dataclass
from typing import Literal, Optional

from semslam.errors import ConfigError


@dataclass
class ViewerConfig:
    """Rerun viewer mode: ``save`` (recording.rrd, the headless default), ``spawn``, ``connect``, ``serve``, ``none``.

    - ``url``: the gRPC URL for ``connect`` (default ``rerun+http://127.0.0.1:9876/proxy``).
    - ``bind``: address the ``serve`` mode's gRPC server and web viewer listen on; loopback unless
      set otherwise (``0.0.0.0`` exposes the recording to the network).
    - ``grpc_port`` / ``web_port``: ports of ``serve`` (rerun's defaults); ``grpc_port`` is also the
      port of the viewer that ``spawn`` starts.
    - ``web_viewer``: in ``serve`` mode also host the web viewer (a ``rerun`` child process).
    - ``memory_limit``: how much the ``serve`` gRPC server buffers for late viewers.
    - ``image_stride``: log every n-th pixel row and column of camera and preview images (bandwidth).
    """

    mode: Literal["save", "spawn", "connect", "serve", "none"] = "save"
    url: Optional[str] = None
    bind: str = "127.0.0.1"
    grpc_port: int = 9876
    web_port: int = 9090
    web_viewer: bool = True
    memory_limit: str = "1GiB"
    image_stride: int = 1

    def __post_init__(self) -> None:
        try:
            ipaddress.ip_address(self.bind)
        except ValueError:
            raise ConfigError(f"viewer.bind must be an IP address, got {self.bind!r}") from None
        for name in ("grpc_port", "web_port"):
            if not 0 < getattr(self, name) < 65536:
                raise ConfigError(f"viewer.{name} must be in 1..65535, got {getattr(self, name)}")
        if self.image_stride < 1:
            raise ConfigError(f"viewer.image_stride must be >= 1, got {self.image_stride}")
        if self.url is not None and not self.url.startswith(("rerun://", "rerun+http://", "rerun+https://")):
            raise ConfigError(f"viewer.url must start with rerun+http://, rerun+https:// or rerun://, got {self.url!r}")
