"""The orchestrator's process table and restart policy: a pure core (no processes, no sockets).

The orchestrator tells it what happened (a process started, sent a heartbeat, reported done,
exited) and asks what to do; it answers with decisions. Roles are ``source``, ``tracker``,
``keyframes``, ``viewer`` and ``mapper/<map>/<subspace>``.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field
from typing import Dict, List, Optional

#: roles whose death ends the run (everything stops in order, exit non-zero)
CRITICAL_ROLES = ("source", "tracker", "keyframes")

#: order in which processes are asked to stop. Mapper workers go first so they checkpoint while the
#: keyframe store (held by the tracker) still exists; the viewer goes last so it logs the final meshes.
STOP_ORDER = ("mapper", "keyframes", "tracker", "source", "viewer")


def mapper_role(map_id: int, subspace: str) -> str:
    """``mapper/<map>/<subspace>``: the role name (and run-folder path) of a mapper worker."""
    return f"mapper/{int(map_id)}/{subspace}"


def parse_mapper_role(role: str) -> Optional[tuple]:
    """``(map_id, subspace)`` of a mapper role, or None for another role."""
    parts = role.split("/")
    if len(parts) != 3 or parts[0] != "mapper":
        return None
    return int(parts[1]), parts[2]


def role_kind(role: str) -> str:
    """``mapper`` for any mapper worker, else the role itself."""
    return "mapper" if role.startswith("mapper/") else role


class Action(enum.Enum):
    """What the orchestrator does after a process exited or fell silent."""

    NOTHING = "nothing"  # finished normally, or a process whose loss is tolerated (viewer)
    RESTART = "restart"  # a mapper worker: start it again from its checkpoint
    FATAL = "fatal"  # stop everything in order and exit non-zero


@dataclass
class Decision:
    action: Action
    message: str


@dataclass
class ProcessRecord:
    role: str
    pid: int
    started_at: float
    last_seen: float
    restarts: int = 0
    heard: bool = False  # sent at least one heartbeat (its setup is over)
    killed: bool = False  # killed by the orchestrator for its silence
    done: bool = False
    alive: bool = True
    exitcode: Optional[int] = None


@dataclass
class Supervisor:
    """Process table: who runs with which pid, who is done, who must be restarted."""

    heartbeat_timeout_s: float
    max_restarts: int
    #: mapper workers run at a lower priority: they may stay silent longer
    worker_heartbeat_timeout_s: Optional[float] = None
    #: a process's first heartbeat comes after its setup (imports, model building): allow this long
    startup_grace_s: float = 120.0
    records: Dict[str, ProcessRecord] = field(default_factory=dict)
    restart_count: int = 0

    def started(self, role: str, pid: int, now: float) -> ProcessRecord:
        """Record a (re)start; a restart keeps the role's restart counter."""
        old = self.records.get(role)
        rec = ProcessRecord(role=role, pid=int(pid), started_at=now, last_seen=now,
                            restarts=old.restarts if old else 0)
        self.records[role] = rec
        return rec

    def heartbeat(self, role: str, now: float) -> None:
        rec = self.records.get(role)
        if rec is not None and rec.alive:
            rec.last_seen = max(rec.last_seen, now)
            rec.heard = True

    def mark_done(self, role: str) -> None:
        """The process finished its work (it may still be alive, waiting for its stop message)."""
        rec = self.records.get(role)
        if rec is not None:
            rec.done = True

    def silent(self, now: float) -> List[str]:
        """Live roles without a heartbeat for longer than the timeout (hung: treated as dead)."""
        return [r.role for r in self.records.values()
                if r.alive and not r.done and not r.killed and now - r.last_seen > self._timeout(r)]

    def _timeout(self, rec: ProcessRecord) -> float:
        if not rec.heard:
            return self.startup_grace_s
        if role_kind(rec.role) == "mapper" and self.worker_heartbeat_timeout_s is not None:
            return self.worker_heartbeat_timeout_s
        return self.heartbeat_timeout_s

    def mark_killed(self, role: str) -> None:
        """The orchestrator killed a silent process (reported once; its exit follows)."""
        rec = self.records.get(role)
        if rec is not None:
            rec.killed = True

    def exited(self, role: str, exitcode: Optional[int], stopping: bool) -> Decision:
        """A process is gone. ``stopping``: the orchestrator asked everything to stop."""
        rec = self.records[role]
        rec.alive = False
        rec.exitcode = exitcode
        if stopping or (rec.done and exitcode == 0):
            return Decision(Action.NOTHING, f"{role} exited ({exitcode})")
        kind = role_kind(role)
        how = f"exit status {exitcode}" if exitcode is not None and exitcode >= 0 else f"signal {-(exitcode or 0)}"
        if exitcode == 0 and kind == "mapper":
            # a worker that stopped by itself (its map became non-active) is not restarted
            return Decision(Action.NOTHING, f"{role} exited")
        if kind in CRITICAL_ROLES:
            return Decision(Action.FATAL, f"the {role} process died ({how})")
        if kind == "viewer":
            return Decision(Action.NOTHING, f"the viewer died ({how}); SLAM goes on without it")
        if rec.restarts >= self.max_restarts:
            return Decision(Action.FATAL, f"{role} died ({how}) after {rec.restarts} restarts")
        rec.restarts += 1
        self.restart_count += 1
        return Decision(Action.RESTART, f"restart {role} ({how}; restart {rec.restarts} of {self.max_restarts})")

    def pids(self) -> Dict[str, int]:
        """Flat role -> pid of the processes alive now (what processes.json holds)."""
        return {r.role: r.pid for r in self.records.values() if r.alive}

    def alive_roles(self) -> List[str]:
        return [r.role for r in self.records.values() if r.alive]

    def stop_groups(self) -> List[List[str]]:
        """Live roles grouped in stop order."""
        alive = self.alive_roles()
        return [g for g in ([r for r in alive if role_kind(r) == k] for k in STOP_ORDER) if g]
