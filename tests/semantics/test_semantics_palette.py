"""Palette encoding/decoding and panoptic colours."""

import numpy as np
import pytest

from semslam.semantics.palette import Palette, PaletteError


def _labels(num_classes: int, shape=(480, 640), seed=0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, num_classes, size=shape).astype(np.int32)


def test_palette_is_deterministic_black_first_and_separated():
    a, b = Palette.create(41), Palette.create(41)
    assert np.array_equal(a.colours, b.colours)
    assert a.num_classes == 41 and a.colours.dtype == np.uint8
    assert tuple(a.colours[0]) == (0, 0, 0)
    c = a.colours_float.astype(np.float64)
    d = np.linalg.norm(c[:, None] - c[None], axis=-1)
    np.fill_diagonal(d, np.inf)
    assert d.min() > 0.15  # far above the default decoding noise


def test_class_colours_are_reachable_far_apart_and_never_the_untrained_grey():
    """The semantic head's sigmoid reaches no 0 or 1: class colours sit inside [0.1, 0.9]; room0's 15
    ids are at least 0.4 apart (the fixed list had plant and box 0.21 apart, and the plant was
    rendered as the box); an untrained output (0.5 grey) decodes as unknown."""
    pal = Palette.create(15)
    c = pal.colours_float[1:].astype(np.float64)
    assert c.min() >= 0.1 - 1 / 255 and c.max() <= 0.9 + 1 / 255  # uint8 rounding
    d = np.linalg.norm(c[:, None] - c[None], axis=-1)
    np.fill_diagonal(d, np.inf)
    assert d.min() > 0.4
    assert pal.decode(np.full((2, 2, 3), 0.5, dtype=np.float32)).max() == 0
    # a colour 0.15 off its class in any direction still decodes to it
    rng = np.random.default_rng(3)
    off = rng.normal(size=(14, 3))
    off *= 0.15 / np.linalg.norm(off, axis=1, keepdims=True)
    assert np.array_equal(pal.decode((c + off).astype(np.float32)), np.arange(1, 15))


def test_palette_roundtrip_exact_and_with_noise():
    pal = Palette.create(41)
    lab = _labels(41)
    col = pal.encode(lab)
    assert col.shape == (480, 640, 3) and col.dtype == np.uint8
    assert np.array_equal(pal.decode(col), lab)
    noisy = col / 255.0 + np.random.default_rng(1).uniform(-0.04, 0.04, col.shape)
    assert np.array_equal(pal.decode(noisy.astype(np.float32), max_distance=0.1), lab)


def test_decode_far_colours_are_unknown():
    pal = Palette.create(5)
    far = np.full((2, 3, 3), 0.5, dtype=np.float32)
    # grey is not within 0.01 of any palette colour
    assert np.all(pal.decode(far, max_distance=0.01) == 0)
    near_black = np.full((1, 1, 3), 0.02, dtype=np.float32)
    assert pal.decode(near_black)[0, 0] == 0


def test_large_palettes_stay_distinct():
    pal = Palette.create(256)
    assert len(np.unique(pal.colours, axis=0)) == 256
    lab = _labels(256, shape=(64, 64))
    assert np.array_equal(pal.decode(pal.encode(lab)), lab)


def test_palette_errors():
    pal = Palette.create(4)
    with pytest.raises(PaletteError, match=r"\[0, 3\]"):
        pal.encode(np.array([[0, 4]]))
    with pytest.raises(PaletteError, match="integers"):
        pal.encode(np.zeros((2, 2), dtype=np.float32))
    with pytest.raises(PaletteError, match=r"\(\.\.\., 3\)"):
        pal.decode(np.zeros((4, 4, 2), dtype=np.float32))
    with pytest.raises(PaletteError, match="black"):
        Palette(np.array([[1, 2, 3], [4, 5, 6]], dtype=np.uint8))
    with pytest.raises(PaletteError, match="names"):
        Palette.create(3, names=["unknown", "wall"])


def test_panoptic_roundtrip_and_distinct_from_classes():
    pal = Palette.create(8)
    lab = _labels(8, shape=(60, 80))
    inst = np.zeros_like(lab)
    inst[(lab == 3) & (np.arange(80)[None, :] < 40)] = 1
    inst[(lab == 3) & (np.arange(80)[None, :] >= 40)] = 2
    inst[lab == 5] = 7
    pp = pal.with_instances([(5, 7), (3, 2), (3, 1)])
    assert not any((pal.colours == c).all(axis=1).any() for c in pp.colours)
    col = pp.encode(lab, inst)
    # instance pixels get a colour no class has
    assert not np.array_equal(col[lab == 5][0], pal.colours[5])
    out_lab, out_inst = pp.decode(col)
    assert np.array_equal(out_lab, lab) and np.array_equal(out_inst, inst)
    # same pairs in another order -> same colours
    assert np.array_equal(pal.with_instances([(3, 1), (3, 2), (5, 7)]).colours, pp.colours)
    with pytest.raises(PaletteError, match=r"\(4, 1\)"):
        pp.encode(np.array([[4]]), np.array([[1]]))
