"""ORB vocabularies in the DBoW2 text format ORB-SLAM3 loads.

Training: ORB descriptors (cv2.ORB, 32 bytes) are clustered into a tree of branching ``k`` and depth
``levels`` by hierarchical k-majority (k-medians under the Hamming distance: a centroid is the bitwise
majority of its members, seeded k-means++ style), as DBoW2 does; each leaf is a word whose weight is
its inverse document frequency ``log(N_images / N_images_with_word)``.

Text format (what ``TemplatedVocabulary::loadFromTextFile`` of ORB-SLAM3 reads): a first line
``k L scoring weighting`` (``0 0`` = L1 norm, TF-IDF), then one node per line in breadth-first order,
``parent_id is_leaf b0 ... b31 weight`` (node ids are the line numbers, root = 0). The file must not end
with a newline: the loader would read the empty last line as one more node.

Loading: ``.txt`` or ``.txt.gz`` (decompressed once to a cache file, since the binding needs a path).
"""

from __future__ import annotations

import gzip
import hashlib
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, List, Optional, Sequence

import numpy as np

from semslam.errors import ConfigError

#: the vocabulary shipped with the package (trained on the project's synthetic scenes)
DEFAULT_VOCABULARY = Path(__file__).resolve().parent / "vocab" / "semslam_orb_voc.txt.gz"

DESC_BYTES = 32


@dataclass
class Vocabulary:
    """A vocabulary tree; node 0 is the root.

    - ``parents: (M,) int64`` parent id of each node (-1 for the root), parents before children.
    - ``is_leaf: (M,) bool``; ``descriptors: (M, 32) uint8`` (root: zeros); ``weights: (M,) float64``
      (IDF for leaves, 0 for inner nodes).
    """

    k: int
    levels: int
    parents: np.ndarray
    is_leaf: np.ndarray
    descriptors: np.ndarray
    weights: np.ndarray

    @property
    def num_words(self) -> int:
        return int(self.is_leaf.sum())

    def children(self) -> List[List[int]]:
        """Children ids of every node, in file order."""
        out: List[List[int]] = [[] for _ in range(len(self.parents))]
        for nid in range(1, len(self.parents)):
            out[int(self.parents[nid])].append(nid)
        return out

    def transform(self, descriptors: np.ndarray) -> np.ndarray:
        """Leaf (word) node id of each ``descriptors: (N, 32) uint8`` row, descending by Hamming distance."""
        children = self.children()
        node = np.zeros(len(descriptors), dtype=np.int64)
        active = np.ones(len(descriptors), dtype=bool)
        while active.any():
            for nid in np.unique(node[active]):
                ch = children[int(nid)]
                sel = np.nonzero(active & (node == nid))[0]
                if not ch:
                    active[sel] = False
                    continue
                d = hamming(descriptors[sel], self.descriptors[ch])
                node[sel] = np.asarray(ch)[np.argmin(d, axis=1)]
            active &= ~self.is_leaf[node]
        return node

    def to_text(self) -> str:
        """The DBoW2 text form (no trailing newline)."""
        lines = [f"{self.k} {self.levels} 0 0"]
        for nid in range(1, len(self.parents)):
            desc = " ".join(str(int(b)) for b in self.descriptors[nid])
            lines.append(f"{int(self.parents[nid])} {int(self.is_leaf[nid])} {desc} {self.weights[nid]:.6g}")
        return "\n".join(lines)

    def save(self, path: str | Path) -> Path:
        """Write as text, gzip-compressed when ``path`` ends with ``.gz``."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        data = self.to_text().encode("ascii")
        if path.suffix == ".gz":
            # mtime=0 so the same vocabulary gives the same bytes
            with open(path, "wb") as fh, gzip.GzipFile(fileobj=fh, mode="wb", mtime=0) as gz:
                gz.write(data)
        else:
            path.write_bytes(data)
        return path


# --- distances and centroids ------------------------------------------------------------------

_POPCOUNT = np.array([bin(i).count("1") for i in range(256)], dtype=np.uint8)


def hamming(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamming distances ``(N, K) int32`` between ``a: (N, 32)`` and ``b: (K, 32)`` uint8 descriptors."""
    a = np.ascontiguousarray(a, dtype=np.uint8)
    b = np.ascontiguousarray(b, dtype=np.uint8)
    out = np.empty((len(a), len(b)), dtype=np.int32)
    step = max(1, 2_000_000 // max(1, len(b) * a.shape[1]))
    for s in range(0, len(a), step):
        x = np.bitwise_xor(a[s : s + step, None, :], b[None, :, :])
        out[s : s + step] = _POPCOUNT[x].sum(axis=-1, dtype=np.int32)
    return out


def majority(descriptors: np.ndarray) -> np.ndarray:
    """Bitwise majority ``(32,) uint8`` of ``descriptors: (N, 32) uint8`` (ties give 0, as in DBoW2)."""
    bits = np.unpackbits(descriptors, axis=1)
    return np.packbits(bits.sum(axis=0) * 2 > len(descriptors))


def _seed_centroids(desc: np.ndarray, k: int, rng: np.random.Generator) -> np.ndarray:
    """k-means++ seeding under the Hamming distance: ``(k, 32)`` rows of ``desc``."""
    idx = [int(rng.integers(len(desc)))]
    dmin = hamming(desc, desc[idx]).min(axis=1).astype(np.float64)
    for _ in range(1, k):
        p = dmin**2
        total = p.sum()
        if total <= 0:
            break
        j = int(rng.choice(len(desc), p=p / total))
        idx.append(j)
        dmin = np.minimum(dmin, hamming(desc, desc[[j]])[:, 0])
    return desc[idx]


def kmajority(desc: np.ndarray, k: int, rng: np.random.Generator, max_iters: int = 10) -> np.ndarray:
    """Cluster ``desc: (N, 32) uint8`` (N > k) into at most ``k`` groups; returns labels ``(N,) int64``."""
    centroids = _seed_centroids(desc, k, rng)
    labels = np.argmin(hamming(desc, centroids), axis=1)
    for _ in range(max_iters):
        groups = [g for g in range(len(centroids)) if np.any(labels == g)]
        centroids = np.stack([majority(desc[labels == g]) for g in groups])
        new = np.argmin(hamming(desc, centroids), axis=1)
        if np.array_equal(new, labels):
            break
        labels = new
    # renumber to the non-empty groups
    _, labels = np.unique(labels, return_inverse=True)
    return labels.astype(np.int64)


def train_vocabulary(
    descriptors_per_image: Sequence[np.ndarray], k: int = 10, levels: int = 5, seed: int = 0
) -> Vocabulary:
    """Train a vocabulary from ``descriptors_per_image``: a list of ``(n_i, 32) uint8`` arrays.

    Nodes with at most ``k`` descriptors get one leaf per descriptor (as in DBoW2); leaves sit at most
    ``levels`` below the root. Word weights are IDF over the images.
    """
    if not 2 <= k <= 20 or not 1 <= levels <= 10:
        raise ConfigError(f"vocabulary: k must be in 2..20 and levels in 1..10, got k={k} levels={levels}")
    per_image = [np.asarray(d, dtype=np.uint8).reshape(-1, DESC_BYTES) for d in descriptors_per_image]
    per_image = [d for d in per_image if len(d)]
    if not per_image:
        raise ConfigError("vocabulary: no ORB descriptors to train on (images without texture?)")
    all_desc = np.concatenate(per_image)
    rng = np.random.default_rng(seed)

    parents: List[int] = [-1]
    leaf: List[bool] = [False]
    descs: List[np.ndarray] = [np.zeros(DESC_BYTES, np.uint8)]
    # breadth-first: the queue holds (node id, member rows, depth of the node)
    queue = [(0, np.arange(len(all_desc)), 0)]
    head = 0
    while head < len(queue):
        nid, rows, depth = queue[head]
        head += 1
        members = all_desc[rows]
        if len(rows) <= k:
            uniq = np.unique(members, axis=0)
            for d in uniq:
                parents.append(nid)
                leaf.append(True)
                descs.append(d)
            continue
        labels = kmajority(members, k, rng)
        for g in range(int(labels.max()) + 1):
            sub = rows[labels == g]
            child = len(parents)
            parents.append(nid)
            descs.append(majority(all_desc[sub]))
            is_leaf = depth + 1 >= levels
            leaf.append(is_leaf)
            if not is_leaf:
                queue.append((child, sub, depth + 1))

    vocab = Vocabulary(
        k=k,
        levels=levels,
        parents=np.asarray(parents, dtype=np.int64),
        is_leaf=np.asarray(leaf, dtype=bool),
        descriptors=np.stack(descs).astype(np.uint8),
        weights=np.zeros(len(parents), dtype=np.float64),
    )
    # IDF over images, with the final tree (the words ORB-SLAM will see)
    n_docs = np.zeros(len(parents), dtype=np.int64)
    for d in per_image:
        n_docs[np.unique(vocab.transform(d))] += 1
    with np.errstate(divide="ignore"):
        idf = np.log(len(per_image) / np.maximum(n_docs, 1))
    vocab.weights = np.where(vocab.is_leaf, idf, 0.0)
    return vocab


# --- ORB features -----------------------------------------------------------------------------


def orb_descriptors(
    gray: np.ndarray, n_features: int = 1000, scale_factor: float = 1.2, n_levels: int = 8
) -> np.ndarray:
    """ORB descriptors ``(n, 32) uint8`` of a ``gray: (H, W) uint8`` image (ORB-SLAM's default pyramid)."""
    import cv2

    orb = cv2.ORB_create(nfeatures=n_features, scaleFactor=scale_factor, nlevels=n_levels, fastThreshold=7)
    _, desc = orb.detectAndCompute(gray, None)
    return np.zeros((0, DESC_BYTES), np.uint8) if desc is None else desc


# --- loading ----------------------------------------------------------------------------------


def parse_vocabulary_text(text: str) -> Vocabulary:
    """Parse the DBoW2 text form; raises ConfigError on a malformed file."""
    lines = text.split("\n")
    head = lines[0].split()
    if len(head) != 4:
        raise ConfigError("vocabulary: first line must be 'k L scoring weighting'")
    k, levels = int(head[0]), int(head[1])
    n = len(lines)
    parents = np.full(n, -1, np.int64)
    is_leaf = np.zeros(n, bool)
    descs = np.zeros((n, DESC_BYTES), np.uint8)
    weights = np.zeros(n, np.float64)
    for nid, line in enumerate(lines[1:], start=1):
        parts = line.split()
        if len(parts) != DESC_BYTES + 3:
            raise ConfigError(f"vocabulary: node line {nid + 1} has {len(parts)} fields, expected {DESC_BYTES + 3}")
        parents[nid] = int(parts[0])
        is_leaf[nid] = parts[1] == "1"
        descs[nid] = np.array(parts[2 : 2 + DESC_BYTES], dtype=np.int64).astype(np.uint8)
        weights[nid] = float(parts[-1])
        if not 0 <= parents[nid] < nid:
            raise ConfigError(f"vocabulary: node {nid} has parent {parents[nid]} that is not listed before it")
    return Vocabulary(k, levels, parents, is_leaf, descs, weights)


def load_vocabulary(path: str | Path) -> Vocabulary:
    """Read a ``.txt`` or ``.txt.gz`` vocabulary into memory (for inspection and tests)."""
    path = _check_exists(path)
    raw = gzip.decompress(path.read_bytes()) if path.suffix == ".gz" else path.read_bytes()
    return parse_vocabulary_text(raw.decode("ascii"))


def _check_exists(path: str | Path) -> Path:
    path = Path(path).expanduser()
    if not path.is_file():
        raise ConfigError(f"vocabulary file '{path}' does not exist (tracking.vocabulary)")
    return path


def cache_dir() -> Path:
    """``$SEMSLAM_CACHE`` or ``~/.cache/semslam``."""
    env = os.environ.get("SEMSLAM_CACHE")
    return Path(env) if env else Path.home() / ".cache" / "semslam"


def vocabulary_text_path(path: Optional[str | Path] = None) -> Path:
    """A plain-text vocabulary path the binding can read: ``path`` itself for ``.txt``, or a cached
    decompressed copy of a ``.txt.gz`` (keyed by the content hash, written atomically). ``None`` means
    the shipped vocabulary. Only the first line is checked here (ORB-SLAM3 aborts the process on a bad
    header, so it is checked before the binding sees it)."""
    path = _check_exists(DEFAULT_VOCABULARY if path is None else path)
    if path.suffix == ".gz":
        blob = path.read_bytes()
        digest = hashlib.sha1(blob).hexdigest()[:16]
        out = cache_dir() / "vocab" / f"{path.name[:-3].removesuffix('.txt')}-{digest}.txt"
        if not out.is_file():
            try:
                text = gzip.decompress(blob)
            except (OSError, EOFError) as exc:
                raise ConfigError(f"vocabulary file '{path}' is not a valid gzip file ({exc})") from None
            out.parent.mkdir(parents=True, exist_ok=True)
            tmp = out.with_suffix(f".tmp{os.getpid()}")
            tmp.write_bytes(text.rstrip(b"\n"))
            os.replace(tmp, out)
        path = out
    _check_header(path)
    return path


def _check_header(path: Path) -> None:
    with open(path, "rb") as fh:
        first = fh.readline(200).decode("ascii", "replace").split()
    ok = len(first) == 4 and all(f.lstrip("-").isdigit() for f in first)
    if ok:
        k, levels, scoring, weighting = (int(f) for f in first)
        ok = 0 <= k <= 20 and 1 <= levels <= 10 and 0 <= scoring <= 5 and 0 <= weighting <= 3
    if not ok:
        raise ConfigError(
            f"vocabulary file '{path}' is not a DBoW2 text vocabulary (first line must be 'k L scoring weighting')"
        )


def images_descriptors(images: Iterable[np.ndarray], n_features: int = 1000) -> List[np.ndarray]:
    """ORB descriptors of each ``(H, W, 3) uint8`` RGB or ``(H, W)`` gray image."""
    import cv2

    out = []
    for img in images:
        gray = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY) if img.ndim == 3 else img
        out.append(orb_descriptors(gray, n_features))
    return out
