"""The saved recording's file: rerun's CLI binary and the compaction of a finished ``.rrd``.

Free of rerun-sdk imports (it runs the ``rerun`` executable bundled with it), so the orchestrator
can compact the run's ``recording.rrd`` after every process stopped.
"""

from __future__ import annotations

import importlib.util
import os
import re
import subprocess
import warnings
from pathlib import Path
from typing import Union

from semslam.errors import SemslamError


class ViewerError(SemslamError):
    """The viewer cannot start (bad path, missing executable, port in use)."""


def compact_recording(path: Union[str, Path], timeout_s: float = 300.0) -> bool:
    """Rewrite the .rrd at ``path`` with its chunks compacted (``rerun rrd optimize``), in place
    through a temporary file. False (and a warning; the recording is left as it was) on failure."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    try:
        subprocess.run([str(rerun_cli_binary()), "rrd", "optimize", str(path), "-o", str(tmp)],
                       stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                       check=True, timeout=timeout_s)
        os.replace(tmp, path)
        return True
    except (OSError, subprocess.SubprocessError, ViewerError) as e:
        warnings.warn(f"viewer: could not compact {path}: {_last_line(getattr(e, 'stderr', None)) or e}",
                      RuntimeWarning, stacklevel=2)
        return False
    finally:  # also when interrupted: no temporary file is left
        tmp.unlink(missing_ok=True)


def _last_line(stderr) -> str:
    """The last non-empty line of a subprocess's ``stderr`` bytes, without terminal colour codes
    (rerun prints several coloured lines; the reason is the last)."""
    text = re.sub(r"\x1b\[[0-9;]*m", "", (stderr or b"").decode(errors="replace"))
    lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
    return lines[-1] if lines else ""


def rerun_cli_binary() -> Path:
    """The ``rerun`` executable bundled with rerun-sdk (``RERUN_CLI_PATH`` overrides it)."""
    override = os.environ.get("RERUN_CLI_PATH")
    if override:
        return Path(override)
    spec = importlib.util.find_spec("rerun_cli")
    if spec is None or not spec.submodule_search_locations:
        raise ViewerError("viewer: the rerun_cli package (part of rerun-sdk) is not installed")
    exe = Path(list(spec.submodule_search_locations)[0]) / "rerun"
    if not exe.is_file():
        raise ViewerError(f"viewer: rerun executable not found at {exe}")
    return exe
