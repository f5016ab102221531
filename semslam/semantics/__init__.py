"""Semantic label encoding (palette colours) and label sources."""

from semslam.semantics.config import InconsistencyConfig, SemanticsConfig
from semslam.semantics.labels import (
    DatasetLabels,
    FolderLabels,
    InconsistentLabels,
    LabelSource,
    make_inconsistent,
    make_label_source,
)
from semslam.semantics.palette import DEFAULT_MAX_DISTANCE, Palette, PaletteError, PanopticPalette

__all__ = [
    "DEFAULT_MAX_DISTANCE",
    "DatasetLabels",
    "FolderLabels",
    "InconsistencyConfig",
    "InconsistentLabels",
    "LabelSource",
    "Palette",
    "PaletteError",
    "PanopticPalette",
    "SemanticsConfig",
    "make_inconsistent",
    "make_label_source",
]
