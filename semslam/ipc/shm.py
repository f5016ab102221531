"""A shared-memory ring of RGB-D frame slots with per-slot generation counters.

Layout of the segment (all little-endian)::

    [0, 256)            header: magic, version, slots, height, width, with_labels, write count
    [256, 256+64*N)     one control block per slot: generation u64, ack u64, flags u64
    [data, ...)         N slots: rgb (H,W,3) u8 | depth (H,W) f32 | semantic (H,W) i32 | instance (H,W) i32

A writer bumps the slot's generation to an odd value, copies, then to the next even value; a
``SlotRef`` carries that even value. A reader checks the generation before and after copying, so
it either gets the pixels the reference was made for or ``StaleSlotError`` - never stale or torn
pixels. There is one writer (the creator) and one acking reader per ring.

Full-ring policy: ``overwrite`` reuses the oldest slot at once (realtime: late frames are lost and
their readers get ``StaleSlotError``); ``wait`` makes the writer wait, with a timeout and a stop
check, until the reader has acked the slot it is about to overwrite (lossless).
"""

from __future__ import annotations

import struct
import time
from dataclasses import dataclass
from typing import Callable, Dict, Mapping, Optional, Union

import numpy as np

from semslam.data.frame import RGBDFrame
from semslam.ipc.arrays import ArrayRef
from semslam.ipc.errors import RingTimeoutError, StaleSlotError, TransportError
from semslam.ipc.segment import Segment

_MAGIC = b"SSRING01"
_VERSION = 1
_HEADER = struct.Struct("<8sIIIII")
_HEADER_SIZE = 256
_WRITE_COUNT_OFF = 64  # u64 in the header: frames written so far
_CTRL_SIZE = 64
_GEN, _ACK, _FLAGS = 0, 8, 16  # offsets inside a control block
_ALIGN = 64
_FLAG_SEMANTIC, _FLAG_INSTANCE = 1, 2

POLICIES = ("overwrite", "wait")


def _align(n: int, a: int = _ALIGN) -> int:
    return (n + a - 1) // a * a


@dataclass(frozen=True)
class SlotRef:
    """A frame in a ring: ring (segment) ``name``, ``slot`` index and the ``generation`` written."""

    name: str
    slot: int
    generation: int


class _Layout:
    """Byte offsets of a ring with the given geometry."""

    def __init__(self, slots: int, height: int, width: int, with_labels: bool) -> None:
        self.slots, self.height, self.width, self.with_labels = slots, height, width, with_labels
        hw = height * width
        self.fields = {"rgb": (0, "|u1", (height, width, 3))}
        off = _align(hw * 3)
        self.fields["depth"] = (off, "<f4", (height, width))
        off = _align(off + hw * 4)
        if with_labels:
            self.fields["semantic"] = (off, "<i4", (height, width))
            off = _align(off + hw * 4)
            self.fields["instance"] = (off, "<i4", (height, width))
            off = _align(off + hw * 4)
        self.slot_stride = _align(off, 4096)
        self.data_start = _align(_HEADER_SIZE + _CTRL_SIZE * slots, 4096)
        self.size = self.data_start + self.slot_stride * slots

    def ctrl(self, slot: int) -> int:
        return _HEADER_SIZE + _CTRL_SIZE * slot

    def field_offset(self, slot: int, field: str) -> int:
        return self.data_start + self.slot_stride * slot + self.fields[field][0]


FrameArrays = Union[RGBDFrame, Mapping[str, Optional[np.ndarray]]]


class FrameRing:
    """Shared-memory ring of ``slots`` RGB-D frames of ``height`` x ``width``.

    Create with ``FrameRing.create`` (the creator writes and must unlink: use it as a context
    manager) or ``FrameRing.attach`` (readers). ``read`` returns copies.
    """

    def __init__(self, seg: Segment, layout: _Layout, policy: str, wait_timeout_s: float) -> None:
        self._seg = seg
        self._layout = layout
        self.policy = policy
        self.wait_timeout_s = wait_timeout_s
        self._views: Dict[int, Dict[str, np.ndarray]] = {}

    # ---- construction -------------------------------------------------------------------
    @classmethod
    def create(
        cls,
        name: str,
        slots: int,
        height: int,
        width: int,
        with_labels: bool = False,
        policy: str = "overwrite",
        wait_timeout_s: float = 60.0,
    ) -> "FrameRing":
        """Create the ring segment ``name`` (fails if it exists). The caller owns it."""
        if slots < 2:
            raise ValueError(f"a ring needs at least 2 slots, got {slots}")
        if height <= 0 or width <= 0:
            raise ValueError(f"ring frame size must be positive, got {width}x{height}")
        if policy not in POLICIES:
            raise ValueError(f"ring policy must be one of {POLICIES}, got {policy!r}")
        layout = _Layout(slots, height, width, with_labels)
        seg = Segment.create(name, layout.size)
        _HEADER.pack_into(seg.buf, 0, _MAGIC, _VERSION, slots, height, width, int(with_labels))
        return cls(seg, layout, policy, wait_timeout_s)

    @classmethod
    def attach(cls, name: str) -> "FrameRing":
        """Map an existing ring for reading (``SegmentMissingError`` when it is gone)."""
        seg = Segment.attach(name)
        magic, version, slots, height, width, with_labels = _HEADER.unpack_from(seg.buf, 0)
        if magic != _MAGIC or version != _VERSION:
            seg.close()
            raise TransportError(f"shared-memory segment '{name}' is not a version-{_VERSION} frame ring")
        layout = _Layout(slots, height, width, bool(with_labels))
        if seg.size < layout.size:
            seg.close()
            raise TransportError(f"frame ring '{name}' is truncated ({seg.size} of {layout.size} bytes)")
        return cls(seg, layout, "overwrite", 0.0)

    # ---- properties ---------------------------------------------------------------------
    @property
    def name(self) -> str:
        return self._seg.name

    @property
    def slots(self) -> int:
        return self._layout.slots

    @property
    def height(self) -> int:
        return self._layout.height

    @property
    def width(self) -> int:
        return self._layout.width

    @property
    def with_labels(self) -> bool:
        return self._layout.with_labels

    @property
    def nbytes(self) -> int:
        """Size of the segment in bytes."""
        return self._layout.size

    @property
    def owner(self) -> bool:
        return self._seg.owner

    @property
    def written(self) -> int:
        """Frames written so far."""
        return self._seg.read_u64(_WRITE_COUNT_OFF)

    @staticmethod
    def nbytes_for(slots: int, height: int, width: int, with_labels: bool) -> int:
        """Shared memory a ring of this geometry needs (for sizing /dev/shm)."""
        return _Layout(slots, height, width, with_labels).size

    # ---- writer -------------------------------------------------------------------------
    def _slot_views(self, slot: int) -> Dict[str, np.ndarray]:
        views = self._views.get(slot)
        if views is None:
            views = {}
            for field, (_, dtype, shape) in self._layout.fields.items():
                off = self._layout.field_offset(slot, field)
                count = int(np.prod(shape))
                views[field] = np.frombuffer(self._seg.buf, dtype=dtype, count=count, offset=off).reshape(shape)
            self._views[slot] = views
        return views

    def _check_frame(self, arrays: Mapping[str, Optional[np.ndarray]]) -> None:
        h, w = self.height, self.width
        rgb, depth = arrays.get("rgb"), arrays.get("depth")
        if rgb is None or depth is None:
            raise TransportError("a ring frame needs 'rgb' and 'depth' arrays")
        if rgb.shape != (h, w, 3) or rgb.dtype != np.uint8:
            raise TransportError(
                f"ring '{self.name}' holds {w}x{h} frames: rgb must be ({h}, {w}, 3) uint8, got {rgb.shape} {rgb.dtype}"
            )
        if depth.shape != (h, w):
            raise TransportError(
                f"ring '{self.name}' holds {w}x{h} frames: depth must be ({h}, {w}), got {depth.shape}"
            )
        for key in ("semantic", "instance"):
            a = arrays.get(key)
            if a is None:
                continue
            if not self.with_labels:
                raise TransportError(f"ring '{self.name}' was created without label planes but the frame has '{key}'")
            if a.shape != (h, w):
                raise TransportError(f"ring '{self.name}': {key} must be ({h}, {w}), got {a.shape}")

    def _slot_free(self, slot: int) -> bool:
        ctrl = self._layout.ctrl(slot)
        gen = self._seg.read_u64(ctrl + _GEN)
        return gen == 0 or self._seg.read_u64(ctrl + _ACK) >= gen

    def write(
        self,
        frame: FrameArrays,
        should_stop: Optional[Callable[[], bool]] = None,
        timeout_s: Optional[float] = None,
    ) -> Optional[SlotRef]:
        """Copy one frame into the next slot and return its ``SlotRef``.

        ``frame``: an ``RGBDFrame`` or a mapping with ``rgb`` (H,W,3) uint8, ``depth`` (H,W) float32
        and optional ``semantic``/``instance`` (H,W) int32. With the ``wait`` policy, waits until
        the reader acked the slot (polling, at most ``timeout_s``, default the ring's), returning
        None as soon as ``should_stop()`` is true; raises ``RingTimeoutError`` on timeout.
        """
        if not self._seg.owner:
            raise TransportError(f"frame ring '{self.name}' is attached read-only here; only its creator writes")
        arrays = _frame_arrays(frame)
        self._check_frame(arrays)
        count = self.written
        slot = count % self.slots
        if self.policy == "wait" and not self._slot_free(slot):
            if not self._wait_free(slot, should_stop, self.wait_timeout_s if timeout_s is None else timeout_s):
                return None
        ctrl = self._layout.ctrl(slot)
        gen = self._seg.read_u64(ctrl + _GEN)
        gen += gen & 1  # an interrupted write left it odd: skip to even first
        self._seg.write_u64(ctrl + _GEN, gen + 1)  # odd: being written
        views = self._slot_views(slot)
        views["rgb"][...] = arrays["rgb"]
        views["depth"][...] = arrays["depth"]  # casts to float32 if needed
        flags = 0
        if self.with_labels:
            for key, bit in (("semantic", _FLAG_SEMANTIC), ("instance", _FLAG_INSTANCE)):
                a = arrays.get(key)
                if a is not None:
                    views[key][...] = a
                    flags |= bit
        self._seg.write_u64(ctrl + _FLAGS, flags)
        self._seg.write_u64(ctrl + _GEN, gen + 2)
        self._seg.write_u64(_WRITE_COUNT_OFF, count + 1)
        return SlotRef(self.name, slot, gen + 2)

    def _wait_free(self, slot: int, should_stop: Optional[Callable[[], bool]], timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        pause = 0.0002
        while not self._slot_free(slot):
            if should_stop is not None and should_stop():
                return False
            if time.monotonic() > deadline:
                raise RingTimeoutError(
                    f"frame ring '{self.name}': the reader has not released slot {slot} for {timeout_s:.1f} s"
                )
            time.sleep(pause)
            pause = min(pause * 2, 0.005)  # short first waits keep latency low, longer ones save CPU
        return True

    # ---- reader -------------------------------------------------------------------------
    def _check_ref(self, ref: SlotRef) -> int:
        if ref.name != self.name:
            raise TransportError(f"slot reference is for ring '{ref.name}', not '{self.name}'")
        if not 0 <= ref.slot < self.slots:
            raise TransportError(f"ring '{self.name}' has {self.slots} slots, reference names slot {ref.slot}")
        return self._layout.ctrl(ref.slot)

    def read(self, ref: SlotRef, ack: bool = False) -> Dict[str, Optional[np.ndarray]]:
        """Copies of the frame ``ref`` names: ``rgb``, ``depth``, ``semantic``, ``instance`` (None if absent).

        Raises ``StaleSlotError`` when the slot was overwritten since ``ref`` was made (checked
        before and after copying). ``ack=True`` releases the slot to a waiting writer.
        """
        ctrl = self._check_ref(ref)
        gen_before = self._seg.read_u64(ctrl + _GEN)
        if gen_before != ref.generation:
            raise StaleSlotError(
                f"ring '{self.name}' slot {ref.slot} now holds generation {gen_before}, not {ref.generation}: the "
                "frame was overwritten"
            )
        flags = self._seg.read_u64(ctrl + _FLAGS)
        views = self._slot_views(ref.slot)
        out: Dict[str, Optional[np.ndarray]] = {"rgb": views["rgb"].copy(), "depth": views["depth"].copy()}
        out["semantic"] = views["semantic"].copy() if flags & _FLAG_SEMANTIC else None
        out["instance"] = views["instance"].copy() if flags & _FLAG_INSTANCE else None
        if self._seg.read_u64(ctrl + _GEN) != ref.generation:
            raise StaleSlotError(f"ring '{self.name}' slot {ref.slot} was overwritten while it was read")
        if ack:
            self.ack(ref)
        return out

    def latest(self) -> Optional[SlotRef]:
        """The newest complete frame (for readers that only want the latest, e.g. a viewer), or None."""
        count = self.written
        if count == 0:
            return None
        slot = (count - 1) % self.slots
        gen = self._seg.read_u64(self._layout.ctrl(slot) + _GEN)
        if gen & 1:  # being overwritten right now: the writer has lapped the ring
            return None
        return SlotRef(self.name, slot, gen)

    def ack(self, ref: SlotRef) -> None:
        """Tell the writer the frame ``ref`` is no longer needed (its slot may be overwritten)."""
        ctrl = self._check_ref(ref)
        if self._seg.read_u64(ctrl + _ACK) < ref.generation:
            self._seg.write_u64(ctrl + _ACK, ref.generation)

    def is_current(self, ref: SlotRef) -> bool:
        """Whether the slot still holds the frame ``ref`` names."""
        return self._seg.read_u64(self._check_ref(ref) + _GEN) == ref.generation

    def array_refs(self, ref: SlotRef) -> Dict[str, ArrayRef]:
        """Per-array references (``rgb``, ``depth`` and the label planes written) for messages.

        Each carries the slot's generation counter, so ``arrays.to_array`` checks staleness too.
        """
        ctrl = self._check_ref(ref)
        flags = self._seg.read_u64(ctrl + _FLAGS)
        refs = {}
        for field, (_, dtype, shape) in self._layout.fields.items():
            if field == "semantic" and not flags & _FLAG_SEMANTIC:
                continue
            if field == "instance" and not flags & _FLAG_INSTANCE:
                continue
            refs[field] = ArrayRef(
                self.name, self._layout.field_offset(ref.slot, field), dtype, shape, ref.generation, ctrl + _GEN
            )
        return refs

    # ---- teardown -----------------------------------------------------------------------
    def close(self) -> None:
        """Unmap (idempotent). The creator must also ``unlink``."""
        self._views.clear()
        self._seg.close()

    def unlink(self) -> None:
        """Remove the segment name (creator only; idempotent)."""
        self._seg.unlink()

    def __enter__(self) -> "FrameRing":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
        if self._seg.owner:
            self.unlink()


def _frame_arrays(frame: FrameArrays) -> Mapping[str, Optional[np.ndarray]]:
    if isinstance(frame, RGBDFrame):
        return {"rgb": frame.rgb, "depth": frame.depth, "semantic": frame.semantic, "instance": frame.instance}
    return frame
