"""Schedules of the mapper workers, as pure cores (no processes, no sockets, no torch).

- ``WorkerSchedule``: what one worker does next: how many training iterations it may run now,
  which keyframes' iteration budgets are spent (the acks that give the tracker its backpressure
  in lossless mode), when a checkpoint, a preview and a mesh are due, and the final refinement.
- ``TurnTable``: which workers may train at once: those owed the most work (iterations of
  keyframe budgets and final refinements not yet run), so none starves and none is waived.
- ``StreamGate``: the realtime ``yield`` policy (train only while no frames arrive).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from typing import Deque, Dict, List, Optional, Set, Tuple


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

    Each *new* keyframe comes with the iterations this worker owes it (its share of the keyframe's
    budget, chosen by the keyframe manager); once they have run the keyframe is acknowledged
    (``ran`` returns its id): in lossless mode that is the tracker's backpressure. A keyframe the
    worker already holds (sent again after a restart), or one that owes nothing, is acknowledged at
    once. A keyframe that a pose update moved in the network's frame is owed a budget again
    (``owe_again``), queued the same way. With nothing owed the worker trains on while
    ``idle_training`` (always in realtime mode) and it is not parked. Parking (not its turn) holds
    training but waives nothing. ``finish(n)`` starts the final refinement of ``n`` iterations;
    ``finished`` is then true once they and every owed budget ran.
    """

    realtime: bool
    checkpoint_every_s: float
    preview_every_s: float
    mesh_every_s: float
    idle_training: bool = True
    now: float = 0.0
    parked: bool = False
    num_keyframes: int = 0
    iterations: int = 0
    _owed: Deque[List[int]] = field(default_factory=deque)  # [kf_id, remaining, owed again (0/1)]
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
    def on_keyframe(self, kf_id: int, is_new: bool, added: bool, iterations: int) -> List[int]:
        """A keyframe arrived: ``is_new``, never trained on; ``added``, the mapper did not hold it (a
        restarted worker gets its trained keyframes again: added, not new); ``iterations``: what this
        worker owes it. Returns ids to ack now."""
        if added:
            self.num_keyframes += 1
        return self._owe(kf_id, iterations if is_new else 0, again=False)

    def owe_again(self, kf_id: int, iterations: int, held: bool = True) -> List[int]:
        """A pose update moved keyframe ``kf_id`` in this network's frame: ``iterations`` more are
        owed on it, queued like a new keyframe's budget. Returns ids to ack now (nothing owed, or
        ``held`` false: the worker no longer holds it)."""
        return self._owe(kf_id, iterations if held else 0, again=True)

    def _owe(self, kf_id: int, iterations: int, again: bool) -> List[int]:
        """Queue ``iterations`` on ``kf_id``; nothing owed: the id to ack now."""
        if iterations <= 0:
            return [int(kf_id)]
        self._owed.append([int(kf_id), int(iterations), int(again)])
        return []

    def on_removed(self) -> None:
        self.num_keyframes = max(0, self.num_keyframes - 1)

    def park(self) -> None:
        """Not this worker's turn: hold training (owed budgets stay owed)."""
        self.parked = True

    def unpark(self) -> None:
        self.parked = False

    def finish(self, iterations: int) -> None:
        """Start the final refinement of ``iterations`` (after what is still owed)."""
        self._final_left = max(0, int(iterations))

    # --- decisions -------------------------------------------------------------------------------
    @property
    def owed(self) -> int:
        """Iterations still owed: keyframe budgets plus what is left of the final refinement."""
        return sum(r for _, r, _ in self._owed) + (self._final_left or 0)

    @property
    def relearning(self) -> Set[int]:
        """While the budget running now is one owed again (``owe_again``): the ids of every keyframe
        still owed one, which the mapper's picks then favour over the newest (``Mapper.focus_ids``;
        spread over them all, the loop's stretch gets the iterations it bought, not the last few
        keyframes). Empty otherwise."""
        if not self._owed or not self._owed[0][2]:
            return set()
        return {k for k, _, again in self._owed if again}

    @property
    def finishing(self) -> bool:
        return self._final_left is not None

    @property
    def finished(self) -> bool:
        return self._final_left == 0 and not self._owed

    def iterations_allowed(self, chunk: int) -> int:
        """How many iterations to run in the next step (0: nothing to train now)."""
        if self.num_keyframes == 0 or self.parked:
            return 0
        if self._owed:
            return min(chunk, self._owed[0][1])
        if self._final_left is not None:
            return min(chunk, self._final_left)
        return chunk if (self.realtime or self.idle_training) else 0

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
class TurnTable:
    """At most ``max_training`` workers train at once: those owed the most work.

    The manager records what it asks of each worker (``owe``: a keyframe's share of its budget, a
    final refinement) and what was done (``paid``); ``turns()`` returns ``(to_park, to_unpark)``
    so that the workers with the largest debt train (ties: the most recently fed). Free slots go
    to the most recently fed workers with no debt (they train on, see ``WorkerSchedule``). A
    worker's debt only ever shrinks by its own work, so every owed iteration gets its turn.
    """

    max_training: int
    _owed: Dict[str, int] = field(default_factory=dict)
    _fed_at: Dict[str, int] = field(default_factory=dict)
    _clock: int = 0
    _training: Set[str] = field(default_factory=set)

    def add(self, role: str) -> None:
        """A worker exists (started, or restarted and parked until its turn)."""
        self._owed.setdefault(role, 0)
        self._fed_at.setdefault(role, -1)

    def owe(self, role: str, iterations: int) -> None:
        self.add(role)
        self._owed[role] += max(0, int(iterations))
        self._clock += 1
        self._fed_at[role] = self._clock

    def paid(self, role: str, iterations: int) -> None:
        if role in self._owed:
            self._owed[role] = max(0, self._owed[role] - max(0, int(iterations)))

    def settle(self, role: str) -> None:
        """``role`` has nothing left to do (it reported its final refinement done)."""
        if role in self._owed:
            self._owed[role] = 0

    def owed(self, role: str) -> int:
        return self._owed.get(role, 0)

    def retire(self, role: str) -> None:
        self._owed.pop(role, None)
        self._fed_at.pop(role, None)
        self._training.discard(role)

    @property
    def training(self) -> Set[str]:
        return set(self._training)

    def turns(self) -> Tuple[List[str], List[str]]:
        """``(to_park, to_unpark)``: the change from the current training set to the wanted one."""
        order = sorted(self._owed, key=lambda r: (-self._owed[r], -self._fed_at[r], r))
        want = set(order[: self.max_training])
        to_park, to_unpark = sorted(self._training - want), sorted(want - self._training)
        self._training = want
        return to_park, to_unpark
