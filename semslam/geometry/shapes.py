"""Cheap shape checks for the arrays that cross a public function (torch tensors and numpy arrays alike).

A shape is a tuple of sizes as the docstrings write them: an ``int`` is an exact size, a ``str`` a
named size (``"N"``) that must be the same in every array checked with the same ``dims`` dict, a
name with a lower bound (``"S>=2"``) also needs at least that size, and a final ``...`` allows any
number of further axes::

    dims = check_shape("render_rays", "origins", origins, ("N", 3))
    check_shape("render_rays", "dirs", dirs, ("N", 3), dims)
    # ValueError: render_rays: dirs must have shape (N, 3) with N = 1024, got (1000, 3)

Only ``.shape`` is read (no copy, no device sync), so the checks can sit at the entry of
functions that run in a training loop.
"""

from __future__ import annotations

from functools import lru_cache
from typing import Any, Dict, Optional, Sequence, Tuple, Type

__all__ = ["check_shape", "format_shape"]


@lru_cache(maxsize=None)
def _named(dim: str) -> Tuple[str, int]:
    """``"S>=2"`` -> ``("S", 2)``; ``"N"`` -> ``("N", 0)``."""
    name, sep, lo = dim.partition(">=")
    return (name.strip(), int(lo)) if sep else (dim, 0)


def format_shape(shape: Sequence[Any]) -> str:
    """``("N", 3)`` -> ``"(N, 3)"``, ``("N",)`` -> ``"(N,)"``, ``("N", ...)`` -> ``"(N, ...)"``."""
    parts = ["..." if d is Ellipsis else str(d) for d in shape]
    return f"({parts[0]},)" if len(parts) == 1 else f"({', '.join(parts)})"


def check_shape(
    func: str,
    name: str,
    x: Any,
    shape: Sequence[Any],
    dims: Optional[Dict[str, int]] = None,
    error: Type[Exception] = ValueError,
) -> Dict[str, int]:
    """Raise ``error("{func}: {name} must have shape ..., got ...")`` unless ``x.shape`` matches ``shape``.

    ``dims`` maps names to sizes already seen (or known in advance, e.g. ``{"H": 480, "W": 640}``);
    the names ``x`` binds are added to it. Returns ``dims`` (a new dict when None was given), to
    pass on to the next array that shares those names.
    """
    if dims is None:
        dims = {}
    got = getattr(x, "shape", None)
    if got is None:
        raise error(f"{func}: {name} must be an array of shape {format_shape(shape)}, got {type(x).__name__}")
    n = len(shape)
    rest = n > 0 and shape[-1] is Ellipsis
    if rest:
        n -= 1
    if (len(got) < n) if rest else (len(got) != n):
        raise error(_message(func, name, got, shape, dims))
    bound = []  # names this array binds (not yet known when the check began)
    for i in range(n):
        want, size = shape[i], got[i]
        if type(want) is int:
            if size == want:
                continue
        else:
            key, lo = _named(want)
            known = dims.get(key)
            if known is None and size >= lo:
                dims[key] = size
                bound.append(key)
                continue
            if known == size:
                continue
        for key in bound:
            del dims[key]
        raise error(_message(func, name, got, shape, dims))
    return dims


def _message(func: str, name: str, got, shape: Sequence[Any], dims: Dict[str, int]) -> str:
    known = []
    for d in shape:
        if isinstance(d, str):
            key = _named(d)[0]
            if key in dims and key not in known:
                known.append(key)
    given = f" with {', '.join(f'{k} = {dims[k]}' for k in known)}" if known else ""
    return f"{func}: {name} must have shape {format_shape(shape)}{given}, got {tuple(got)}"
