"""The run's labels: which label maps the frames carry, and the one palette every process uses.

The source process applies the label source (``semantics.labels``) once, as each frame is read,
so the tracker, the keyframe store, the mapper workers and the viewer all see the same labels.
The evaluation opens the dataset itself and scores against its true labels.
"""

from __future__ import annotations

from typing import Optional, Protocol, Sequence

import numpy as np

from semslam.semantics.config import MAX_CLASSES, SemanticsConfig
from semslam.semantics.labels import LabelSource, make_label_source
from semslam.semantics.palette import Palette, PaletteError

#: ids the palette covers when neither the dataset names its classes nor ``semantics.num_classes`` is set
DEFAULT_CLASSES = 64


class NamedClasses(Protocol):
    """What knows the dataset's class names: the dataset itself in the orchestrator's process, an
    ``AppNode`` (the names the orchestrator read from the dataset) in the others."""

    class_names: Optional[Sequence[str]]


def label_classes(dataset: NamedClasses, semantics: Optional[SemanticsConfig] = None) -> Optional[int]:
    """The number of class ids the run declares (``semantics.num_classes``, never fewer than the
    dataset names), or None when neither says."""
    named = len(getattr(dataset, "class_names", None) or [])
    wanted = semantics.num_classes if semantics is not None else 0
    return max(named, wanted) or None


def run_palette(dataset: NamedClasses, semantics: Optional[SemanticsConfig] = None) -> Palette:
    """The run's ``Palette``: ``label_classes`` ids (``DEFAULT_CLASSES`` when undeclared), named by
    the dataset's class names (``class <id>`` past them). Deterministic: every process that calls it
    with the same dataset and settings gets the same colours."""
    names = list(getattr(dataset, "class_names", None) or [])
    n = label_classes(dataset, semantics) or DEFAULT_CLASSES
    if not names:
        return Palette.create(n)
    return Palette.create(n, names + [f"class {i}" for i in range(len(names), n)])


def run_label_source(dataset: NamedClasses, semantics: SemanticsConfig) -> LabelSource:
    """The label source the run's frames carry (``semantics.labels``). ``inconsistent`` swaps classes
    among the declared ids (``label_classes``; among those present in the frame when undeclared);
    ``folder:`` numbers its files like the dataset (its ``raw_indices`` under a stride)."""
    return make_label_source(
        semantics.labels, inconsistency=semantics.inconsistency, num_classes=label_classes(dataset, semantics),
        raw_indices=getattr(dataset, "raw_indices", None),
    )


def check_label_range(labels: Optional[np.ndarray], palette: Palette, frame_index: int) -> None:
    """Raise ``PaletteError`` naming the id and the frame when ``labels: (H, W)`` int holds an id
    outside the palette.

    The run stops rather than colouring the id as unknown: a silently unknown class would train
    the map to leave it out and drop it from the evaluation, and the cure (a larger
    ``semantics.num_classes``) is one setting that the message names.
    """
    if labels is None or labels.size == 0:
        return
    lo, hi = int(labels.min()), int(labels.max())
    if lo >= 0 and hi < palette.num_classes:
        return
    bad = lo if lo < 0 else hi
    if bad < 0:
        cure = ""  # no setting makes a negative id valid
    elif bad < MAX_CLASSES:
        cure = f"; set semantics.num_classes to at least {bad + 1}"
    else:
        cure = f"; the largest palette has {MAX_CLASSES} ids (semantics.num_classes)"
    raise PaletteError(f"frame {frame_index}: label id {bad} is outside the palette's ids "
                       f"0..{palette.num_classes - 1}{cure}")


def semantic_rgb(palette: Palette, labels) -> "np.ndarray | None":
    """``(H, W, 3)`` uint8 colours of ``labels: (H, W)`` int (the source already checked their range)."""
    if labels is None:
        return None
    return palette.encode(np.asarray(labels))
