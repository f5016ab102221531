"""The root configuration: one typed section per subsystem, each defined beside its code."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from semslam.config.runtime import RuntimeConfig
from semslam.data.config import DatasetConfig
from semslam.ipc.config import TransportConfig
from semslam.keyframes.config import KeyframesConfig
from semslam.mapping.config import MappingConfig
from semslam.semantics.config import SemanticsConfig
from semslam.tracking.config import TrackingConfig
from semslam.viz.config import ViewerConfig


@dataclass
class Config:
    """Everything a run needs. Built only by ``semslam.config.load_config`` (the validation point)."""

    device: Literal["auto", "cpu", "cuda"] = "auto"
    seed: int = 0
    dataset: DatasetConfig = field(default_factory=DatasetConfig)
    tracking: TrackingConfig = field(default_factory=TrackingConfig)
    keyframes: KeyframesConfig = field(default_factory=KeyframesConfig)
    mapping: MappingConfig = field(default_factory=MappingConfig)
    semantics: SemanticsConfig = field(default_factory=SemanticsConfig)
    runtime: RuntimeConfig = field(default_factory=RuntimeConfig)
    transport: TransportConfig = field(default_factory=TransportConfig)
    viewer: ViewerConfig = field(default_factory=ViewerConfig)
