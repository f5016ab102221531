"""msgpack codec for ``semslam.ipc.messages``: ``encode(msg) -> bytes``, ``decode(bytes) -> msg``.

Wire format: a msgpack map ``{"kind": str, "v": int, "seq": int, "stamp_ns": int, "payload": map}``.
Inside payloads, numpy arrays (and ``InlineArray``) are msgpack extension type 1 holding a u32
header length, a msgpack header ``[dtype str, shape]`` and the raw C-order bytes (one copy each
way), and decode to ``np.ndarray``; the reference dataclasses
(``ArrayRef``, ``SlotRef``, ``KeyframeRef``) are extension type 2 holding ``[type name, fields]``;
enums travel as their values. Nothing is ever pickled.
"""

from __future__ import annotations

import dataclasses
import enum
import struct
from typing import Any, Dict, Type

import msgpack
import numpy as np

from semslam.ipc.arrays import ArrayRef, InlineArray, check_dtype
from semslam.ipc.errors import ProtocolError
from semslam.ipc.keyframe_store import KeyframeRef
from semslam.ipc.messages import MESSAGE_TYPES, Message
from semslam.ipc.shm import SlotRef

EXT_NDARRAY = 1
EXT_STRUCT = 2

#: Reference dataclasses allowed inside payloads, by wire name.
STRUCT_TYPES: Dict[str, Type[Any]] = {cls.__name__: cls for cls in (ArrayRef, SlotRef, KeyframeRef)}

_ENVELOPE_KEYS = ("kind", "v", "seq", "stamp_ns", "payload")
_BASE_FIELDS = ("seq", "stamp_ns")


def _pack_array(a: np.ndarray) -> msgpack.ExtType:
    a = np.ascontiguousarray(a)
    check_dtype(a.dtype)
    header = msgpack.packb([a.dtype.str, list(a.shape)])
    body = b"".join((struct.pack("<I", len(header)), header, a.reshape(-1).view(np.uint8).data))
    return msgpack.ExtType(EXT_NDARRAY, body)


def _unpack_array(data: bytes) -> np.ndarray:
    if len(data) < 4:
        raise ProtocolError("inline array extension is truncated")
    (hlen,) = struct.unpack_from("<I", data, 0)
    try:
        dtype, shape = msgpack.unpackb(data[4:4 + hlen], raw=False)
    except Exception:
        raise ProtocolError("inline array extension has a corrupt header") from None
    dt = check_dtype(dtype)
    shape = tuple(int(s) for s in shape)
    count = int(np.prod(shape, dtype=np.int64))
    if len(data) - 4 - hlen != count * dt.itemsize:
        raise ProtocolError(
            f"inline array {dt.str}{list(shape)} needs {count * dt.itemsize} bytes, got {len(data) - 4 - hlen}"
        )
    return np.frombuffer(data, dtype=dt, count=count, offset=4 + hlen).reshape(shape).copy()


def _default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        return _pack_array(obj)
    if isinstance(obj, InlineArray):
        return _pack_array(obj.to_array())
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, enum.Enum):
        return obj.value
    name = type(obj).__name__
    if STRUCT_TYPES.get(name) is type(obj):
        fields = {f.name: getattr(obj, f.name) for f in dataclasses.fields(obj)}
        return msgpack.ExtType(EXT_STRUCT, msgpack.packb([name, fields], default=_default, use_bin_type=True))
    raise TypeError(
        f"cannot encode {type(obj).__name__} in a message (numbers, strings, bytes, lists, dicts, arrays, references)"
    )


def _unpack(data: bytes) -> Any:
    return msgpack.unpackb(data, ext_hook=_ext_hook, raw=False, strict_map_key=False, use_list=True)


def _ext_hook(code: int, data: bytes) -> Any:
    if code == EXT_NDARRAY:
        return _unpack_array(data)
    if code == EXT_STRUCT:
        name, fields = _unpack(data)
        cls = STRUCT_TYPES.get(name)
        if cls is None:
            raise ProtocolError(f"unknown reference type {name!r} in message")
        try:
            return cls(**fields)
        except TypeError as e:
            raise ProtocolError(f"reference {name} does not match its schema: {e}") from None
    raise ProtocolError(f"unknown msgpack extension type {code}")


def encode(msg: Message) -> bytes:
    """The wire bytes of ``msg`` (a registered message dataclass)."""
    cls = type(msg)
    if MESSAGE_TYPES.get(cls.KIND) is not cls:
        raise TypeError(f"{cls.__name__} is not a registered message type")
    payload = {f.name: getattr(msg, f.name) for f in dataclasses.fields(msg) if f.name not in _BASE_FIELDS}
    envelope = {
        "kind": cls.KIND,
        "v": cls.VERSION,
        "seq": int(msg.seq),
        "stamp_ns": int(msg.stamp_ns),
        "payload": payload,
    }
    return msgpack.packb(envelope, default=_default, use_bin_type=True)


def decode(data: bytes) -> Message:
    """The message in ``data``; ``ProtocolError`` for unknown kinds, version mismatches, bad payloads."""
    try:
        envelope = _unpack(data)
    except ProtocolError:
        raise
    except Exception as e:  # msgpack raises several unrelated types for corrupt input
        raise ProtocolError(f"message is not valid msgpack: {type(e).__name__}: {e}") from None
    if not isinstance(envelope, dict) or any(k not in envelope for k in _ENVELOPE_KEYS):
        raise ProtocolError(f"message is not a {{{', '.join(_ENVELOPE_KEYS)}}} map")
    kind, version = envelope["kind"], envelope["v"]
    cls = MESSAGE_TYPES.get(kind) if isinstance(kind, str) else None
    if cls is None:
        raise ProtocolError(f"unknown message kind {kind!r} (known: {', '.join(sorted(MESSAGE_TYPES))})")
    if version != cls.VERSION:
        raise ProtocolError(
            f"message kind '{kind}' has schema version {version!r} but this build speaks version {cls.VERSION}"
        )
    payload = envelope["payload"]
    if not isinstance(payload, dict):
        raise ProtocolError(f"message '{kind}' payload is not a map")
    try:
        return cls(**payload, seq=envelope["seq"], stamp_ns=envelope["stamp_ns"])
    except TypeError as e:
        raise ProtocolError(f"message '{kind}' v{version} payload does not match its schema: {e}") from None
