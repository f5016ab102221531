"""Keyframe images in shared memory under a RAM budget, spilling to .npy files past it.

One segment per keyframe, named ``<prefix>kf<id>`` (the prefix is run-specific, so the
orchestrator can sweep what a crashed run left). While the segments' total size would exceed the
budget, the *oldest* keyframes move to ``<spill_dir>/kf<id>_<plane>.npy`` (recent keyframes are
trained on most often, so they stay in RAM). A move writes the files (atomically, by rename)
before unlinking the segment, so a reader always finds one of the two: a ``KeyframeRef`` stays
valid for the keyframe's whole life wherever the keyframe lives now.

Segment layout: magic (8 bytes), generation u64 (1 once written), header length u32, a msgpack
header ``{"kf_id", "arrays": {plane: [offset, dtype, shape]}}``, data from byte 1024.
"""

from __future__ import annotations

import os
import struct
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, Optional, Union

import msgpack
import numpy as np

from semslam.ipc.arrays import ArrayRef, copy_from_segment
from semslam.ipc.errors import KeyframeMissingError, SegmentMissingError, ShmFullError, TransportError
from semslam.ipc.segment import Segment, unlink_segment

_MAGIC = b"SSKF0001"
_GEN_OFF = 8
_HLEN_OFF = 16
_HEADER_START = 20
_DATA_START = 1024
_WRITTEN = 1  # generation of a complete segment
PLANES = ("rgb", "depth", "semantic")
_DTYPES = {"rgb": np.dtype(np.uint8), "depth": np.dtype(np.float32), "semantic": np.dtype(np.int32)}


def segment_name(prefix: str, kf_id: int) -> str:
    """Name of keyframe ``kf_id``'s segment."""
    return f"{prefix}kf{int(kf_id)}"


def spill_path(spill_dir: Union[str, Path], kf_id: int, plane: str) -> Path:
    """File of one image plane of a spilled keyframe."""
    return Path(spill_dir) / f"kf{int(kf_id)}_{plane}.npy"


@dataclass(frozen=True)
class KeyframeRef:
    """Where keyframe ``kf_id``'s images are: shared memory ``segment`` (``arrays`` give the
    offsets there) and, once spilled, .npy files in ``spill_dir``. msgpack-able (codec ext type)."""

    kf_id: int
    segment: str
    spill_dir: str
    arrays: Dict[str, ArrayRef] = field(default_factory=dict)

    @property
    def planes(self):
        return tuple(self.arrays)


def _read_segment_arrays(seg: Segment, ref_arrays: Optional[Dict[str, ArrayRef]] = None) -> Dict[str, np.ndarray]:
    if bytes(seg.buf[:8]) != _MAGIC:
        raise TransportError(f"shared-memory segment '{seg.name}' is not a keyframe segment")
    if ref_arrays is None:
        hlen = struct.unpack_from("<I", seg.buf, _HLEN_OFF)[0]
        header = msgpack.unpackb(bytes(seg.buf[_HEADER_START:_HEADER_START + hlen]), raw=False)
        ref_arrays = {
            plane: ArrayRef(seg.name, off, dtype, tuple(shape), _WRITTEN, _GEN_OFF)
            for plane, (off, dtype, shape) in header["arrays"].items()
        }
    return {plane: copy_from_segment(seg, ref) for plane, ref in ref_arrays.items()}


def _read_spilled(spill_dir: Union[str, Path], kf_id: int, planes) -> Optional[Dict[str, np.ndarray]]:
    out = {}
    for plane in planes:
        p = spill_path(spill_dir, kf_id, plane)
        try:
            out[plane] = np.array(np.load(p, mmap_mode="r", allow_pickle=False))
        except FileNotFoundError:
            return None
    return out


def read_keyframe(ref: KeyframeRef) -> Dict[str, np.ndarray]:
    """Copies of a keyframe's images (``rgb`` (H,W,3) uint8, ``depth`` (H,W) float32, optional
    ``semantic`` (H,W) int32) from shared memory or the spill folder, in any process.

    Raises ``KeyframeMissingError`` when the keyframe was removed.
    """
    try:
        seg = Segment.attach(ref.segment)
    except SegmentMissingError:
        seg = None
    if seg is not None:
        try:
            return _read_segment_arrays(seg, dict(ref.arrays) or None)
        finally:
            seg.close()  # never keep it mapped: that would pin the RAM of a spilled keyframe
    planes = tuple(ref.arrays) or ("rgb", "depth")
    arrays = _read_spilled(ref.spill_dir, ref.kf_id, planes)
    if arrays is None:
        raise KeyframeMissingError(
            f"keyframe {ref.kf_id} is neither in shared memory nor in '{ref.spill_dir}' (removed?)"
        )
    return arrays


def keyframe_arrays(images) -> Dict[str, np.ndarray]:
    """The images of a ``KeyframeMsg.images`` (a ``KeyframeRef`` or a dict of array fields)."""
    from semslam.ipc.arrays import to_array

    if isinstance(images, KeyframeRef):
        return read_keyframe(images)
    if isinstance(images, dict):
        return {k: to_array(v) for k, v in images.items() if v is not None}
    raise TypeError(f"keyframe images must be a KeyframeRef or a dict, got {type(images).__name__}")


@dataclass
class _Entry:
    ref: KeyframeRef
    nbytes: int
    in_shm: bool


class KeyframeStore:
    """The keyframe manager's store (``create``) or another process's view of it (``attach``).

    ``prefix``: run-specific segment-name prefix; ``spill_dir``: folder for spilled keyframes;
    ``ram_budget_bytes``: most shared memory the keyframe segments may take together.
    """

    def __init__(self, prefix: str, spill_dir: Union[str, Path], ram_budget_bytes: int, owner: bool) -> None:
        self.prefix = prefix
        self.spill_dir = Path(spill_dir)
        self.ram_budget_bytes = int(ram_budget_bytes)
        self.owner = owner
        self._entries: "OrderedDict[int, _Entry]" = OrderedDict()
        self.shm_bytes = 0
        self.shm_full_spills = 0  # keyframes sent to disk because /dev/shm itself was full

    @classmethod
    def create(cls, prefix: str, spill_dir: Union[str, Path], ram_budget_bytes: int) -> "KeyframeStore":
        """The owning store (one per run, in the keyframe manager). Creates ``spill_dir``."""
        if ram_budget_bytes < 0:
            raise ValueError(f"keyframe RAM budget must be >= 0, got {ram_budget_bytes}")
        Path(spill_dir).mkdir(parents=True, exist_ok=True)
        return cls(prefix, spill_dir, ram_budget_bytes, owner=True)

    @classmethod
    def attach(cls, prefix: str, spill_dir: Union[str, Path]) -> "KeyframeStore":
        """A reader for keyframes by id in another process (``get`` only)."""
        return cls(prefix, spill_dir, 0, owner=False)

    # ---- owner --------------------------------------------------------------------------
    def put(self, kf_id: int, rgb: np.ndarray, depth: np.ndarray, semantic: Optional[np.ndarray] = None) -> KeyframeRef:
        """Store keyframe ``kf_id``'s images (replacing any earlier ones) and return its reference.

        ``rgb`` (H,W,3) uint8, ``depth`` (H,W) float32 metres, ``semantic`` optional (H,W) int32.
        """
        self._require_owner("put")
        kf_id = int(kf_id)
        planes = {"rgb": rgb, "depth": depth, "semantic": semantic}
        arrays = {}
        h, w = depth.shape[:2] if depth.ndim == 2 else (-1, -1)
        for plane, a in planes.items():
            if a is None:
                continue
            a = np.ascontiguousarray(a, dtype=_DTYPES[plane])
            want = (h, w, 3) if plane == "rgb" else (h, w)
            if a.shape != want or h < 0:
                raise TransportError(f"keyframe {kf_id}: {plane} must be {want}, got {a.shape}")
            arrays[plane] = a
        if kf_id in self._entries:
            self.remove(kf_id)
        layout, off = {}, _DATA_START
        for plane, a in arrays.items():
            layout[plane] = [off, a.dtype.str, list(a.shape)]
            off += (a.nbytes + 63) // 64 * 64
        size = off
        name = segment_name(self.prefix, kf_id)
        ref = KeyframeRef(
            kf_id,
            name,
            str(self.spill_dir),
            {p: ArrayRef(name, o, d, tuple(s), _WRITTEN, _GEN_OFF) for p, (o, d, s) in layout.items()},
        )
        if size > self.ram_budget_bytes:
            self._write_spill(kf_id, arrays)
            self._entries[kf_id] = _Entry(ref, size, in_shm=False)
            return ref
        self._evict_until(self.ram_budget_bytes - size)
        header = msgpack.packb({"kf_id": kf_id, "arrays": layout})
        if _HEADER_START + len(header) > _DATA_START:
            raise ValueError("keyframe header too large")
        try:
            seg = Segment.create(name, size)
        except ShmFullError:
            # /dev/shm is smaller than the budget says (e.g. docker's 64 MB default): keep going on disk
            self.shm_full_spills += 1
            self._write_spill(kf_id, arrays)
            self._entries[kf_id] = _Entry(ref, size, in_shm=False)
            return ref
        try:
            seg.buf[:8] = _MAGIC
            struct.pack_into("<I", seg.buf, _HLEN_OFF, len(header))
            seg.buf[_HEADER_START:_HEADER_START + len(header)] = header
            for plane, a in arrays.items():
                o = layout[plane][0]
                seg.buf[o:o + a.nbytes] = a.reshape(-1).view(np.uint8)
            seg.write_u64(_GEN_OFF, _WRITTEN)  # last: readers accept the segment only now
        except BaseException:
            seg.close()
            seg.unlink()
            raise
        seg.close()
        self._entries[kf_id] = _Entry(ref, size, in_shm=True)
        self.shm_bytes += size
        return ref

    def _write_spill(self, kf_id: int, arrays: Dict[str, np.ndarray]) -> None:
        for plane, a in arrays.items():
            final = spill_path(self.spill_dir, kf_id, plane)
            tmp = final.with_name(final.name + ".tmp")
            with open(tmp, "wb") as f:
                np.save(f, a, allow_pickle=False)
            os.replace(tmp, final)  # atomic: a reader sees a whole file or none

    def _evict_until(self, limit: int) -> None:
        """Spill the oldest shared-memory keyframes until at most ``limit`` bytes remain in RAM."""
        for kf_id, entry in list(self._entries.items()):
            if self.shm_bytes <= limit:
                break
            if not entry.in_shm:
                continue
            seg = Segment.attach(entry.ref.segment)
            try:
                arrays = _read_segment_arrays(seg, dict(entry.ref.arrays))
            finally:
                seg.close()
            self._write_spill(kf_id, arrays)
            unlink_segment(entry.ref.segment)  # files first, then the segment: readers find one of them
            entry.in_shm = False
            self.shm_bytes -= entry.nbytes

    def remove(self, kf_id: int) -> bool:
        """Forget keyframe ``kf_id`` (segment unlinked, spill files deleted); False if unknown."""
        self._require_owner("remove")
        entry = self._entries.pop(int(kf_id), None)
        if entry is None:
            return False
        if entry.in_shm:
            unlink_segment(entry.ref.segment)
            self.shm_bytes -= entry.nbytes
        for plane in entry.ref.arrays:
            spill_path(self.spill_dir, kf_id, plane).unlink(missing_ok=True)
        return True

    def ref(self, kf_id: int) -> KeyframeRef:
        """The reference of a stored keyframe (owner)."""
        try:
            return self._entries[int(kf_id)].ref
        except KeyError:
            raise KeyframeMissingError(f"keyframe {kf_id} is not in the store") from None

    def location(self, kf_id: int) -> str:
        """``shm`` or ``disk`` (owner)."""
        self._require_owner("location")
        return "shm" if self._entries[int(kf_id)].in_shm else "disk"

    def ids(self):
        return list(self._entries)

    def __len__(self) -> int:
        return len(self._entries)

    def __contains__(self, kf_id: int) -> bool:
        return int(kf_id) in self._entries

    # ---- any process --------------------------------------------------------------------
    def get(self, ref_or_id: Union[KeyframeRef, int]) -> Dict[str, np.ndarray]:
        """Copies of a keyframe's images, by reference or id (see ``read_keyframe``)."""
        if isinstance(ref_or_id, KeyframeRef):
            return read_keyframe(ref_or_id)
        kf_id = int(ref_or_id)
        if self.owner:
            return read_keyframe(self.ref(kf_id))
        # A reader knows only the naming scheme: the segment's header or the files say the rest.
        try:
            seg = Segment.attach(segment_name(self.prefix, kf_id))
        except SegmentMissingError:
            seg = None
        if seg is not None:
            try:
                return _read_segment_arrays(seg)
            finally:
                seg.close()
        planes = [p for p in PLANES if spill_path(self.spill_dir, kf_id, p).exists()]
        arrays = _read_spilled(self.spill_dir, kf_id, planes) if planes else None
        if not arrays:
            raise KeyframeMissingError(f"keyframe {kf_id} is neither in shared memory nor in '{self.spill_dir}'")
        return arrays

    read = staticmethod(read_keyframe)

    # ---- teardown -----------------------------------------------------------------------
    def close(self) -> None:
        """Nothing stays mapped between calls; kept for symmetry (and readers)."""

    def unlink_all(self, keep_spill: bool = False) -> None:
        """Owner: unlink every segment this store made and (unless ``keep_spill``) delete spill files."""
        if not self.owner:
            return
        for kf_id in list(self._entries):
            entry = self._entries[kf_id]
            if entry.in_shm:
                unlink_segment(entry.ref.segment)
            if not keep_spill:
                for plane in entry.ref.arrays:
                    spill_path(self.spill_dir, kf_id, plane).unlink(missing_ok=True)
        self._entries.clear()
        self.shm_bytes = 0

    def __enter__(self) -> "KeyframeStore":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
        self.unlink_all()

    def _require_owner(self, what: str) -> None:
        if not self.owner:
            raise TransportError(f"KeyframeStore.{what}: this process attached the store read-only")
