"""A failed write (full disk, read-only mount, no permission) as one line naming the path.

Such failures come as an ``OSError`` from ``open``, ``write``, ``fsync`` or ``os.replace``, and
from ``torch.save`` as a ``RuntimeError`` whose text names no cause (``unexpected pos 576 vs
534`` on a full disk). ``writing`` turns either into a ``WriteError`` that says which file could
not be written and why, and removes the temporary file the write went through, so a failed run
leaves its last good files and no ``.tmp`` behind.
"""

from __future__ import annotations

import errno
import os
import re
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator, Optional, Tuple, Type, Union

from semslam.errors import SemslamError

PathLike = Union[str, Path]


class WriteError(SemslamError):
    """A file could not be written; ``path`` names it."""

    def __init__(self, path: PathLike, reason: str) -> None:
        self.path = Path(path)
        self.reason = reason
        super().__init__(f"cannot write {self.path}: {reason}")


def failure_reason(exc: BaseException, path: PathLike) -> str:
    """Why writing ``path`` failed, in a few words: the OS's error text, else (torch) the
    ``strerror`` its message quotes, else "no space left" when the file system is full."""
    if isinstance(exc, OSError) and exc.strerror:
        return exc.strerror
    text = str(exc)
    m = re.search(r"strerror: ([^\n]+)", text)
    if m:
        return m.group(1).strip()
    if _full(Path(path)):
        return os.strerror(errno.ENOSPC)
    return text.strip().splitlines()[0] if text.strip() else type(exc).__name__


def _full(path: Path) -> bool:
    folder = path if path.is_dir() else path.parent
    try:
        st = os.statvfs(folder)
    except OSError:
        return False
    # what torch could not fit: less than a block or two left counts as full
    return st.f_bavail * st.f_frsize < 2 * max(st.f_bsize, 4096)


@contextmanager
def writing(path: PathLike, tmp: Optional[PathLike] = None,
            also: Tuple[Type[BaseException], ...] = ()) -> Iterator[None]:
    """Run the body that writes ``path`` (through ``tmp``, then renamed over it): an ``OSError``
    (or one of ``also``, e.g. torch's ``RuntimeError``) becomes a ``WriteError`` naming ``path``,
    and ``tmp`` is removed."""
    try:
        yield
    except (OSError,) + tuple(also) as e:
        if tmp is not None:
            try:
                os.unlink(tmp)
            except OSError:
                pass
        raise WriteError(path, failure_reason(e, path)) from None
