"""FrameRing: generations (stale reads fail, never stale pixels), policies, two processes, cleanup."""

from __future__ import annotations

import dataclasses
import multiprocessing as mp
import os
import signal
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zmq

sys.path.insert(0, str(Path(__file__).resolve().parent))
import ipc_child_procs as child

from semslam.data.frame import RGBDFrame
from semslam.ipc.arrays import to_array
from semslam.ipc.codec import decode, encode
from semslam.ipc.convert import frame_from_message, frame_to_message
from semslam.ipc.errors import RingTimeoutError, SegmentMissingError, StaleSlotError, TransportError
from semslam.ipc.segment import Segment, list_segments, segment_exists, sweep_segments
from semslam.ipc.shm import FrameRing

H, W = 480, 640


def _frame(i: int, h: int = H, w: int = W, labels: bool = True) -> RGBDFrame:
    rgb, depth, semantic = child.pattern_frame(i, h, w)
    return RGBDFrame(i, i / 30.0, rgb, depth, semantic=semantic if labels else None,
                     instance=(semantic + 1000) if labels else None, T_world_cam=np.eye(4))


def test_write_read_round_trip_and_refs(prefix):
    with FrameRing.create(prefix + "ring", 4, H, W, with_labels=True) as ring:
        f = _frame(3)
        ref = ring.write(f)
        out = ring.read(ref)
        for k in ("rgb", "depth", "semantic", "instance"):
            assert np.array_equal(out[k], getattr(f, k)) and out[k].dtype == getattr(f, k).dtype
        out["rgb"][:] = 0  # a copy: the slot is untouched
        assert np.array_equal(ring.read(ref)["rgb"], f.rgb)
        refs = ring.array_refs(ref)
        assert set(refs) == {"rgb", "depth", "semantic", "instance"}
        assert np.array_equal(to_array(refs["depth"]), f.depth)
        # a frame without labels in a ring with label planes reads back None for them
        ref2 = ring.write({"rgb": f.rgb, "depth": f.depth})
        assert ring.read(ref2)["semantic"] is None and "semantic" not in ring.array_refs(ref2)


def test_overwritten_slot_raises_stale_never_old_pixels(prefix):
    with FrameRing.create(prefix + "ring", 2, H, W, with_labels=True, policy="overwrite") as ring:
        refs = [ring.write(_frame(i)) for i in range(3)]  # frame 2 overwrote frame 0's slot
        assert refs[2].slot == refs[0].slot and refs[2].generation > refs[0].generation
        with pytest.raises(StaleSlotError, match="overwritten"):
            ring.read(refs[0])
        with pytest.raises(StaleSlotError):
            # an array reference of the old frame (what a FrameMsg carries) is stale too
            to_array(dataclasses.replace(ring.array_refs(refs[2])["rgb"], generation=refs[0].generation))
        assert not ring.is_current(refs[0]) and ring.is_current(refs[1])
        assert np.array_equal(ring.read(refs[1])["rgb"], _frame(1).rgb)


def test_read_racing_a_writer_in_another_process_is_stale_or_exact(prefix):
    """A spawned child overwrites a 2-slot ring as fast as it can; every read either raises
    StaleSlotError or returns exactly the pixels its reference names."""
    name = prefix + "hammer"
    ctx = mp.get_context("spawn")
    p = ctx.Process(target=child.ring_hammer, args=(name, 3000, 120, 160))
    p.start()
    try:
        deadline = time.monotonic() + 30
        ring = None
        while ring is None and time.monotonic() < deadline:
            try:
                ring = FrameRing.attach(name)
            except (SegmentMissingError, TransportError):
                time.sleep(0.01)
        assert ring is not None, "the writer child never created its ring"
        try:
            good = stale = wrong = 0
            while p.is_alive() or ring.written < 3000:
                g, s, w = child.stale_reader_check(ring, 0.2)
                good, stale, wrong = good + g, stale + s, wrong + w
                if ring.written >= 3000:
                    break
        finally:
            ring.close()
    finally:
        p.join(30)
    print(f"racing reads: {good} exact, {stale} stale, {wrong} wrong")
    assert p.exitcode == 0
    assert wrong == 0
    assert good > 0
    assert not segment_exists(name)


def test_wait_policy_blocks_until_ack_with_timeout_and_stop(prefix):
    with FrameRing.create(prefix + "ring", 2, 48, 64, policy="wait", wait_timeout_s=0.2) as ring:
        r0 = ring.write(_frame(0, 48, 64, labels=False))
        ring.write(_frame(1, 48, 64, labels=False))
        with pytest.raises(RingTimeoutError, match="slot 0"):
            ring.write(_frame(2, 48, 64, labels=False))
        assert ring.write(_frame(2, 48, 64, labels=False), should_stop=lambda: True) is None
        reader = FrameRing.attach(ring.name)
        try:
            # acked from another mapping (as another process would): the writer may proceed
            threading.Timer(0.05, lambda: reader.read(r0, ack=True)).start()
            r2 = ring.write(_frame(2, 48, 64, labels=False), timeout_s=10)
            assert r2.slot == 0 and np.array_equal(reader.read(r2)["rgb"], _frame(2, 48, 64).rgb)
        finally:
            reader.close()


def test_bad_frames_and_refs_are_rejected(prefix):
    with FrameRing.create(prefix + "ring", 2, H, W, with_labels=False) as ring:
        with pytest.raises(TransportError, match="640x480"):
            ring.write(_frame(0, 240, 320, labels=False))
        with pytest.raises(TransportError, match="without label planes"):
            ring.write(_frame(0))
        reader = FrameRing.attach(ring.name)
        try:
            with pytest.raises(TransportError, match="only its creator writes"):
                reader.write(_frame(0, labels=False))
        finally:
            reader.close()
    with pytest.raises(SegmentMissingError):
        FrameRing.attach(prefix + "absent")


def test_ring_across_two_processes_over_zmq(prefix, child_report):
    """Source here, reader in a spawned child: lossless (wait policy, 3 slots for 40 frames)."""
    n = 40
    ring = FrameRing.create(prefix + "ring", 3, H, W, with_labels=True, policy="wait", wait_timeout_s=60)
    push = child_report.socket(zmq.PUSH, "frames")

    def send_frames():
        for i in range(n):
            push.send(encode(frame_to_message(_frame(i), ring)))

    try:
        report, exitcode = child_report.run(
            child.ring_reader, ring.name, child_report.endpoint("frames"), child_report.endpoint("reply"), n,
            parent=send_frames, what="the reader child",
        )
    finally:
        ring.close()
        ring.unlink()
    stats = report.values
    assert stats["good"] == n and stats["bad"] == 0
    assert exitcode == 0
    assert not list_segments(prefix)


def test_frame_message_inline_round_trip():
    f = _frame(5)
    msg = decode(encode(frame_to_message(f)))
    assert msg.slot is None
    back = frame_from_message(msg)
    assert back.index == 5 and np.array_equal(back.rgb, f.rgb) and np.array_equal(back.instance, f.instance)
    assert np.array_equal(back.T_world_cam, f.T_world_cam)


def test_close_unlink_leaves_nothing(prefix):
    ring = FrameRing.create(prefix + "ring", 2, H, W)
    reader = FrameRing.attach(ring.name)
    ring.read(ring.write(_frame(0, labels=False)))
    reader.close()
    ring.close()
    assert list_segments(prefix) == [prefix + "ring"]
    ring.unlink()
    ring.unlink()  # idempotent
    assert list_segments(prefix) == []
    assert not (Path("/dev/shm") / (prefix + "ring")).exists()


def test_killed_child_that_attached_leaves_nothing_behind(prefix, tmp_path):
    """A child maps the ring (and makes a segment of its own), then dies by SIGKILL: the creator's
    unlink and a sweep of the run prefix leave /dev/shm clean."""
    ring = FrameRing.create(prefix + "ring", 2, H, W)
    ring.write(_frame(0, labels=False))
    ready = tmp_path / "ready"
    p = mp.get_context("spawn").Process(target=child.attach_and_hang, args=([ring.name], str(ready)))
    p.start()
    try:
        deadline = time.monotonic() + 60
        while not ready.exists() and time.monotonic() < deadline and p.is_alive():
            time.sleep(0.02)
        assert ready.exists(), "the child never attached"
        os.kill(p.pid, signal.SIGKILL)
        p.join(10)
        assert p.exitcode == -signal.SIGKILL
        assert segment_exists(ring.name)  # a dying reader does not take the creator's segment with it
        assert ring.read(ring.latest())["rgb"].shape == (H, W, 3)
    finally:
        ring.close()
        ring.unlink()
    assert list_segments(prefix) == [prefix + "ring-child"]  # the child's own segment: leaked
    assert sweep_segments(prefix) == [prefix + "ring-child"]
    assert list_segments(prefix) == []


def test_segment_names_are_checked():
    with pytest.raises(TransportError, match="invalid shared-memory segment name"):
        Segment.create("a/b", 16)
