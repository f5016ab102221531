"""Keyframe manager section of the config."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class KeyframesConfig:
    """Keyframe store and subspace settings."""

    subspace_size: float = 5.0
