"""Where the mapper's 2D labels come from: one interface, three sources.

- ``dataset``: the dataset's own labels (``frame.semantic``).
- ``inconsistent``: those labels corrupted on purpose, as a stand-in for a 2D segmenter that is not
  consistent across views (the paper's Mask2Former experiment): per-frame class swaps, boundary
  jitter and dropped segments, each with a configurable strength, deterministic from
  ``(seed, frame index)``.
- ``folder:PATH``: label PNGs written by any external 2D segmenter.

Every source answers ``labels(frame) -> (H, W) int32 or None`` (None: no labels for this frame).
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Dict, List, Optional, Protocol, Sequence, TypeVar, runtime_checkable

import cv2
import numpy as np

from semslam.data.frame import RGBDFrame
from semslam.errors import ConfigError, DatasetError
from semslam.semantics.config import InconsistencyConfig


@runtime_checkable
class LabelSource(Protocol):
    """Anything that gives a frame's label map: ``(H, W) int32`` ids (0 = unknown) or None."""

    def labels(self, frame: RGBDFrame) -> Optional[np.ndarray]: ...


class DatasetLabels:
    """The dataset's own labels, ``frame.semantic`` (None where the dataset has none)."""

    def labels(self, frame: RGBDFrame) -> Optional[np.ndarray]:
        return None if frame.semantic is None else np.asarray(frame.semantic, dtype=np.int32)


def swap_classes(
    labels: np.ndarray, prob: float, rng: np.random.Generator, num_classes: Optional[int] = None
) -> np.ndarray:
    """Copy of ``labels: (H, W)`` where each present class (> 0) becomes, with probability ``prob``,
    another class: one of the other classes present, or of ``1..num_classes-1`` when given."""
    present = np.unique(labels)
    present = present[present > 0]
    pool = np.arange(1, num_classes) if num_classes is not None else present
    lut_size = int(max(labels.max(initial=0), pool.max(initial=0))) + 1
    lut = np.arange(lut_size, dtype=np.int32)
    for c in present:
        if rng.random() >= prob:
            continue
        others = pool[pool != c]
        if len(others):
            lut[c] = int(rng.choice(others))
    return lut[labels]


def jitter_boundaries(
    labels: np.ndarray, max_px: int, scale_px: int, rng: np.random.Generator
) -> np.ndarray:
    """Copy of ``labels: (H, W)`` resampled through a smooth random displacement of at most ``max_px``
    pixels: boundaries shift (regions erode on one side and dilate on the other), interiors stay."""
    if max_px == 0:
        return labels.copy()
    h, w = labels.shape
    gh, gw = max(2, h // scale_px + 2), max(2, w // scale_px + 2)
    coarse = rng.uniform(-1.0, 1.0, size=(2, gh, gw)).astype(np.float32)
    du = cv2.resize(coarse[0], (w, h), interpolation=cv2.INTER_CUBIC)
    dv = cv2.resize(coarse[1], (w, h), interpolation=cv2.INTER_CUBIC)
    # bicubic overshoot is tiny; clip keeps the promise of at most max_px
    du = np.clip(du * max_px, -max_px, max_px)
    dv = np.clip(dv * max_px, -max_px, max_px)
    v, u = np.mgrid[0:h, 0:w]
    su = np.clip(np.rint(u + du).astype(np.int64), 0, w - 1)
    sv = np.clip(np.rint(v + dv).astype(np.int64), 0, h - 1)
    return labels[sv, su]


def drop_segments(labels: np.ndarray, prob: float, rng: np.random.Generator) -> np.ndarray:
    """Copy of ``labels: (H, W)`` with each 4-connected segment of each class set to 0 with probability ``prob``."""
    out = labels.copy()
    if prob <= 0:
        return out
    for c in np.unique(labels):
        if c <= 0:
            continue
        n, comp = cv2.connectedComponents((labels == c).astype(np.uint8), connectivity=4)
        drop = np.flatnonzero(rng.random(n - 1) < prob) + 1  # component 0 is the background
        if len(drop):
            out[np.isin(comp, drop)] = 0
    return out


def make_inconsistent(
    labels: np.ndarray, cfg: InconsistencyConfig, frame_index: int, num_classes: Optional[int] = None
) -> np.ndarray:
    """``labels: (H, W)`` int corrupted by swaps, then boundary jitter, then dropped segments;
    the same ``(cfg.seed, frame_index)`` always gives the same result. Returns (H, W) int32."""
    labels = np.asarray(labels)
    if labels.ndim != 2 or not np.issubdtype(labels.dtype, np.integer):
        raise ValueError(f"labels must be (H, W) integers, got {labels.shape} {labels.dtype}")
    rng = np.random.default_rng([int(cfg.seed), int(frame_index)])
    # one child generator per corruption, so changing one strength leaves the others' draws alone
    r_swap, r_jit, r_drop = rng.spawn(3)
    out = labels.astype(np.int32)
    out = swap_classes(out, cfg.swap_prob, r_swap, num_classes)
    out = jitter_boundaries(out, cfg.jitter_px, cfg.jitter_scale_px, r_jit)
    out = drop_segments(out, cfg.drop_prob, r_drop)
    return out.astype(np.int32)


class InconsistentLabels:
    """Another source's labels (the dataset's by default) made inconsistent across frames."""

    def __init__(
        self,
        cfg: InconsistencyConfig = InconsistencyConfig(),
        base: Optional[LabelSource] = None,
        num_classes: Optional[int] = None,
    ) -> None:
        self.cfg = cfg
        self.base = base if base is not None else DatasetLabels()
        self.num_classes = num_classes

    def labels(self, frame: RGBDFrame) -> Optional[np.ndarray]:
        clean = self.base.labels(frame)
        if clean is None:
            return None
        return make_inconsistent(clean, self.cfg, frame.index, self.num_classes)


_TRAILING_INT = re.compile(r"(\d+)(?!.*\d)")

ItemT = TypeVar("ItemT")


def _item(items: List[ItemT], i: int, what: str) -> ItemT:
    """``items[i]``; ``DatasetError(what)`` when ``i`` is outside (a negative ``i`` too: frame indices
    never count from the end)."""
    if not 0 <= i < len(items):
        raise DatasetError(what)
    return items[i]


class FolderLabels:
    """Label PNGs from a folder, one per frame, single-channel 8- or 16-bit ids (0 = unknown).

    A frame's file is found by the colour image's file stem when ``stems`` is given
    (``stems[frame.index]``: ``<stem>.png``, else the PNG numbered like the stem's last integer),
    else by frame number: the last integer in a file's name (``000042.png``,
    ``frame-000042.label.png``...). The frame number is ``raw_indices[frame.index]`` when given (the
    dataset's own frame numbering under a stride), else ``frame.index``.
    """

    def __init__(
        self,
        folder: Path,
        stems: Optional[Sequence[str]] = None,
        raw_indices: Optional[Sequence[int]] = None,
    ) -> None:
        self.folder = Path(folder)
        if not self.folder.is_dir():
            raise DatasetError(f"label folder '{self.folder}' does not exist")
        self.stems = list(stems) if stems is not None else None
        self.raw_indices = list(raw_indices) if raw_indices is not None else None
        self._by_stem: Dict[str, Path] = {}
        self._by_number: Dict[int, Path] = {}
        for p in sorted(self.folder.glob("*.png")):
            self._by_stem[p.stem] = p
            m = _TRAILING_INT.search(p.stem)
            if m:
                k = int(m.group(1))
                if k in self._by_number:
                    raise DatasetError(
                        f"label folder '{self.folder}': '{self._by_number[k].name}' and '{p.name}' both number frame "
                        f"{k}"
                    )
                self._by_number[k] = p
        if not self._by_stem:
            raise DatasetError(f"label folder '{self.folder}' holds no .png files")

    def path_for(self, frame_index: int) -> Path:
        """The label file of ``frame_index``; ``DatasetError`` naming what was looked for when absent."""
        if self.stems is not None:
            stem = _item(self.stems, frame_index, f"label folder: no colour file stem for frame {frame_index}")
            p = self._by_stem.get(stem)
            if p is None:
                # a segmenter may keep only the number: frame-000042.color -> 000042.png
                m = _TRAILING_INT.search(stem)
                p = self._by_number.get(int(m.group(1))) if m else None
            if p is None:
                raise DatasetError(
                    f"label file '{self.folder / (stem + '.png')}' for frame {frame_index} is missing"
                    + (f" (nor any PNG numbered {int(m.group(1))})" if m else "")
                )
            return p
        number = frame_index
        if self.raw_indices is not None:
            number = _item(self.raw_indices, frame_index, f"label folder: frame {frame_index} is outside the sequence")
        p = self._by_number.get(number)
        if p is None:
            raise DatasetError(f"label folder '{self.folder}' has no PNG numbered {number} (frame {frame_index})")
        return p

    def labels(self, frame: RGBDFrame) -> Optional[np.ndarray]:
        path = self.path_for(frame.index)
        img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise DatasetError(f"cannot read label file '{path}'")
        if img.ndim != 2:
            raise DatasetError(f"label file '{path}' must be a single-channel id image, got {img.shape[2]} channels")
        if img.shape != (frame.height, frame.width):
            raise DatasetError(
                f"label file '{path}' is {img.shape[1]}x{img.shape[0]} but the frame is {frame.width}x{frame.height}"
            )
        return img.astype(np.int32)


def make_label_source(
    spec: str,
    *,
    inconsistency: InconsistencyConfig = InconsistencyConfig(),
    num_classes: Optional[int] = None,
    stems: Optional[Sequence[str]] = None,
    raw_indices: Optional[Sequence[int]] = None,
) -> LabelSource:
    """The label source named by ``spec``: ``dataset``, ``inconsistent`` or ``folder:PATH``.

    ``inconsistency`` and ``num_classes`` (swap targets) apply to ``inconsistent``; ``stems`` and
    ``raw_indices`` to ``folder:`` (see ``FolderLabels``).
    """
    if spec == "dataset":
        return DatasetLabels()
    if spec == "inconsistent":
        return InconsistentLabels(inconsistency, num_classes=num_classes)
    if spec.startswith("folder:"):
        path = spec[len("folder:"):]
        if not path:
            raise ConfigError("label source 'folder:' needs a path, e.g. folder:/data/labels")
        return FolderLabels(Path(path).expanduser(), stems=stems, raw_indices=raw_indices)
    raise ConfigError(f"unknown label source '{spec}' (expected dataset, inconsistent or folder:PATH)")
