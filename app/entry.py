"""What the orchestrator hands a child process, and the child's entry point (spawn start method).

A ``ProcessSpec`` is plain data (the resolved config as a dict, the endpoints as a dict, the run
folder, the role and, for a mapper worker, its map and subspace); the child rebuilds its typed
config through the one validation point and runs its node.
"""

from __future__ import annotations

import os
import sys
import threading
from dataclasses import dataclass, field
from typing import Any, Dict, Optional

from semslam.ipc.endpoints import Endpoints
from semslam.ipc.node import EXIT_ORPHANED, PARENT_POLL_S


@dataclass
class ProcessSpec:
    role: str
    config: Dict[str, Any]
    endpoints: Dict[str, Any]
    run_dir: str
    tracker_acks: str  # address of the tracker's keyframe-ack feed (manager PUSH -> tracker PULL)
    map_id: Optional[int] = None
    subspace: Optional[str] = None
    extra: Dict[str, Any] = field(default_factory=dict)
    #: added to the child's niceness before anything else runs (mapper workers: runtime.worker_nice)
    nice: int = 0
    #: run the child under the SCHED_IDLE policy (mapper workers: runtime.worker_sched_idle)
    sched_idle: bool = False
    #: ATEN_CPU_CAPABILITY of the child's torch kernels (mapper workers: runtime.worker_cpu_capability)
    cpu_capability: Optional[str] = None


def load_spec_config(spec: ProcessSpec):
    """The typed ``Config`` of a spec (validated again: children trust nothing)."""
    from semslam.config.schema import Config
    from semslam.config.typed import from_dict

    return from_dict(Config, spec.config)


def _node_for(spec: ProcessSpec):
    kind = spec.role.split("/")[0]
    if kind == "source":
        from semslam_app.source_node import SourceNode as cls
    elif kind == "tracker":
        from semslam_app.tracker_node import TrackerNode as cls
    elif kind == "keyframes":
        from semslam_app.keyframes_node import KeyframesNode as cls
    elif kind == "mapper":
        from semslam_app.mapper_node import MapperNode as cls
    elif kind == "viewer":
        from semslam_app.viewer_node import ViewerNode as cls
    else:
        raise ValueError(f"unknown role {spec.role!r}")
    return cls(spec)


def _exit_if_orphaned_before(started: threading.Event, parent_pid: int, endpoints: Endpoints) -> None:
    """Until the node runs (``started``), end the process as soon as its parent is gone: the
    imports take seconds (torch), the node's own watch starts only after them, and nothing of
    the run exists in this process yet (the last one out still removes the run's ipc folder)."""
    while not started.wait(PARENT_POLL_S):
        if os.getppid() != parent_pid:
            endpoints.leave_run(None, sweep=True)
            os._exit(EXIT_ORPHANED)


def child_main(spec: ProcessSpec) -> None:
    """Body of every child process: ignore SIGINT, stop on SIGTERM or the stop message."""
    import multiprocessing
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # before any import that could take long
    parent = multiprocessing.parent_process()
    node_runs = threading.Event()
    if parent is not None:
        threading.Thread(target=_exit_if_orphaned_before, daemon=True, name="orphan-watch-imports",
                         args=(node_runs, parent.pid, Endpoints.from_dict(spec.endpoints))).start()
    if spec.cpu_capability:
        # torch picks its kernels at the first operation, so this holds as long as none ran yet
        os.environ["ATEN_CPU_CAPABILITY"] = spec.cpu_capability
    if spec.nice:
        # first, so that the imports (seconds of CPU for torch) and every thread started later
        # (Linux niceness is per thread and inherited) yield to the tracker
        try:
            os.nice(spec.nice)
        except OSError:
            pass
    if spec.sched_idle and hasattr(os, "sched_setscheduler"):
        # pid 0 = this thread; threads started later (torch, zmq) inherit the policy
        try:
            os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
        except (OSError, AttributeError):
            pass
    # children never write to the terminal's stdout (the orchestrator's summary lives there)
    sys.stdout = sys.stderr
    import semslam_app.messages  # noqa: F401  (registers the app's message kinds with the codec)
    from semslam.ipc.node import run_node

    node = _node_for(spec)
    # an orphan (the orchestrator was killed) stops within half the stop timeout, or its watchdog
    # ends it: every process of the run is gone well within the stop timeout
    node.orphan_grace_s = 0.5 * node.cfg.runtime.stop_timeout_s
    node_runs.set()  # from here the node watches its parent (and cleans up what it makes)
    code = run_node(node)
    sys.stderr.flush()
    os._exit(code)  # skip interpreter teardown of torch/zmq threads: everything is closed already
