"""Semantics section of the config: which labels the mapper learns and how colours decode."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from semslam.errors import ConfigError

#: the largest ``num_classes``: the palette is built in every process (about 2 s at 256 ids on one
#: core, growing quadratically), and past it colours crowd closer than a rendered colour can be told apart
MAX_CLASSES = 256


@dataclass(frozen=True)
class InconsistencyConfig:
    """Strengths of the deliberate label corruption of the ``inconsistent`` label source.

    - ``swap_prob``: per frame, each class present is relabelled as another class with this probability.
    - ``jitter_px``: class boundaries move by up to this many pixels (a smooth random warp of the label
      map, so regions grow and shrink near boundaries only); 0 disables it.
    - ``jitter_scale_px``: spatial scale of that warp (larger = smoother boundary shifts).
    - ``drop_prob``: each connected segment of a class is set to 0 (unknown) with this probability.
    - ``seed``: with the frame index, fixes every random choice.
    """

    swap_prob: float = 0.2
    jitter_px: int = 4
    jitter_scale_px: int = 48
    drop_prob: float = 0.1
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("swap_prob", "drop_prob"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ConfigError(f"inconsistent labels: {name} must be in [0, 1], got {v}")
        if self.jitter_px < 0:
            raise ConfigError(f"inconsistent labels: jitter_px must be >= 0, got {self.jitter_px}")
        if self.jitter_scale_px < 1:
            raise ConfigError(f"inconsistent labels: jitter_scale_px must be >= 1, got {self.jitter_scale_px}")


@dataclass
class SemanticsConfig:
    """- ``labels``: the label source, ``dataset``, ``inconsistent`` or ``folder:PATH``; the folder
      must exist when the config is resolved, and its path is stored absolute (the saved config
      names the folder the run read, whatever the working directory);
    - ``max_distance``: rendered semantic colours farther than this (Euclidean, [0, 1] RGB) from every
      palette colour decode to 0 (unknown);
    - ``num_classes``: the palette covers ids ``0 .. num_classes - 1``; 0 = as many as the dataset
      names (else a default). It only grows the palette: a dataset's named classes are always
      covered. For labels from an external segmenter with more classes (``folder:``), set it to
      the segmenter's class count; at most ``MAX_CLASSES``;
    - ``inconsistency``: strengths for ``labels: inconsistent``.
    """

    labels: str = "dataset"
    max_distance: float = 0.25
    num_classes: int = 0
    inconsistency: InconsistencyConfig = field(default_factory=InconsistencyConfig)

    def __post_init__(self) -> None:
        if not (
            self.labels in ("dataset", "inconsistent") or (self.labels.startswith("folder:") and len(self.labels) > 7)
        ):
            raise ConfigError(
                f"semantics.labels must be dataset, inconsistent or folder:PATH, got {self.labels!r}"
            )
        if self.labels.startswith("folder:"):
            # here, not when the source process first reads a frame: a mistyped path is a one-line
            # error before anything starts
            folder = Path(self.labels[len("folder:"):]).expanduser()
            if not folder.is_dir():
                raise ConfigError(f"semantics.labels: label folder '{folder}' does not exist")
            self.labels = f"folder:{folder.resolve()}"
        if not 0.0 < self.max_distance <= 1.8:
            raise ConfigError(f"semantics.max_distance must be in (0, 1.8], got {self.max_distance}")
        if self.num_classes != 0 and not 2 <= self.num_classes <= MAX_CLASSES:
            raise ConfigError(
                f"semantics.num_classes must be 0 (the dataset's classes) or in [2, {MAX_CLASSES}], got "
                f"{self.num_classes}"
            )
