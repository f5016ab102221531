"""Runtime section of the config (pacing, supervision)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class RuntimeConfig:
    """Orchestrator settings. ``realtime`` plays the source at the dataset's frame rate."""

    realtime: bool = False
