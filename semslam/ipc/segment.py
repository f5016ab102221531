"""POSIX shared-memory segments, without multiprocessing's resource tracker.

``multiprocessing.shared_memory`` in Python 3.11 registers every *attach* with the resource
tracker, which then unlinks the segment when the attaching process exits (or warns about a
"leak"). Ownership here is explicit instead: the process that creates a segment unlinks it, and
crash safety comes from run-specific name prefixes swept by the orchestrator (``sweep_segments``).
"""

from __future__ import annotations

import _posixshmem  # CPython's shm_open/shm_unlink (the module multiprocessing uses)
import errno
import mmap
import os
import re
import struct
from pathlib import Path
from typing import List, Optional

from semslam.ipc.errors import SegmentMissingError, ShmFullError, TransportError

_NAME_RE = re.compile(r"^[A-Za-z0-9_.\-]{1,200}$")
#: Where Linux exposes POSIX shared memory as files (used only by ``sweep_segments``/``list_segments``).
SHM_DIR = Path("/dev/shm")


def check_segment_name(name: str) -> str:
    """A segment name: letters, digits, ``_ . -``; no slash (it is added for shm_open)."""
    if not isinstance(name, str) or not _NAME_RE.match(name):
        raise TransportError(
            f"invalid shared-memory segment name {name!r} (letters, digits, '_', '.', '-'; at most 200)"
        )
    return name


class Segment:
    """One mapped POSIX shared-memory segment. ``buf`` is the writable mmap.

    Use ``Segment.create`` (owner: must ``unlink``) or ``Segment.attach``. Numpy views into ``buf``
    must be dropped before ``close`` (mmap refuses to close while buffers are exported).
    """

    def __init__(self, name: str, buf: mmap.mmap, owner: bool) -> None:
        self.name = name
        self.buf: Optional[mmap.mmap] = buf
        self.owner = owner
        self.size = len(buf)

    @classmethod
    def create(cls, name: str, size: int) -> "Segment":
        """Create a new segment of ``size`` bytes (zero-filled); fails if the name exists."""
        check_segment_name(name)
        if size <= 0:
            raise ValueError(f"segment size must be positive, got {size}")
        try:
            fd = _posixshmem.shm_open("/" + name, os.O_CREAT | os.O_EXCL | os.O_RDWR, mode=0o600)
        except FileExistsError:
            raise TransportError(
                f"shared-memory segment '{name}' already exists (another run, or a leak: sweep it)"
            ) from None
        try:
            os.ftruncate(fd, size)
            _reserve(fd, size)
            buf = mmap.mmap(fd, size)
        except OSError as e:
            os.close(fd)
            _posixshmem.shm_unlink("/" + name)
            cls_err = ShmFullError if e.errno in (errno.ENOSPC, errno.ENOMEM) else TransportError
            raise cls_err(
                f"cannot allocate {size / 2**20:.1f} MiB of shared memory for '{name}': {e.strerror} "
                "(is /dev/shm large enough? docker: --shm-size)"
            ) from None
        os.close(fd)
        return cls(name, buf, owner=True)

    @classmethod
    def attach(cls, name: str) -> "Segment":
        """Map an existing segment; ``SegmentMissingError`` when it does not exist."""
        check_segment_name(name)
        try:
            fd = _posixshmem.shm_open("/" + name, os.O_RDWR, mode=0o600)
        except FileNotFoundError:
            raise SegmentMissingError(f"shared-memory segment '{name}' does not exist") from None
        try:
            size = os.fstat(fd).st_size
            if size == 0:
                raise SegmentMissingError(f"shared-memory segment '{name}' is empty (being created or torn down)")
            buf = mmap.mmap(fd, size)
        finally:
            os.close(fd)
        return cls(name, buf, owner=False)

    @property
    def closed(self) -> bool:
        return self.buf is None

    def read_u64(self, offset: int) -> int:
        return struct.unpack_from("<Q", self.buf, offset)[0]

    def write_u64(self, offset: int, value: int) -> None:
        struct.pack_into("<Q", self.buf, offset, value)

    def close(self) -> None:
        """Unmap (idempotent). Raises ``BufferError`` if numpy views into it are still alive."""
        if self.buf is not None:
            self.buf.close()
            self.buf = None

    def unlink(self) -> None:
        """Remove the name from the system (idempotent); mappings stay valid until closed."""
        unlink_segment(self.name)

    def __enter__(self) -> "Segment":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
        if self.owner:
            self.unlink()


def _reserve(fd: int, size: int) -> None:
    """Allocate the pages now: tmpfs grows lazily, and a write past a full /dev/shm would kill the
    process with SIGBUS instead of raising. Where fallocate is unsupported, do without."""
    if not hasattr(os, "posix_fallocate"):
        return
    try:
        os.posix_fallocate(fd, 0, size)
    except OSError as e:
        if e.errno in (errno.EOPNOTSUPP, errno.ENOSYS, errno.EINVAL):
            return
        raise


def unlink_segment(name: str) -> bool:
    """Unlink a segment by name; False when it did not exist."""
    try:
        _posixshmem.shm_unlink("/" + check_segment_name(name))
        return True
    except FileNotFoundError:
        return False


def segment_exists(name: str) -> bool:
    """Whether a segment of that name exists now."""
    try:
        fd = _posixshmem.shm_open("/" + check_segment_name(name), os.O_RDONLY, mode=0o600)
    except FileNotFoundError:
        return False
    os.close(fd)
    return True


def list_segments(prefix: str) -> List[str]:
    """Names of existing segments starting with ``prefix`` (Linux: a listing of /dev/shm)."""
    if not prefix:
        raise ValueError("list_segments needs a non-empty prefix")
    if not SHM_DIR.is_dir():
        return []
    return sorted(p.name for p in SHM_DIR.iterdir() if p.name.startswith(prefix))


def sweep_segments(prefix: str) -> List[str]:
    """Unlink every segment whose name starts with ``prefix``; returns the names removed.

    For the orchestrator at exit: the run prefix is unique, so this removes only what this run's
    processes created and left behind (a crashed child cannot unlink its own segments).
    """
    removed = []
    for name in list_segments(prefix):
        if unlink_segment(name):
            removed.append(name)
    return removed
