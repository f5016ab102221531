"""What Linux says about a process: whether it is alive, its scheduling state and its CPU time.

Read from ``/proc/<pid>/stat`` (and its threads' ``/proc/<pid>/task/<tid>/stat``). The parser is
a pure function; ``sample`` and ``pid_alive`` are the only readers. Elsewhere (no ``/proc``)
``sample`` returns None and ``pid_alive`` falls back to ``kill(pid, 0)``.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Tuple

PROC = Path("/proc")
#: clock ticks per second of the CPU times in /proc/<pid>/stat
CLOCK_TICKS = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100


@dataclass(frozen=True)
class ProcSample:
    """One look at a process.

    ``state``: the process's state letter (``R`` running or runnable, ``S`` sleeping, ``D`` waiting
    on I/O, ``T``/``t`` stopped, ``Z`` zombie...); ``runnable``: some thread of it is ``R`` (it
    wants the CPU, whether or not the scheduler gives it any); ``cpu_s``: user + system CPU time
    of all its threads so far, in seconds.
    """

    state: str
    runnable: bool
    cpu_s: float


def parse_stat(text: str) -> Tuple[str, float]:
    """``(state, cpu seconds)`` of one ``/proc/.../stat`` line. The command name (field 2) may hold
    spaces and parentheses, so the fields are counted from its last ``)``."""
    rest = text[text.rindex(")") + 2:].split()
    # after the name: state ppid pgrp session tty tpgid flags minflt cminflt majflt cmajflt utime stime
    state, utime, stime = rest[0], int(rest[11]), int(rest[12])
    return state, (utime + stime) / CLOCK_TICKS


def sample(pid: int) -> Optional[ProcSample]:
    """The state and CPU time of process ``pid``; None when it is gone (or there is no /proc)."""
    try:
        state, cpu = parse_stat((PROC / str(pid) / "stat").read_text())
    except (OSError, ValueError, IndexError):
        return None
    runnable = state == "R"
    if not runnable:
        # the process's letter is its main thread's: a busy worker thread makes it runnable too
        try:
            for task in (PROC / str(pid) / "task").iterdir():
                try:
                    if parse_stat((task / "stat").read_text())[0] == "R":
                        runnable = True
                        break
                except (OSError, ValueError, IndexError):
                    continue  # a thread that ended while we looked
        except OSError:
            pass
    return ProcSample(state=state, runnable=runnable, cpu_s=cpu)


def pid_alive(pid: int) -> bool:
    """Whether process ``pid`` exists and is not a zombie (a dead process not yet reaped)."""
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        pass  # someone else's process: it exists
    s = sample(pid)
    return s is None or s.state not in ("Z", "X")
