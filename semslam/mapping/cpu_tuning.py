"""Process-level CPU settings for mapping entry points (tools, worker processes; never the library).

The hash encoding allocates tens of MB of temporaries per call. glibc serves blocks above its mmap
threshold with fresh mappings and returns them on free, so every call pays page faults: on this
machine a third of a rendering's time was system time. Raising the thresholds keeps that memory
in the heap for reuse.
"""

from __future__ import annotations

import ctypes
import ctypes.util

import torch

_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3


def keep_freed_memory(limit_bytes: int = 1 << 30) -> bool:
    """Ask glibc to keep blocks up to ``limit_bytes`` in the heap; False where that is not glibc."""
    name = ctypes.util.find_library("c")
    if not name:
        return False
    try:
        libc = ctypes.CDLL(name)
        ok = libc.mallopt(_M_MMAP_THRESHOLD, int(limit_bytes)) == 1
        ok = libc.mallopt(_M_TRIM_THRESHOLD, int(2 * limit_bytes)) == 1 and ok
        return ok
    except (OSError, AttributeError):
        return False


def configure_cpu(threads: int) -> None:
    """Set torch's CPU thread count and the allocator behaviour above, for one mapping process."""
    if threads < 1:
        raise ValueError(f"threads must be >= 1, got {threads}")
    torch.set_num_threads(threads)
    keep_freed_memory()
