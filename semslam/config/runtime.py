"""Runtime section of the config (``runtime:``): pacing, mapping schedule, supervision, evaluation."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, Optional


@dataclass
class RuntimeConfig:
    """Orchestrator and process settings.

    Pace: ``realtime`` plays the source at the dataset's frame rate and the tracker never waits for
    mapping. Without it the source runs as fast as tracking goes (lossless backpressure): each
    keyframe buys ``iterations_per_keyframe`` iterations, split over the networks it feeds in
    proportion to its pixels in each, and the tracker hands over the next keyframe once they ran.
    A keyframe that a pose update (a loop closure) moved in a network's frame
    (``keyframes.relearn_min_move_m``) buys ``iterations_per_moved_keyframe`` again, split the
    same way (0: nothing): its network learns what it sees at the corrected pose.
    At the end ``final_iterations`` more are split over the networks: ``1 - final_balance`` of them
    in proportion to their keyframes, the rest to those furthest behind in iterations per keyframe
    (``semslam.keyframes.grid.final_split``). With ``idle_training`` a worker owed nothing trains on
    while others work (a lossless run waits for them anyway; in realtime workers always train on).

    Workers: at most ``max_training_workers`` train at once, those owed the most iterations; the
    others are parked (checkpointed, holding their owed work until their turn). Workers run at ``worker_nice``
    (added to their OS niceness) and, with ``worker_sched_idle`` (Linux), under the SCHED_IDLE
    policy, so the tracker keeps its pace on a small CPU: a niced thread still holds a core until
    the scheduler's next tick when a tracker thread wakes up, an idle-policy thread gives it up at
    once and only runs on what no other process wants. ``worker_cpu_capability`` caps the vector
    instructions of the workers' torch CPU kernels (``ATEN_CPU_CAPABILITY``: ``avx2``, ``avx512``,
    ``default``; ``native`` = what the CPU has) in ``realtime`` runs, where the tracker must keep its
    pace (a lossless run waits for training, which then keeps every instruction): AVX-512 code in a
    worker slows the tracker beside it more than AVX2 code (the README's Tracking section has the
    measurements).

    ``realtime_mapping``: ``concurrent`` trains while frames arrive; ``yield`` trains only once no
    frame arrived for ``yield_idle_s`` (a pause, the end of the sequence): tracking then keeps a
    small CPU to itself, and the map lags behind.

    Source: ``preload`` reads and decodes every frame before the first is played, as a camera
    would hand over decoded frames (decoding costs the source a share of a core at 30 fps); it
    refuses a sequence that needs more than half of the available memory.

    The idle policy (``worker_nice``, ``worker_sched_idle``) applies in ``realtime`` runs only: in a
    lossless run the tracker waits for the workers, so starving them would only stall the run
    behind any other load on the machine.

    Supervision: a process silent for ``transport.heartbeat_timeout_s`` (a mapper worker:
    ``worker_heartbeat_timeout_s``; before its first heartbeat: ``startup_grace_s``) has its state
    and CPU time watched for ``hang_probe_s``: runnable or spending CPU, it is slow (starved by
    other load, or busy) and gets another timeout; sleeping or stopped with no CPU spent, it is
    hung and is killed. A dead mapper worker is restarted from its checkpoint at most
    ``max_restarts`` times; a stop request ends everything within ``stop_timeout_s`` (children
    still alive then are killed; children of a killed orchestrator exit within half of it).
    """

    realtime: bool = False
    # the Quick-start run's budget (the README's Budgets paragraph says what it buys)
    iterations_per_keyframe: int = 50
    #: 2x a new keyframe's: a network that learnt a stretch at poses a loop closure then moved holds
    #: it worse than one that saw it at the final poses, and more training after the loop narrows
    #: that (synthetic/room0, a trial's first network continued at its final poses, 10 held-out views
    #: at 160x120: +1500 iterations took its seed-3 run from 30.65 to 31.65 dB and seed 0's from
    #: 32.36 to 32.80; +3000 to 32.15 and 33.18)
    iterations_per_moved_keyframe: int = 100
    final_iterations: int = 3000
    final_balance: float = 0.5
    idle_training: bool = True
    max_training_workers: int = 2
    worker_nice: int = 10
    worker_sched_idle: bool = True
    worker_cpu_capability: Literal["native", "default", "avx2", "avx512"] = "avx2"
    realtime_mapping: Literal["concurrent", "yield"] = "concurrent"
    yield_idle_s: float = 0.3
    preload: bool = False
    # mapper worker schedule (seconds of wall time)
    checkpoint_every_s: float = 30.0
    preview_every_s: float = 10.0
    mesh_every_s: float = 30.0
    preview_scale: float = 0.125
    live_mesh_voxel: float = 0.10
    mesh_voxel: float = 0.04
    # supervision: mapper workers run niced and may be starved on a busy CPU, so they get their own,
    # longer heartbeat timeout (the other processes use transport.heartbeat_timeout_s)
    worker_heartbeat_timeout_s: float = 120.0
    startup_grace_s: float = 120.0
    hang_probe_s: float = 5.0
    max_restarts: int = 3
    stop_timeout_s: float = 10.0
    # viewer feed: every n-th frame's images go to the viewer, downscaled by this factor
    viewer_frame_every: int = 5
    viewer_image_scale: float = 0.5
    # held-out evaluation after the run: every n-th non-keyframe frame, at most max frames, rendered
    # at this scale of the camera resolution (1.0 = full size)
    heldout_every: int = 5
    heldout_max_frames: int = 10
    heldout_scale: float = 0.25

    def worker_kernels(self) -> Optional[str]:
        """``ATEN_CPU_CAPABILITY`` for the mapper workers: the cap in realtime runs, else None (torch's own choice)."""
        if self.realtime and self.worker_cpu_capability != "native":
            return self.worker_cpu_capability
        return None

    def __post_init__(self) -> None:
        for name in ("iterations_per_keyframe", "iterations_per_moved_keyframe", "final_iterations", "max_restarts"):
            if getattr(self, name) < 0:
                raise ValueError(f"runtime.{name} must be >= 0, got {getattr(self, name)}")
        for name in ("max_training_workers", "viewer_frame_every", "heldout_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"runtime.{name} must be >= 1, got {getattr(self, name)}")
        if not 0.0 <= self.final_balance <= 1.0:
            raise ValueError(f"runtime.final_balance must be in [0, 1], got {self.final_balance}")
        if self.heldout_max_frames < 0:
            raise ValueError(f"runtime.heldout_max_frames must be >= 0, got {self.heldout_max_frames}")
        for name in (
            "yield_idle_s",
            "checkpoint_every_s",
            "preview_every_s",
            "mesh_every_s",
            "stop_timeout_s",
            "worker_heartbeat_timeout_s",
            "startup_grace_s",
            "hang_probe_s",
            "live_mesh_voxel",
            "mesh_voxel",
        ):
            if getattr(self, name) <= 0:
                raise ValueError(f"runtime.{name} must be > 0, got {getattr(self, name)}")
        for name in ("preview_scale", "viewer_image_scale", "heldout_scale"):
            if not 0.0 < getattr(self, name) <= 1.0:
                raise ValueError(f"runtime.{name} must be in (0, 1], got {getattr(self, name)}")
        if not 0 <= self.worker_nice <= 19:
            raise ValueError(f"runtime.worker_nice must be in [0, 19], got {self.worker_nice}")
