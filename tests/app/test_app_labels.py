"""The run's labels: the palette every process makes, the label source the frames carry, and
the range check that stops a run on a label id outside the palette."""

from __future__ import annotations

from dataclasses import dataclass
from typing import List, Optional

import numpy as np
import pytest

from semslam.data.frame import RGBDFrame
from semslam.semantics.config import InconsistencyConfig, SemanticsConfig
from semslam.semantics.labels import DatasetLabels, FolderLabels, InconsistentLabels, make_inconsistent
from semslam.semantics.palette import Palette, PaletteError
from semslam_app.labels import (
    DEFAULT_CLASSES,
    check_label_range,
    label_classes,
    run_label_source,
    run_palette,
    semantic_rgb,
)


@dataclass
class Named:
    """Stands for a dataset or an app node: what carries the dataset's class names."""

    class_names: Optional[List[str]] = None
    raw_indices: Optional[List[int]] = None


def test_palette_sizes():
    assert run_palette(Named()).num_classes == DEFAULT_CLASSES
    names = ["unknown", "wall", "floor"]
    p = run_palette(Named(names))
    assert p.num_classes == 3 and p.names == tuple(names)
    # the setting grows the palette (named past the dataset's names) ...
    grown = run_palette(Named(names), SemanticsConfig(num_classes=5))
    assert grown.num_classes == 5 and grown.names[3:] == ("class 3", "class 4")
    assert run_palette(Named(), SemanticsConfig(num_classes=100)).num_classes == 100
    # ... and never shrinks it below what the dataset names
    assert run_palette(Named(names), SemanticsConfig(num_classes=2)).num_classes == 3
    assert label_classes(Named()) is None and label_classes(Named(names)) == 3


def test_palette_is_the_same_for_the_dataset_and_a_node():
    # the orchestrator's process asks the dataset, the children their node: same colours
    names = [f"c{i}" for i in range(12)]
    a = run_palette(Named(names), SemanticsConfig(num_classes=20))
    b = run_palette(Named(list(names)), SemanticsConfig(num_classes=20))
    assert np.array_equal(a.colours, b.colours) and a.names == b.names


def _frame(index: int, semantic) -> RGBDFrame:
    h, w = semantic.shape
    return RGBDFrame(index=index, timestamp=0.0, rgb=np.zeros((h, w, 3), np.uint8),
                     depth=np.ones((h, w), np.float32), semantic=semantic)


def test_run_label_source(tmp_path):
    names = [f"c{i}" for i in range(10)]
    assert isinstance(run_label_source(Named(names), SemanticsConfig()), DatasetLabels)
    sem = SemanticsConfig(labels="inconsistent", inconsistency=InconsistencyConfig(swap_prob=1.0, seed=4))
    src = run_label_source(Named(names), sem)
    assert isinstance(src, InconsistentLabels)
    lab = np.repeat(np.arange(1, 5, dtype=np.int32), 16).reshape(8, 8)
    # swaps go to the dataset's classes, deterministically per frame
    assert np.array_equal(src.labels(_frame(3, lab)), make_inconsistent(lab, sem.inconsistency, 3, 10))
    (tmp_path / "labels").mkdir()
    from semslam.data.io import write_labels

    write_labels(tmp_path / "labels" / "000004.png", lab)
    folder = run_label_source(Named(raw_indices=[0, 2, 4]), SemanticsConfig(labels=f"folder:{tmp_path / 'labels'}"))
    assert isinstance(folder, FolderLabels)
    # frame 2 of a stride-2 sequence is the dataset's frame 4
    assert np.array_equal(folder.labels(_frame(2, np.zeros((8, 8), np.int32))), lab)


def test_check_label_range():
    p = Palette.create(12)
    check_label_range(np.array([[0, 11]], np.int32), p, 0)
    check_label_range(None, p, 0)
    with pytest.raises(PaletteError, match=r"^frame 7: label id 40 is outside the palette's ids 0\.\.11; "
                                           r"set semantics.num_classes to at least 41$"):
        check_label_range(np.array([[3, 40]], np.int32), p, 7)
    with pytest.raises(PaletteError, match=r"frame 2: label id -1 is outside the palette's ids 0\.\.11$"):
        check_label_range(np.array([[-1, 40]], np.int32), p, 2)
    with pytest.raises(PaletteError, match="the largest palette has 256 ids"):
        check_label_range(np.array([[300]], np.int32), p, 0)


def test_semantic_rgb_refuses_what_the_check_refuses():
    p = Palette.create(4)
    assert semantic_rgb(p, None) is None
    assert np.array_equal(semantic_rgb(p, np.array([[0, 3]])), p.colours[[[0, 3]]])
    with pytest.raises(PaletteError):
        semantic_rgb(p, np.array([[4]]))
