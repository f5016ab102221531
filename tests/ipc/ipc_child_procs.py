"""Bodies of child processes for the transport tests (importable by spawned children).

The tests put this folder on sys.path, which the spawn start method passes to its children.
"""

from __future__ import annotations

import os
import time

import numpy as np
import zmq

from semslam.ipc.codec import decode, encode
from semslam.ipc.config import TransportConfig
from semslam.ipc.convert import frame_from_message
from semslam.ipc.endpoints import Endpoints
from semslam.ipc.errors import StaleSlotError
from semslam.ipc.keyframe_store import read_keyframe
from semslam.ipc.messages import DoneMsg, StatsMsg
from semslam.ipc.node import Node, run_node
from semslam.ipc.segment import Segment
from semslam.ipc.shm import FrameRing


def pattern_frame(i: int, h: int, w: int):
    """Frame ``i`` of the test stream: values that identify ``i`` at every pixel."""
    rgb = np.full((h, w, 3), i % 251, np.uint8)
    rgb[..., 1] = (i * 7) % 256
    depth = np.full((h, w), 0.5 + i * 0.001, np.float32)
    semantic = np.full((h, w), i, np.int32)
    return rgb, depth, semantic


def ring_reader(ring_name: str, address: str, reply: str, n: int) -> None:
    """Attach the ring, pull ``n`` frame messages, check every pixel, report counts."""
    ctx = zmq.Context()
    pull = ctx.socket(zmq.PULL)
    pull.setsockopt(zmq.LINGER, 0)
    pull.connect(address)
    push = ctx.socket(zmq.PUSH)
    push.setsockopt(zmq.LINGER, 1000)
    push.connect(reply)
    good = bad = 0
    ring = FrameRing.attach(ring_name)
    try:
        for _ in range(n):
            if not pull.poll(20000):
                break
            frame = frame_from_message(decode(pull.recv()), ring, ack=True)
            rgb, depth, semantic = pattern_frame(frame.index, ring.height, ring.width)
            ok = (
                np.array_equal(frame.rgb, rgb)
                and np.array_equal(frame.depth, depth)
                and np.array_equal(frame.semantic, semantic)
            )
            good += ok
            bad += not ok
        push.send(encode(StatsMsg("reader", {"good": good, "bad": bad, "pid": os.getpid()})))
    finally:
        ring.close()
        pull.close()
        push.close()
        ctx.term()


def ring_hammer(ring_name: str, n: int, h: int, w: int) -> None:
    """Create a 2-slot overwrite ring and write ``n`` pattern frames as fast as possible."""
    ring = FrameRing.create(ring_name, 2, h, w, with_labels=True, policy="overwrite")
    try:
        for i in range(n):
            rgb, depth, semantic = pattern_frame(i, h, w)
            ring.write({"rgb": rgb, "depth": depth, "semantic": semantic})
        time.sleep(0.5)  # let the reader see the last frames before the ring goes away
    finally:
        ring.close()
        ring.unlink()


def attach_and_hang(names, ready_path: str) -> None:
    """Attach (map) every segment in ``names``, create one more of its own, then hang (to be killed)."""
    segs = [Segment.attach(n) for n in names]
    own = Segment.create(names[0] + "-child", 4096)
    with open(ready_path, "w") as f:
        f.write(str(len(segs) + (own is not None)))
    time.sleep(120)


def read_keyframes(refs, reply: str) -> None:
    """Read keyframes by reference in another process and report a checksum of each."""
    ctx = zmq.Context()
    push = ctx.socket(zmq.PUSH)
    push.setsockopt(zmq.LINGER, 1000)
    push.connect(reply)
    sums = {}
    for ref in refs:
        arrays = read_keyframe(decode(ref).images)
        sums[str(decode(ref).keyframe_id)] = float(sum(float(a.astype(np.float64).sum()) for a in arrays.values()))
    push.send(encode(DoneMsg("kf-reader", sums)))
    push.close()
    ctx.term()


class CountingNode(Node):
    """Pulls messages on the ``frames`` channel and counts them; stops only when told."""

    def setup(self) -> None:
        self.inp = self.pull(self.endpoints.frames)
        self.count = 0

    def step(self) -> bool:
        if self.recv(self.inp) is not None:
            self.count += 1
        return True

    def summary(self):
        return {"count": self.count}


def counting_node_main(endpoints: dict, config: dict) -> int:
    """A child process running a ``CountingNode`` under ``run_node`` (signals installed)."""
    node = CountingNode("counter", Endpoints.from_dict(endpoints), TransportConfig(**config))
    raise SystemExit(run_node(node))


def stale_reader_check(ring: FrameRing, deadline_s: float):
    """Read the newest frame repeatedly while a writer overwrites; count good, stale, wrong reads."""
    good = stale = wrong = 0
    end = time.monotonic() + deadline_s
    while time.monotonic() < end:
        ref = ring.latest()
        if ref is None:
            continue
        try:
            arrays = ring.read(ref)
        except StaleSlotError:
            stale += 1
            continue
        # Frame i goes to slot i % slots with generation 2 * (i // slots + 1): the reference
        # alone says which frame's pixels a successful read must return.
        i = (ref.generation // 2 - 1) * ring.slots + ref.slot
        rgb, depth, semantic = pattern_frame(i, ring.height, ring.width)
        consistent = (
            np.array_equal(arrays["rgb"], rgb)
            and np.array_equal(arrays["depth"], depth)
            and np.array_equal(arrays["semantic"], semantic)
        )
        good += consistent
        wrong += not consistent
    return good, stale, wrong


def spawn_node_and_hang(endpoints: dict, config: dict, pid_path: str) -> None:
    """Act as an orchestrator: spawn a counting node, record its pid, then hang (to be killed)."""
    import multiprocessing as mp

    p = mp.get_context("spawn").Process(target=counting_node_main, args=(endpoints, config))
    p.start()
    with open(pid_path + ".tmp", "w") as f:
        f.write(str(p.pid))
    os.replace(pid_path + ".tmp", pid_path)
    time.sleep(120)


def process_gone(pid: int) -> bool:
    """True when ``pid`` no longer runs (absent, or a zombie nobody reaped yet)."""
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("State:"):
                    return "Z" in line.split()[1]
    except FileNotFoundError:
        return True
    return False
