"""How arrays travel in messages: a reference into shared memory, or inline bytes.

- ``ArrayRef``: (segment ``name``, byte ``offset``, ``dtype``, ``shape``, ``generation``) plus
  where the segment keeps the generation counter (``gen_offset``, -1 = none). Same host only.
- ``InlineArray`` / ``np.ndarray``: the bytes themselves (a peer on another host). The codec
  encodes both the same way and decodes them to ``np.ndarray``.

``to_array`` turns any of them into a numpy array (a private copy for references).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, Optional, Tuple, Union

import numpy as np

from semslam.ipc.errors import ProtocolError, SegmentMissingError, StaleSlotError
from semslam.ipc.segment import Segment

#: dtype kinds allowed on the wire: bool, ints, floats, complex (never object: no pickle).
SAFE_DTYPE_KINDS = "biufc"


def check_dtype(dtype: Union[str, np.dtype]) -> np.dtype:
    """A numpy dtype that is safe to rebuild from bytes, else ``ProtocolError``."""
    try:
        dt = np.dtype(dtype)
    except TypeError:
        raise ProtocolError(f"array dtype {dtype!r} is not a numpy dtype") from None
    if dt.kind not in SAFE_DTYPE_KINDS or dt.fields is not None or dt.subdtype is not None:
        raise ProtocolError(f"array dtype {dt.str!r} is not allowed on the wire (plain numeric dtypes only)")
    return dt


@dataclass(frozen=True)
class ArrayRef:
    """A (read-only by convention) array inside a shared-memory segment.

    ``generation`` is the value the segment's counter at ``gen_offset`` must hold for the bytes
    to be the ones referenced; -1 for ``gen_offset`` means the segment has no counter.
    """

    name: str
    offset: int
    dtype: str
    shape: Tuple[int, ...]
    generation: int = 0
    gen_offset: int = -1

    def __post_init__(self) -> None:
        object.__setattr__(self, "shape", tuple(int(s) for s in self.shape))
        object.__setattr__(self, "dtype", check_dtype(self.dtype).str)

    @property
    def nbytes(self) -> int:
        return int(np.prod(self.shape, dtype=np.int64)) * np.dtype(self.dtype).itemsize


@dataclass(frozen=True)
class InlineArray:
    """An array as bytes: ``dtype`` (numpy str), ``shape``, C-order ``data``."""

    dtype: str
    shape: Tuple[int, ...]
    data: bytes

    @classmethod
    def from_array(cls, a: np.ndarray) -> "InlineArray":
        a = np.ascontiguousarray(a)
        check_dtype(a.dtype)
        return cls(a.dtype.str, tuple(a.shape), a.tobytes())

    def to_array(self) -> np.ndarray:
        dt = check_dtype(self.dtype)
        shape = tuple(int(s) for s in self.shape)
        expected = int(np.prod(shape, dtype=np.int64)) * dt.itemsize
        if len(self.data) != expected:
            raise ProtocolError(f"inline array {dt.str}{list(shape)} needs {expected} bytes, got {len(self.data)}")
        return np.frombuffer(self.data, dtype=dt).reshape(shape).copy()


ArrayField = Union[np.ndarray, InlineArray, ArrayRef]


class SegmentCache:
    """Segments a process keeps mapped to resolve references quickly (e.g. the frame ring).

    Not shared between processes; ``close`` unmaps all. Only for long-lived segments: a cached
    mapping keeps the memory of an unlinked segment alive.
    """

    def __init__(self) -> None:
        self._segments: Dict[str, Segment] = {}

    def get(self, name: str) -> Segment:
        seg = self._segments.get(name)
        if seg is None or seg.closed:
            seg = Segment.attach(name)
            self._segments[name] = seg
        return seg

    def close(self) -> None:
        for seg in self._segments.values():
            seg.close()
        self._segments.clear()


def copy_from_segment(seg: Segment, ref: ArrayRef) -> np.ndarray:
    """Copy the referenced bytes out of ``seg``, checking the generation before and after.

    Raises ``StaleSlotError`` if the counter differs from ``ref.generation`` at either check (the
    writer bumps it to an odd value before writing, so a read racing a write is caught too).
    """
    if ref.offset < 0 or ref.offset + ref.nbytes > seg.size:
        raise ProtocolError(
            f"array reference {ref.offset}+{ref.nbytes} bytes overruns segment '{ref.name}' ({seg.size} bytes)"
        )
    if ref.gen_offset >= 0 and seg.read_u64(ref.gen_offset) != ref.generation:
        raise StaleSlotError(
            f"segment '{ref.name}' slot at {ref.gen_offset} was overwritten "
            f"(generation {seg.read_u64(ref.gen_offset)}, reference has {ref.generation})"
        )
    count = int(np.prod(ref.shape, dtype=np.int64))
    view = np.frombuffer(seg.buf, dtype=np.dtype(ref.dtype), count=count, offset=ref.offset)
    out = view.reshape(ref.shape).copy()
    del view  # release the mmap export at once so the segment can be closed
    if ref.gen_offset >= 0 and seg.read_u64(ref.gen_offset) != ref.generation:
        raise StaleSlotError(f"segment '{ref.name}' slot at {ref.gen_offset} was overwritten while it was read")
    return out


def to_array(value: ArrayField, cache: Optional[SegmentCache] = None) -> np.ndarray:
    """Any array form of a message as a numpy array.

    ``np.ndarray`` is returned as is; ``InlineArray`` is decoded; ``ArrayRef`` is copied out of
    shared memory (through ``cache`` when given, else the segment is mapped just for this read).
    Raises ``StaleSlotError`` / ``SegmentMissingError`` for references that no longer hold.
    """
    if isinstance(value, np.ndarray):
        return value
    if isinstance(value, InlineArray):
        return value.to_array()
    if isinstance(value, ArrayRef):
        if cache is not None:
            return copy_from_segment(cache.get(value.name), value)
        seg = Segment.attach(value.name)
        try:
            return copy_from_segment(seg, value)
        finally:
            seg.close()
    raise TypeError(f"not an array field: {type(value).__name__}")


__all__ = [
    "ArrayField",
    "ArrayRef",
    "InlineArray",
    "SegmentCache",
    "SegmentMissingError",
    "check_dtype",
    "copy_from_segment",
    "to_array",
]
