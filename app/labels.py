"""The run's semantic palette: one deterministic palette shared by every process of a run."""

from __future__ import annotations

import numpy as np

from semslam.semantics.palette import Palette

#: ids the palette covers when the dataset does not name its classes (labels above map to unknown)
DEFAULT_CLASSES = 64


def run_palette(seq) -> Palette:
    """``Palette`` for a dataset: its class names when it has them, else ``DEFAULT_CLASSES`` ids."""
    names = getattr(seq, "class_names", None)
    if names:
        return Palette.create(len(names), names)
    return Palette.create(DEFAULT_CLASSES)


def semantic_rgb(palette: Palette, labels) -> "np.ndarray | None":
    """``(H, W, 3)`` uint8 colours of ``labels: (H, W)`` int (ids past the palette count as unknown)."""
    if labels is None:
        return None
    lab = np.asarray(labels)
    lab = np.where((lab >= 0) & (lab < palette.num_classes), lab, 0)
    return palette.encode(lab)
