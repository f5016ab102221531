"""Bodies of child processes for the orphan tests (importable by spawned children).

A stand-in orchestrator spawns one node and hangs until the test kills it with SIGKILL. The node
owns a shared-memory segment of the run and then waits in one of two ways that never call
``check_stop``: a loop that asks only ``stopping`` (as the tracker's wait for mapping does), or a
call that never returns on its own (as native code may).
"""

from __future__ import annotations

import os
import time

from semslam.ipc.config import TransportConfig
from semslam.ipc.endpoints import Endpoints
from semslam.ipc.node import Node, run_node
from semslam.ipc.segment import Segment


class OrphanNode(Node):
    """Makes ``<shm_prefix>owned`` and unlinks it at teardown; ``mode`` says how it waits."""

    mode = "stopping"

    def setup(self) -> None:
        self.seg = Segment.create(f"{self.endpoints.shm_prefix}owned", 4096)

    def step(self) -> bool:
        if self.mode == "stopping":
            while not self.stopping:  # what TrackerNode._wait_for_mapping does
                self.poll([], 100)
        else:
            time.sleep(3600)  # a call that never looks at the node
        return True

    def teardown(self) -> None:
        self.seg.close()
        self.seg.unlink()


def orphan_node_main(endpoints: dict, config: dict, mode: str, grace_s: float) -> int:
    node = OrphanNode(f"orphan-{mode}", Endpoints.from_dict(endpoints), TransportConfig(**config))
    node.mode = mode
    node.orphan_grace_s = grace_s
    raise SystemExit(run_node(node))


def stand_in_orchestrator(endpoints: dict, config: dict, mode: str, grace_s: float, pid_path: str) -> None:
    """Spawn the node, record its pid, hang until killed."""
    import multiprocessing as mp

    p = mp.get_context("spawn").Process(target=orphan_node_main, args=(endpoints, config, mode, grace_s))
    p.start()
    with open(pid_path + ".part", "w") as f:
        f.write(str(p.pid))
    os.replace(pid_path + ".part", pid_path)
    time.sleep(600)
