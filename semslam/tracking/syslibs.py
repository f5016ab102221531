"""The system libraries the ORB-SLAM3 binding links, read from ``ldd`` (never from a list kept by hand).

The ``orbslam3-python`` wheel bundles most of what it needs (``orbslam3_python.libs/``) but links
the system's GL, EGL, X11, SM and ICE libraries. A machine without one of them fails only when the
tracker starts (``libSM.so.6: cannot open shared object file``), so ``tools/install.sh`` asks this
module which are missing and installs their Debian packages, and a test fails when one is missing.

``python -m semslam.tracking.syslibs`` prints the Debian packages of the missing libraries, one per
line (nothing when none is missing); ``--sonames`` prints the library names instead.
"""

from __future__ import annotations

import argparse
import re
import shutil
import subprocess
import sys
from importlib.util import find_spec
from pathlib import Path
from typing import Dict, List, Optional

#: ``libfoo.so.1 => /lib/x86_64-linux-gnu/libfoo.so.1 (0x...)`` or ``libfoo.so.1 => not found``
_LDD_LINE = re.compile(r"^\s*(\S+)\s+=>\s+(not found|\S+)")


def parse_ldd(text: str) -> Dict[str, Optional[str]]:
    """``{soname: resolved path, or None when not found}`` of one ``ldd`` output."""
    out: Dict[str, Optional[str]] = {}
    for line in text.splitlines():
        m = _LDD_LINE.match(line)
        if m:
            out[m.group(1)] = None if m.group(2) == "not found" else m.group(2)
    return out


def binding_objects() -> List[Path]:
    """The binding's extension modules (``orbslam3/*.so``); empty when it is not installed."""
    spec = find_spec("orbslam3")
    if spec is None or not spec.submodule_search_locations:
        return []
    return sorted(p for loc in spec.submodule_search_locations for p in Path(loc).glob("*.so*"))


def missing_libraries(objects: Optional[List[Path]] = None) -> List[str]:
    """Sonames that ``ldd`` cannot resolve for any of ``objects`` (default: the binding's
    extension modules, whose bundled libraries ``ldd`` finds through their run path)."""
    if shutil.which("ldd") is None:
        raise RuntimeError("ldd is not on PATH: cannot check the ORB-SLAM3 binding's libraries")
    missing = set()
    for obj in objects if objects is not None else binding_objects():
        res = subprocess.run(["ldd", str(obj)], capture_output=True, text=True, check=False)
        missing.update(name for name, path in parse_ldd(res.stdout).items() if path is None)
    return sorted(missing)


def debian_package(soname: str) -> str:
    """The Debian package name that ships ``soname`` by Debian's library naming rule (the name
    before ``.so`` lower-cased, then the major version; a ``-`` between them when the name ends in
    a digit): ``libSM.so.6`` -> ``libsm6``, ``libX11.so.6`` -> ``libx11-6``. A virtual name (such
    as ``libglu1``) is resolved to its provider by ``tools/install.sh`` through apt."""
    m = re.match(r"^(lib[^.]+)\.so\.(\d+)", soname)
    if m is None:
        raise ValueError(f"not a versioned library name: {soname!r}")
    name, major = m.group(1).lower().replace("_", "-"), m.group(2)
    return f"{name}-{major}" if name[-1].isdigit() else f"{name}{major}"


def main(argv: Optional[List[str]] = None) -> int:
    p = argparse.ArgumentParser(prog="python -m semslam.tracking.syslibs", description=__doc__.splitlines()[0])
    p.add_argument("--sonames", action="store_true", help="print the missing library names, not their packages")
    args = p.parse_args(argv)
    if not binding_objects():
        print("semslam.tracking.syslibs: error: the orbslam3 binding is not installed", file=sys.stderr)
        return 2
    for soname in missing_libraries():
        print(soname if args.sonames else debian_package(soname))
    return 0


if __name__ == "__main__":
    sys.exit(main())
