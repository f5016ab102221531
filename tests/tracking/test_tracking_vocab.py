"""ORB vocabulary: k-majority training, the DBoW2 text format, loading .txt/.txt.gz, bad files."""

from __future__ import annotations

import gzip

import numpy as np
import pytest

from semslam.errors import ConfigError
from semslam.tracking.vocab import (
    DEFAULT_VOCABULARY,
    hamming,
    load_vocabulary,
    majority,
    orb_descriptors,
    parse_vocabulary_text,
    train_vocabulary,
    vocabulary_text_path,
)


def _clustered_descriptors(n_images=20, per_image=60, n_protos=30, flips=12, seed=0):
    """Noisy copies (``flips`` random bits) of ``n_protos`` random 256-bit prototypes, per image."""
    rng = np.random.default_rng(seed)
    protos = np.unpackbits(rng.integers(0, 256, (n_protos, 32), dtype=np.uint8), axis=1)
    images, labels = [], []
    for _ in range(n_images):
        lab = rng.integers(0, n_protos, per_image)
        bits = protos[lab].copy()
        for row in bits:
            row[rng.choice(256, flips, replace=False)] ^= 1
        images.append(np.packbits(bits, axis=1))
        labels.append(lab)
    return images, labels, np.packbits(protos, axis=1)


def test_hamming_and_majority():
    a = np.zeros((1, 32), np.uint8)
    b = np.full((2, 32), 255, np.uint8)
    b[1, :16] = 0
    assert hamming(a, b).tolist() == [[256, 128]]
    d = np.array([[0b1100] + [0] * 31, [0b1010] + [0] * 31, [0b1000] + [0] * 31], np.uint8)
    assert majority(d)[0] == 0b1000


def test_training_builds_a_valid_tree():
    images, labels, protos = _clustered_descriptors()
    voc = train_vocabulary(images, k=5, levels=3, seed=0)
    assert voc.k == 5 and voc.levels == 3
    assert np.all(voc.parents[1:] < np.arange(1, len(voc.parents)))  # parents listed first
    children = voc.children()
    assert all(len(c) <= 5 for c in children)
    assert all(not children[n] for n in np.nonzero(voc.is_leaf)[0])
    # leaves are at most `levels` below the root
    depth = np.zeros(len(voc.parents), int)
    for n in range(1, len(voc.parents)):
        depth[n] = depth[voc.parents[n]] + 1
    assert depth[voc.is_leaf].max() <= 3
    # the same prototype's noisy copies fall mostly into one word: words separate the clusters
    all_desc, all_lab = np.concatenate(images), np.concatenate(labels)
    words = voc.transform(all_desc)
    assert voc.is_leaf[words].all()
    purity = np.mean([np.bincount(all_lab[words == w]).max() / np.sum(words == w) for w in np.unique(words)])
    assert purity > 0.9
    # IDF: words in every image weigh 0, rarer ones more
    assert np.all(voc.weights[voc.is_leaf] >= 0) and np.all(voc.weights[~voc.is_leaf] == 0)
    assert voc.weights[voc.is_leaf].max() > 0


def test_text_format_round_trip(tmp_path):
    images, _, _ = _clustered_descriptors(n_images=5)
    voc = train_vocabulary(images, k=4, levels=2)
    for name in ("v.txt", "v.txt.gz"):
        path = voc.save(tmp_path / name)
        raw = gzip.decompress(path.read_bytes()) if name.endswith(".gz") else path.read_bytes()
        text = raw.decode("ascii")
        assert text.split("\n", 1)[0] == "4 2 0 0"
        assert not text.endswith("\n")  # ORB-SLAM3 would read a trailing newline as one more node
        line = text.split("\n")[1].split()
        assert len(line) == 35 and line[0] == "0"
        back = load_vocabulary(path)
        np.testing.assert_array_equal(back.parents, voc.parents)
        np.testing.assert_array_equal(back.descriptors, voc.descriptors)
        np.testing.assert_allclose(back.weights, voc.weights, rtol=1e-5)


def test_gz_is_decompressed_to_the_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("SEMSLAM_CACHE", str(tmp_path / "cache"))
    images, _, _ = _clustered_descriptors(n_images=3)
    gz = train_vocabulary(images, k=3, levels=2).save(tmp_path / "small.txt.gz")
    txt = vocabulary_text_path(gz)
    assert txt.suffix == ".txt" and str(txt).startswith(str(tmp_path / "cache"))
    assert txt.read_bytes() == gzip.decompress(gz.read_bytes())
    assert vocabulary_text_path(gz) == txt  # cached
    plain = tmp_path / "plain.txt"
    plain.write_bytes(txt.read_bytes())
    assert vocabulary_text_path(plain) == plain  # a .txt (e.g. the official ORBvoc.txt) is used in place


def test_bad_vocabulary_files(rejects):
    rejects(vocabulary_text_path, ConfigError, "vocabulary file .* does not exist", name="ORBvoc.txt")
    rejects(vocabulary_text_path, ConfigError, "not a DBoW2 text vocabulary", "this is not a vocabulary\n",
            name="bad.txt")
    rejects(vocabulary_text_path, ConfigError, "not a valid gzip", b"plain text", name="x.txt.gz")
    with pytest.raises(ConfigError, match="node line 2"):
        parse_vocabulary_text("10 2 0 0\n0 1 1 2 3")
    with pytest.raises(ConfigError, match="no ORB descriptors"):
        train_vocabulary([np.zeros((0, 32), np.uint8)])


def test_orb_descriptors_on_a_drawn_image():
    import cv2

    img = np.zeros((240, 320), np.uint8)
    rng = np.random.default_rng(0)
    for _ in range(40):
        x, y = rng.integers(0, 300), rng.integers(0, 220)
        cv2.rectangle(
            img,
            (int(x), int(y)),
            (int(x + rng.integers(5, 40)), int(y + rng.integers(5, 40))),
            int(rng.integers(60, 255)),
            -1,
        )
    d = orb_descriptors(img, n_features=300)
    assert d.dtype == np.uint8 and d.shape[1] == 32 and 50 < len(d) <= 300


def test_shipped_vocabulary():
    assert DEFAULT_VOCABULARY.is_file(), "the package must ship semslam/tracking/vocab/semslam_orb_voc.txt.gz"
    assert DEFAULT_VOCABULARY.stat().st_size < 8_000_000
    with gzip.open(DEFAULT_VOCABULARY, "rt") as fh:
        k, levels, scoring, weighting = (int(x) for x in fh.readline().split())
    assert 5 <= k <= 20 and 3 <= levels <= 6 and (scoring, weighting) == (0, 0)
