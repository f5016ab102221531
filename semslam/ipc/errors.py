"""Transport errors. All are ``SemslamError`` subclasses with one-line messages."""

from __future__ import annotations

from semslam.errors import SemslamError


class TransportError(SemslamError):
    """A transport resource (socket, endpoint, shared-memory segment) cannot be used as asked."""


class ProtocolError(TransportError):
    """A message cannot be decoded: unknown kind, schema version mismatch, malformed payload."""


class StaleSlotError(TransportError):
    """A shared-memory slot was overwritten (or is being written) since its reference was made."""


class ShmFullError(TransportError):
    """Shared memory (/dev/shm) has no room for a new segment."""


class SegmentMissingError(TransportError):
    """A shared-memory segment named by a reference does not exist (any more)."""


class RingTimeoutError(TransportError):
    """A ring writer waited too long for the reader to release the slot it must overwrite."""


class SendTimeoutError(TransportError):
    """A lossless send could not complete within its timeout (the peer is not reading)."""


class KeyframeMissingError(TransportError):
    """A keyframe is neither in shared memory nor in the spill folder (removed, or never stored)."""
