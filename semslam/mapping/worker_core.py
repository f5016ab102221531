"""Schedules of the mapper workers, as pure cores (no processes, no sockets, no torch).

- ``WorkerSchedule``: what one worker does next: how many training iterations it may run now,
  which keyframes' iteration budgets are spent (the acks that give the tracker its backpressure
  in lossless mode), when a checkpoint, a preview and a mesh are due, and the final refinement.
- ``TrainingCap``: which workers may train at once (the most recently fed ones), and the order in
  which parked workers run their final refinement.
- ``StreamGate``: the realtime ``yield`` policy (train only while no frames arrive).
"""

from __future__ import annotations

from collections import OrderedDict, deque
from dataclasses import dataclass, field
from typing import Deque, Dict, Iterable, List, Optional, Set, Tuple


@dataclass
class StreamGate:
    """Realtime ``yield`` policy of a worker: train only once the frame stream has been still for
    ``idle_s`` seconds (the source's count of written frames did not change).

    On a small CPU, CPU training slows tracking through the shared caches whatever its scheduling
    priority; under this policy tracking keeps the machine while frames arrive and mapping catches
    up when the camera pauses or the sequence ends.
    """

    idle_s: float
    _count: Optional[int] = None
    _changed_at: float = float("-inf")

    def may_train(self, now: float, written: Optional[int]) -> bool:
        """``written``: frames the source wrote so far, observed at ``now`` (monotonic seconds);
        None when it cannot be seen (no shared ring): training is then never held back."""
        if written is None:
            return True
        if written != self._count:
            self._count = written
            self._changed_at = now
        return now - self._changed_at >= self.idle_s


@dataclass
class WorkerSchedule:
    """The training schedule of one mapper worker.

    Realtime: train continuously while there is at least one keyframe (the tracker never waits).
    Lossless: each *new* keyframe adds ``iterations_per_keyframe`` owed iterations; once they are run
    the keyframe is acknowledged (``ran`` returns its id); a keyframe the worker already holds (sent
    again after a restart) or one received while parked is acknowledged at once. ``finish(n)`` starts
    the final refinement of ``n`` iterations; ``finished`` is then true once they ran.
    """

    realtime: bool
    iterations_per_keyframe: int
    checkpoint_every_s: float
    preview_every_s: float
    mesh_every_s: float
    now: float = 0.0
    parked: bool = False
    num_keyframes: int = 0
    iterations: int = 0
    _owed: Deque[List[int]] = field(default_factory=deque)  # [kf_id, remaining]
    _final_left: Optional[int] = None
    _last: Dict[str, float] = field(default_factory=dict)
    _dirty: bool = False  # trained since the last checkpoint
    #: at most this fraction of the wall time goes to each periodic output (previews and live meshes
    #: are slow on a CPU): after an output that took c seconds the next one waits at least c / share
    output_share: float = 0.15
    _every: Dict[str, float] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self._last = {"checkpoint": self.now, "preview": self.now, "mesh": self.now}
        self._every = {"checkpoint": self.checkpoint_every_s, "preview": self.preview_every_s,
                       "mesh": self.mesh_every_s}

    # --- inputs ----------------------------------------------------------------------------------
    def on_keyframe(self, kf_id: int, is_new: bool, added: bool) -> List[int]:
        """A keyframe arrived: ``is_new``, never trained on (it owes a budget); ``added``, the mapper
        did not hold it (a restarted worker gets its trained keyframes again: added, not new).
        Returns ids to ack now."""
        if added:
            self.num_keyframes += 1
        if self.realtime or not is_new or self.parked or self.iterations_per_keyframe == 0:
            return [int(kf_id)]
        self._owed.append([int(kf_id), self.iterations_per_keyframe])
        return []

    def on_removed(self) -> None:
        self.num_keyframes = max(0, self.num_keyframes - 1)

    def park(self) -> List[int]:
        """Stop training (the cap is reached); owed budgets are waived and acked."""
        self.parked = True
        acks = [kf for kf, _ in self._owed]
        self._owed.clear()
        return acks

    def unpark(self) -> None:
        self.parked = False

    def finish(self, iterations: int) -> None:
        """Start the final refinement (runs even when parked: the cap's turn order decides when)."""
        self._final_left = max(0, int(iterations))
        self.parked = False

    # --- decisions -------------------------------------------------------------------------------
    @property
    def finishing(self) -> bool:
        return self._final_left is not None

    @property
    def finished(self) -> bool:
        return self._final_left == 0 and not self._owed

    def iterations_allowed(self, chunk: int) -> int:
        """How many iterations to run in the next step (0: nothing to train now)."""
        if self.num_keyframes == 0:
            return 0
        if self._owed:
            return min(chunk, self._owed[0][1])
        if self._final_left is not None:
            return min(chunk, self._final_left)
        if self.realtime and not self.parked:
            return chunk
        return 0

    def ran(self, n: int) -> List[int]:
        """``n`` iterations ran; returns the keyframe ids whose budget is now spent."""
        self.iterations += n
        if n > 0:
            self._dirty = True
        acks = []
        left = n
        while left > 0 and self._owed:
            take = min(left, self._owed[0][1])
            self._owed[0][1] -= take
            left -= take
            if self._owed[0][1] == 0:
                acks.append(self._owed.popleft()[0])
        if left > 0 and self._final_left is not None:
            self._final_left = max(0, self._final_left - left)
        return acks

    def due(self, now: float) -> Set[str]:
        """Which of ``checkpoint``, ``preview``, ``mesh`` are due at ``now``."""
        out = set()
        if self._dirty and now - self._last["checkpoint"] >= self._every["checkpoint"]:
            out.add("checkpoint")
        if self.iterations > 0 and now - self._last["preview"] >= self._every["preview"]:
            out.add("preview")
        if self.iterations > 0 and now - self._last["mesh"] >= self._every["mesh"]:
            out.add("mesh")
        return out

    def did(self, what: str, now: float, cost_s: float = 0.0) -> None:
        """Output ``what`` was made at ``now`` and took ``cost_s`` seconds (see ``output_share``)."""
        self._last[what] = now
        base = {"checkpoint": self.checkpoint_every_s, "preview": self.preview_every_s, "mesh": self.mesh_every_s}[what]
        self._every[what] = max(base, cost_s / self.output_share)
        if what == "checkpoint":
            self._dirty = False


@dataclass
class TrainingCap:
    """At most ``max_training`` workers train at once: the most recently fed ones.

    ``fed(roles)`` records that these workers just received keyframes and returns
    ``(to_park, to_unpark)``. ``retire(role)`` removes a worker (its map became non-active or it
    finished). For the final refinement, ``finish_order(roles)`` starts up to the cap and
    ``next_to_finish()`` hands out the rest one by one as others complete.
    """

    max_training: int
    _recent: "OrderedDict[str, None]" = field(default_factory=OrderedDict)
    _training: Set[str] = field(default_factory=set)
    _finish_queue: Deque[str] = field(default_factory=deque)

    def fed(self, roles: Iterable[str]) -> Tuple[List[str], List[str]]:
        for r in roles:
            self._recent.pop(r, None)
            self._recent[r] = None
        want = set(list(self._recent)[-self.max_training:])
        to_park = sorted(self._training - want)
        to_unpark = sorted(want - self._training)
        self._training = want
        return to_park, to_unpark

    @property
    def training(self) -> Set[str]:
        return set(self._training)

    def retire(self, role: str) -> None:
        self._recent.pop(role, None)
        self._training.discard(role)

    def finish_order(self, roles: Iterable[str]) -> List[str]:
        """Queue every worker for its final refinement; returns those to start now."""
        order = sorted(roles, key=lambda r: (r not in self._training, r))
        self._finish_queue = deque(order)
        return [self._finish_queue.popleft() for _ in range(min(self.max_training, len(self._finish_queue)))]

    def next_to_finish(self) -> Optional[str]:
        return self._finish_queue.popleft() if self._finish_queue else None
