"""Viewer section of the config."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, Optional


@dataclass
class ViewerConfig:
    """Rerun viewer mode: ``save`` (recording.rrd, the headless default), ``spawn``, ``connect``, ``serve``, ``none``."""

    mode: Literal["save", "spawn", "connect", "serve", "none"] = "save"
    url: Optional[str] = None
