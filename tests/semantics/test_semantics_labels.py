"""Label sources: dataset, inconsistent (seeded corruption) and folder of PNGs."""

import numpy as np
import pytest

from semslam.data.frame import RGBDFrame
from semslam.data.io import write_labels
from semslam.errors import DatasetError, SemslamError
from semslam.semantics.labels import (
    DatasetLabels,
    FolderLabels,
    InconsistencyConfig,
    InconsistentLabels,
    LabelSource,
    make_inconsistent,
    make_label_source,
)

H, W = 120, 160


def _blocks(n_side: int = 4) -> np.ndarray:
    """A (H, W) map of n_side x n_side equal rectangles with classes 1..n_side^2."""
    v, u = np.mgrid[0:H, 0:W]
    return (1 + (v * n_side // H) * n_side + (u * n_side // W)).astype(np.int32)


def _frame(index: int, semantic=None) -> RGBDFrame:
    return RGBDFrame(
        index=index, timestamp=0.0, rgb=np.zeros((H, W, 3), np.uint8),
        depth=np.ones((H, W), np.float32), semantic=semantic,
    )


def test_dataset_source_passes_labels_through():
    lab = _blocks()
    src = make_label_source("dataset")
    assert isinstance(src, LabelSource) and isinstance(src, DatasetLabels)
    out = src.labels(_frame(0, lab))
    assert out.dtype == np.int32 and np.array_equal(out, lab)
    assert src.labels(_frame(0)) is None


def test_inconsistent_is_deterministic_per_seed_and_frame():
    lab = _blocks()
    cfg = InconsistencyConfig(swap_prob=0.3, jitter_px=3, drop_prob=0.2, seed=5)
    a = make_inconsistent(lab, cfg, 7)
    assert np.array_equal(a, make_inconsistent(lab, cfg, 7))
    assert not np.array_equal(a, make_inconsistent(lab, cfg, 8))
    other_seed = InconsistencyConfig(swap_prob=0.3, jitter_px=3, drop_prob=0.2, seed=6)
    assert not np.array_equal(a, make_inconsistent(lab, other_seed, 7))
    src = make_label_source("inconsistent", inconsistency=cfg)
    assert np.array_equal(src.labels(_frame(7, lab)), a)


def test_swap_changes_about_the_requested_fraction():
    lab = _blocks()  # 16 equal classes: changed pixel fraction == swapped class fraction
    cfg = InconsistencyConfig(swap_prob=0.25, jitter_px=0, drop_prob=0.0, seed=1)
    fr = [np.mean(make_inconsistent(lab, cfg, i) != lab) for i in range(60)]
    assert abs(np.mean(fr) - 0.25) < 0.04
    # swapped labels are other real classes, never unknown
    assert make_inconsistent(lab, cfg, 3).min() >= 1


def test_drop_removes_about_the_requested_fraction_of_segments():
    lab = _blocks()
    cfg = InconsistencyConfig(swap_prob=0.0, jitter_px=0, drop_prob=0.3, seed=2)
    outs = [make_inconsistent(lab, cfg, i) for i in range(60)]
    fr = [np.mean(o == 0) for o in outs]
    assert abs(np.mean(fr) - 0.3) < 0.05
    # kept pixels keep their label
    assert all(np.array_equal(o[o > 0], lab[o > 0]) for o in outs)


def test_jitter_moves_only_boundaries_by_at_most_its_radius():
    lab = _blocks()
    cfg = InconsistencyConfig(swap_prob=0.0, jitter_px=3, drop_prob=0.0, seed=3)
    out = make_inconsistent(lab, cfg, 0)
    changed = out != lab
    assert 0.005 < changed.mean() < 0.2
    # every changed pixel lies within 3 px of a class boundary of the input
    import cv2
    edge = np.zeros_like(lab, dtype=np.uint8)
    edge[:, 1:] |= (lab[:, 1:] != lab[:, :-1]).astype(np.uint8)
    edge[1:, :] |= (lab[1:, :] != lab[:-1, :]).astype(np.uint8)
    near = cv2.dilate(edge, np.ones((9, 9), np.uint8)) > 0
    assert not np.any(changed & ~near)


def test_inconsistent_swap_targets_from_num_classes():
    lab = np.full((H, W), 2, np.int32)  # a single class: swaps need num_classes for a target
    cfg = InconsistencyConfig(swap_prob=1.0, jitter_px=0, drop_prob=0.0)
    assert np.array_equal(make_inconsistent(lab, cfg, 0), lab)
    out = InconsistentLabels(cfg, num_classes=6).labels(_frame(0, lab))
    assert out[0, 0] != 2 and 1 <= out[0, 0] <= 5 and len(np.unique(out)) == 1


def test_inconsistency_config_validates():
    with pytest.raises(SemslamError, match="swap_prob"):
        InconsistencyConfig(swap_prob=1.5)
    with pytest.raises(SemslamError, match="jitter_px"):
        InconsistencyConfig(jitter_px=-1)


def test_folder_source_by_number_stem_and_stride(tmp_path):
    labs = {i: (_blocks() + i).astype(np.int32) for i in range(0, 6)}
    for i, lab in labs.items():
        write_labels(tmp_path / f"frame-{i:06d}.label.png", lab)
    src = make_label_source(f"folder:{tmp_path}")
    assert np.array_equal(src.labels(_frame(3)), labs[3])
    strided = make_label_source(f"folder:{tmp_path}", raw_indices=[0, 2, 4])
    assert np.array_equal(strided.labels(_frame(2)), labs[4])
    by_stem = FolderLabels(tmp_path, stems=[f"frame-{i:06d}.label" for i in (5, 1)])
    assert np.array_equal(by_stem.labels(_frame(0)), labs[5])
    # 7-Scenes style colour stems: no exact match, found by the stem's number
    by_number = FolderLabels(tmp_path, stems=[f"frame-{i:06d}.color" for i in (2, 4)])
    assert np.array_equal(by_number.labels(_frame(1)), labs[4])


def test_folder_source_errors(tmp_path):
    with pytest.raises(DatasetError, match="does not exist"):
        make_label_source(f"folder:{tmp_path / 'nope'}")
    with pytest.raises(DatasetError, match="no .png"):
        FolderLabels(tmp_path)
    write_labels(tmp_path / "000000.png", _blocks())
    write_labels(tmp_path / "000001.png", np.zeros((H // 2, W), np.int32))
    src = FolderLabels(tmp_path)
    with pytest.raises(DatasetError, match="numbered 4"):
        src.labels(_frame(4))
    with pytest.raises(DatasetError, match=r"000001\.png' is 160x60 but the frame is 160x120"):
        src.labels(_frame(1))
    with pytest.raises(DatasetError, match="missing"):
        FolderLabels(tmp_path, stems=["color-7"]).labels(_frame(0))
    with pytest.raises(DatasetError, match="no colour file stem for frame 1"):
        FolderLabels(tmp_path, stems=["color-0"]).labels(_frame(1))
    import cv2
    cv2.imwrite(str(tmp_path / "x_000002.png"), np.zeros((H, W, 3), np.uint8))
    with pytest.raises(DatasetError, match="single-channel"):
        FolderLabels(tmp_path).labels(_frame(2))
    cv2.imwrite(str(tmp_path / "y_000002.png"), np.zeros((H, W), np.uint8))
    with pytest.raises(DatasetError, match="both number frame 2"):
        FolderLabels(tmp_path)
    with pytest.raises(SemslamError, match="unknown label source"):
        make_label_source("mask2former")


def test_semantics_config_from_dict():
    from semslam.config.typed import from_dict
    from semslam.errors import ConfigError
    from semslam.semantics.config import SemanticsConfig

    cfg = from_dict(SemanticsConfig, {"labels": "inconsistent", "inconsistency": {"swap_prob": 0.4, "seed": 3}})
    assert cfg.inconsistency == InconsistencyConfig(swap_prob=0.4, seed=3)
    src = make_label_source(cfg.labels, inconsistency=cfg.inconsistency)
    assert isinstance(src, InconsistentLabels) and src.cfg.swap_prob == 0.4
    with pytest.raises(ConfigError, match="semantics.labels"):
        from_dict(SemanticsConfig, {"labels": "folder:"})
    with pytest.raises(ConfigError, match="drop_prob"):
        from_dict(SemanticsConfig, {"inconsistency": {"drop_prob": -0.1}})
    with pytest.raises(ConfigError):
        from_dict(SemanticsConfig, {"labelz": "dataset"})


def test_semantics_config_label_folder_must_exist_and_is_stored_absolute(tmp_path, monkeypatch):
    from semslam.config.typed import from_dict
    from semslam.errors import ConfigError
    from semslam.semantics.config import SemanticsConfig

    (tmp_path / "labels").mkdir()
    monkeypatch.chdir(tmp_path)
    cfg = from_dict(SemanticsConfig, {"labels": "folder:labels"})
    assert cfg.labels == f"folder:{(tmp_path / 'labels').resolve()}"
    with pytest.raises(ConfigError, match=r"^semantics.labels: label folder 'nope' does not exist$"):
        from_dict(SemanticsConfig, {"labels": "folder:nope"})


def test_semantics_config_num_classes():
    from semslam.config.typed import from_dict
    from semslam.errors import ConfigError
    from semslam.semantics.config import MAX_CLASSES, SemanticsConfig

    assert SemanticsConfig().num_classes == 0
    assert from_dict(SemanticsConfig, {"num_classes": MAX_CLASSES}).num_classes == MAX_CLASSES
    for bad in (1, -3, MAX_CLASSES + 1):
        with pytest.raises(ConfigError, match="semantics.num_classes"):
            from_dict(SemanticsConfig, {"num_classes": bad})
