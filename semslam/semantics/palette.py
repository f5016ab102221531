"""Class id <-> colour: the paper learns semantics as colours.

Label maps become colour maps through a palette (id 0 = unknown = black), the semantic head
learns them like RGB, and rendered colours go back to labels by the nearest palette colour.
A panoptic variant gives each (class, instance) pair its own colour, distinct from every class
colour, so instances decode back too.

Colours are uint8 RGB; decoding compares in [0, 1] RGB units (``max_distance`` is a Euclidean
distance in that cube, whose diagonal is sqrt(3) ~ 1.73).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional, Sequence, Tuple

import numpy as np
from scipy.spatial import cKDTree

from semslam.errors import SemslamError

#: Class colours stay inside [_LO, _HI] on every channel. The semantic head ends in a sigmoid, which
#: reaches 0 or 1 only at an infinite logit: a target on the cube's faces is learned short of itself,
#: toward its neighbours (measured on room0: the plant, (220, 190, 255), rendered as the box next to it).
_LO, _HI = 0.1, 0.9
#: no class gets mid-grey: an untrained head outputs sigmoid(0) = 0.5, which must decode as unknown
_UNTRAINED = np.array([[128, 128, 128]], dtype=np.uint8)
#: default distance under which a rendered colour counts as a palette colour (about 37/255 per
#: channel when all three are off); the same default as ``SemanticsConfig.max_distance``
DEFAULT_MAX_DISTANCE = 0.25
#: instance ids stay below this in the (class, instance) key
_KEY = np.int64(1) << 32


class PaletteError(SemslamError):
    """A label, colour or palette argument is out of range or has the wrong shape."""


def _candidate_grid(count: int) -> np.ndarray:
    """``(G, 3)`` float64 colours on a regular grid over ``[_LO, _HI]^3``, with ``G`` at least twice
    ``count`` (at least 9 levels a channel), in a fixed order."""
    levels = max(9, int(np.ceil((2 * count) ** (1 / 3))) + 1)
    axis = np.linspace(_LO, _HI, levels)
    r, g, b = np.meshgrid(axis, axis, axis, indexing="ij")
    return np.stack([r.ravel(), g.ravel(), b.ravel()], axis=1)


def _distinct_colours(n: int, taken: np.ndarray) -> np.ndarray:
    """``n`` uint8 colours chosen one by one, each the grid colour farthest from ``taken: (M, 3)``
    uint8, from mid-grey and from those chosen before it (greedy farthest-point sampling: the smallest distance
    between any two colours is as large as the greedy rule makes it). Deterministic."""
    if n == 0:
        return np.zeros((0, 3), dtype=np.uint8)
    taken = np.concatenate([np.asarray(taken, dtype=np.uint8).reshape(-1, 3), _UNTRAINED])
    grid = _candidate_grid(n + len(taken))
    ref = taken.astype(np.float64) / 255.0
    nearest = np.full(len(grid), np.inf)
    for c in ref:
        nearest = np.minimum(nearest, np.linalg.norm(grid - c, axis=1))
    out = np.empty((n, 3), dtype=np.uint8)
    for i in range(n):
        j = int(np.argmax(nearest))
        if nearest[j] < 1.5 / 255:  # every grid colour is taken (cannot happen: G >= 2 (n + M))
            raise PaletteError(f"cannot find {n} distinct colours")
        out[i] = np.round(grid[j] * 255).astype(np.uint8)
        nearest = np.minimum(nearest, np.linalg.norm(grid - grid[j], axis=1))
    return out


def _as_unit_colours(colors: np.ndarray) -> np.ndarray:
    """``(..., 3)`` uint8 or float in [0, 1] -> float32 in [0, 1]."""
    colors = np.asarray(colors)
    if colors.ndim < 1 or colors.shape[-1] != 3:
        raise PaletteError(f"colours must have shape (..., 3), got {colors.shape}")
    if colors.dtype == np.uint8:
        return colors.astype(np.float32) / 255.0
    if not np.issubdtype(colors.dtype, np.floating):
        raise PaletteError(f"colours must be uint8 or float in [0, 1], got dtype {colors.dtype}")
    return colors.astype(np.float32, copy=False)


@dataclass(frozen=True)
class Palette:
    """Class id -> colour table.

    - ``colours``: (num_classes, 3) uint8 RGB; row 0 is black (id 0 = unknown).
    - ``names``: optional class names, one per id (``names[0]`` is the unknown class).

    Ids run from 0 to ``num_classes - 1``. Build one with ``Palette.create(num_classes)``.
    """

    colours: np.ndarray
    names: Optional[Tuple[str, ...]] = None
    _tree: cKDTree = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        c = np.asarray(self.colours)
        if c.ndim != 2 or c.shape[1] != 3 or c.shape[0] < 1:
            raise PaletteError(f"palette colours must be (num_classes, 3), got {c.shape}")
        if c.dtype != np.uint8:
            raise PaletteError(f"palette colours must be uint8, got {c.dtype}")
        if np.any(c[0] != 0):
            raise PaletteError(f"palette colour of id 0 (unknown) must be black, got {tuple(c[0])}")
        if len(np.unique(c, axis=0)) != len(c):
            raise PaletteError("palette colours must be distinct")
        if self.names is not None:
            if len(self.names) != len(c):
                raise PaletteError(f"palette has {len(c)} colours but {len(self.names)} names")
            object.__setattr__(self, "names", tuple(str(n) for n in self.names))
        c = c.copy()
        c.setflags(write=False)
        object.__setattr__(self, "colours", c)
        object.__setattr__(self, "_tree", cKDTree(c.astype(np.float64) / 255.0))

    @classmethod
    def create(cls, num_classes: int, names: Optional[Sequence[str]] = None) -> "Palette":
        """The deterministic palette of ``num_classes`` ids (including 0 = unknown, black)."""
        if int(num_classes) < 1:
            raise PaletteError(f"num_classes must be >= 1 (id 0 is unknown), got {num_classes}")
        black = np.zeros((1, 3), dtype=np.uint8)
        rest = _distinct_colours(int(num_classes) - 1, black)
        return cls(np.concatenate([black, rest]), tuple(names) if names is not None else None)

    @property
    def num_classes(self) -> int:
        """Number of ids, unknown (0) included."""
        return int(self.colours.shape[0])

    @property
    def colours_float(self) -> np.ndarray:
        """``(num_classes, 3)`` float32 colours in [0, 1]."""
        return self.colours.astype(np.float32) / 255.0

    def encode(self, labels: np.ndarray) -> np.ndarray:
        """Colour map ``(H, W, 3)`` uint8 of ``labels: (H, W)`` int ids (any shape ``S`` -> ``S + (3,)``)."""
        labels = np.asarray(labels)
        if not np.issubdtype(labels.dtype, np.integer):
            raise PaletteError(f"labels must be integers, got dtype {labels.dtype}")
        if labels.size and (labels.min() < 0 or labels.max() >= self.num_classes):
            raise PaletteError(
                f"label ids must be in [0, {self.num_classes - 1}], got [{labels.min()}, {labels.max()}]"
            )
        return self.colours[labels]

    def decode(self, colors: np.ndarray, max_distance: float = DEFAULT_MAX_DISTANCE) -> np.ndarray:
        """Labels ``(...)`` int32 of ``colors: (..., 3)`` (uint8, or float in [0, 1]) by nearest palette
        colour; pixels farther than ``max_distance`` (in [0, 1] RGB units) from every colour are 0."""
        unit = _as_unit_colours(colors)
        flat = unit.reshape(-1, 3)
        dist, idx = self._tree.query(flat, k=1, distance_upper_bound=float(max_distance))
        # a miss comes back as index == num_classes with infinite distance
        labels = np.where(np.isfinite(dist), idx, 0).astype(np.int32)
        return labels.reshape(unit.shape[:-1])

    def with_instances(self, pairs: Sequence[Tuple[int, int]]) -> "PanopticPalette":
        """A panoptic palette giving each ``(class, instance)`` pair (instance > 0) its own colour."""
        return PanopticPalette.create(self, pairs)


@dataclass(frozen=True)
class PanopticPalette:
    """Colours for (class, instance) pairs, all distinct from the class colours and each other.

    - ``classes``: the class ``Palette`` (pixels with instance 0 use their class colour).
    - ``pairs``: (P, 2) int32 ``(class, instance)`` with instance > 0, in colour order.
    - ``colours``: (P, 3) uint8, one per pair.
    """

    classes: Palette
    pairs: np.ndarray
    colours: np.ndarray
    _tree: cKDTree = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        pairs = np.asarray(self.pairs, dtype=np.int32).reshape(-1, 2)
        cols = np.asarray(self.colours, dtype=np.uint8).reshape(-1, 3)
        if len(pairs) != len(cols):
            raise PaletteError(f"{len(pairs)} instance pairs but {len(cols)} colours")
        allc = np.concatenate([self.classes.colours, cols])
        if len(np.unique(allc, axis=0)) != len(allc):
            raise PaletteError("instance colours must differ from each other and from every class colour")
        object.__setattr__(self, "pairs", pairs)
        object.__setattr__(self, "colours", cols)
        object.__setattr__(self, "_tree", cKDTree(allc.astype(np.float64) / 255.0))

    @classmethod
    def create(cls, classes: Palette, pairs: Sequence[Tuple[int, int]]) -> "PanopticPalette":
        """Deterministic: the same pairs (in any order) give the same colours."""
        arr = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
        if arr.size:
            if arr[:, 0].min() < 1 or arr[:, 0].max() >= classes.num_classes:
                raise PaletteError(f"instance classes must be in [1, {classes.num_classes - 1}]")
            if arr[:, 1].min() < 1:
                raise PaletteError("instance ids must be >= 1 (0 means no instance)")
        arr = np.unique(arr, axis=0)
        cols = _distinct_colours(len(arr), classes.colours)
        return cls(classes, arr.astype(np.int32), cols)

    def encode(self, labels: np.ndarray, instances: np.ndarray) -> np.ndarray:
        """Colour map ``(H, W, 3)`` uint8 of ``labels, instances: (H, W)`` ints; instance 0 -> class colour.

        A (class, instance > 0) pair missing from the palette raises ``PaletteError``.
        """
        labels = np.asarray(labels)
        instances = np.asarray(instances)
        if labels.shape != instances.shape:
            raise PaletteError(f"labels {labels.shape} and instances {instances.shape} differ in shape")
        out = self.classes.encode(labels).copy()
        has = instances > 0
        if np.any(has):
            # (class, instance) -> one int64 key; look keys up in the sorted pair table
            table = self.pairs[:, 0].astype(np.int64) * _KEY + self.pairs[:, 1]
            order = np.argsort(table)
            sorted_keys = table[order]
            keys = labels[has].astype(np.int64) * _KEY + instances[has].astype(np.int64)
            pos = np.minimum(np.searchsorted(sorted_keys, keys), max(len(sorted_keys) - 1, 0))
            found = (sorted_keys[pos] == keys) if len(sorted_keys) else np.zeros(keys.shape, bool)
            if not np.all(found):
                bad = keys[~found][0]
                raise PaletteError(
                    f"(class, instance) = ({bad // _KEY}, {bad % _KEY}) is not in the panoptic palette"
                )
            out[has] = self.colours[order[pos]]
        return out

    def decode(
        self, colors: np.ndarray, max_distance: float = DEFAULT_MAX_DISTANCE
    ) -> Tuple[np.ndarray, np.ndarray]:
        """``(labels, instances)``, each ``(...)`` int32, of ``colors: (..., 3)`` by nearest colour
        among class and instance colours; beyond ``max_distance`` both are 0."""
        unit = _as_unit_colours(colors)
        dist, idx = self._tree.query(unit.reshape(-1, 3), k=1, distance_upper_bound=float(max_distance))
        n_cls = self.classes.num_classes
        hit = np.isfinite(dist)
        idx = np.where(hit, idx, 0)
        is_inst = hit & (idx >= n_cls)
        inst_row = np.where(is_inst, idx - n_cls, 0)
        labels = np.where(is_inst, self.pairs[inst_row, 0] if len(self.pairs) else 0, idx).astype(np.int32)
        instances = np.where(is_inst, self.pairs[inst_row, 1] if len(self.pairs) else 0, 0).astype(np.int32)
        shape = unit.shape[:-1]
        return labels.reshape(shape), instances.reshape(shape)
