"""Mapping section of the config."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal


@dataclass
class MappingConfig:
    """Neural field mapper settings. ``profile`` picks the size preset (``auto``: paper on CUDA, cpu on CPU)."""

    profile: Literal["auto", "cpu", "paper"] = "auto"
