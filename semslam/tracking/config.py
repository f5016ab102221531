"""Tracking section of the config."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal


@dataclass
class TrackingConfig:
    """Which tracker backend runs, and its settings."""

    backend: Literal["gt", "orbslam3"] = "gt"
