#!/usr/bin/env python
"""Transport benchmark: the ring + ZeroMQ frame path, and the tracker-side cost of the runtime.

  python tools/bench_ipc.py [--json PATH] [--frames N] [--warmup W] [--height H --width W]

Runs four frame-path measurements (ring and inline, unpaced and paced at 30 Hz) and the tracker
comparison; about 20 s on 2 cores.

1. Frame path. This process is the source: it writes 640x480 RGB-D frames (rgb uint8 + depth
   float32) into a ``FrameRing`` (lossless ``wait`` policy) and sends a ``frame`` message per frame
   over a PUSH socket (ipc://); a spawned child ``Node`` receives each message, copies the frame out
   of the ring and acks the slot. Latency = from just before the ring write to just after the
   reader's copy (both clocks are the host's wall clock). The same with the arrays inline in the
   message (what a remote peer gets) for comparison.
2. Tracker overhead. The stub tracker ``semslam.tracking.gt`` (``GtTracker``) on the same frames,
   (a) called directly in this process on frames in memory, (b) in a spawned tracker ``Node``
   fed through the ring, doing what the runtime's tracker does per frame: read + ack the slot,
   track, encode and send its messages, put keyframes into the ``KeyframeStore`` and send their
   ``keyframe`` messages. The ratio is (b)'s busy time per frame over (a)'s time per frame.

Prints a table; ``--json`` writes the same figures.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any, Dict, List, Optional

import numpy as np
import zmq

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from semslam.data.frame import RGBDFrame  # noqa: E402
from semslam.geometry import make_T  # noqa: E402
from semslam.ipc.codec import encode  # noqa: E402
from semslam.ipc.config import TransportConfig  # noqa: E402
from semslam.ipc.control import ControlHub  # noqa: E402
from semslam.ipc.convert import frame_from_message, frame_to_message, tracking_messages  # noqa: E402
from semslam.ipc.endpoints import Endpoints  # noqa: E402
from semslam.ipc.keyframe_store import KeyframeStore  # noqa: E402
from semslam.ipc.messages import DoneMsg, FrameMsg, HeartbeatMsg, KeyframeMsg  # noqa: E402
from semslam.ipc.node import Node  # noqa: E402
from semslam.ipc.segment import sweep_segments  # noqa: E402
from semslam.ipc.shm import FrameRing  # noqa: E402

TRACKER_NAME = "semslam.tracking.gt.GtTracker"


# ---------------------------------------------------------------------------------------------
# frames
def make_frames(n: int, h: int, w: int, distinct: int = 8) -> List[RGBDFrame]:
    """``n`` frames on a circle (1.5 m radius, looking outwards), images cycling through ``distinct`` random ones."""
    rng = np.random.default_rng(0)
    images = [
        (rng.integers(0, 256, (h, w, 3), dtype=np.uint8), rng.uniform(0.5, 4.0, (h, w)).astype(np.float32))
        for _ in range(distinct)
    ]
    frames = []
    for i in range(n):
        a = np.deg2rad(0.5) * i  # 0.5 deg and 1.3 cm a frame: a slow hand-held pan
        c, s = np.cos(a), np.sin(a)
        R = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
        rgb, depth = images[i % distinct]
        frames.append(RGBDFrame(i, i / 30.0, rgb, depth, T_world_cam=make_T(R, np.array([1.5 * s, 0.0, 1.5 * c]))))
    return frames


def _stats_ms(values_ns: List[int]) -> Dict[str, float]:
    a = np.asarray(values_ns, dtype=np.float64) / 1e6
    return {"median_ms": float(np.median(a)), "p95_ms": float(np.percentile(a, 95)), "mean_ms": float(a.mean())}


# ---------------------------------------------------------------------------------------------
# children (spawned)
class _ReaderNode(Node):
    """Receives frame messages, copies each frame out of the ring (or the message), acks."""

    def __init__(self, *a, n: int, warmup: int, **kw) -> None:
        super().__init__(*a, **kw)
        self.n, self.warmup = n, warmup
        self.latencies: List[int] = []
        self.first_stamp = self.last_done = 0
        self.ring: Optional[FrameRing] = None

    def setup(self) -> None:
        self.inp = self.pull(self.endpoints.frames)
        self.seen = 0

    def step(self) -> bool:
        msg = self.recv(self.inp)
        if msg is None:
            return True
        assert isinstance(msg, FrameMsg)
        if msg.slot is not None and self.ring is None:
            self.ring = FrameRing.attach(msg.slot.name)
        frame = frame_from_message(msg, self.ring, ack=True)
        done = time.time_ns()
        assert frame.rgb.shape[2] == 3
        self.seen += 1
        if self.seen > self.warmup:
            if not self.latencies:
                self.first_stamp = msg.stamp_ns
            self.latencies.append(done - msg.stamp_ns)
            self.last_done = done
        return self.seen < self.n + self.warmup

    def teardown(self) -> None:
        if self.ring is not None:
            self.ring.close()

    def summary(self) -> Dict[str, Any]:
        return {"latencies_ns": self.latencies, "first_stamp": self.first_stamp, "last_done": self.last_done}


class _TrackerNode(Node):
    """What the runtime's tracker does per frame, around the stub tracker."""

    def __init__(self, *a, n: int, warmup: int, spill_dir: str, **kw) -> None:
        super().__init__(*a, **kw)
        self.n, self.warmup, self.spill_dir = n, warmup, spill_dir
        self.busy: List[int] = []
        self.track_only: List[int] = []
        self.read_ns: List[int] = []
        self.emit_ns: List[int] = []
        self.ring: Optional[FrameRing] = None
        self.keyframes = 0

    def setup(self) -> None:
        from semslam.tracking.gt import GtTracker

        self.inp = self.pull(self.endpoints.frames)
        self.out = self.push(self.endpoints.tracker, bind=True)
        self.store = KeyframeStore.create(
            self.endpoints.keyframe_prefix, self.spill_dir, self.config.keyframe_ram_bytes
        )
        self.tracker = GtTracker()
        self.seen = 0

    def step(self) -> bool:
        msg = self.recv(self.inp)
        if msg is None:
            return True
        t0 = time.perf_counter_ns()
        if msg.slot is not None and self.ring is None:
            self.ring = FrameRing.attach(msg.slot.name)
        frame = frame_from_message(msg, self.ring, ack=True)
        t1 = time.perf_counter_ns()
        out = self.tracker.track(frame)
        t2 = time.perf_counter_ns()
        for m in tracking_messages(out):
            self.send(self.out, m)
        t25 = time.perf_counter_ns()
        if out.is_keyframe:
            ref = self.store.put(out.keyframe_id, frame.rgb, frame.depth, frame.semantic)
            self.send(self.out, KeyframeMsg(out.keyframe_id, out.map_id, frame.timestamp, out.T_world_cam, ref, {}))
            self.keyframes += 1
        t3 = time.perf_counter_ns()
        self.seen += 1
        if self.seen > self.warmup:
            self.busy.append(t3 - t0)
            self.track_only.append(t2 - t1)
            self.read_ns.append(t1 - t0)
            self.emit_ns.append(t25 - t2)
        return self.seen < self.n + self.warmup

    def teardown(self) -> None:
        if self.ring is not None:
            self.ring.close()
        self.tracker.close()
        self.store.unlink_all()

    def summary(self) -> Dict[str, Any]:
        return {"busy_ns": self.busy, "track_ns": self.track_only, "read_ns": self.read_ns, "emit_ns": self.emit_ns,
                "keyframes": self.keyframes}


def _child_main(kind: str, endpoints: dict, config: dict, kwargs: dict) -> None:
    cls = {"reader": _ReaderNode, "tracker": _TrackerNode}[kind]
    node = cls(kind, Endpoints.from_dict(endpoints), TransportConfig(**config), **kwargs)
    node.install_signal_handlers()
    node.run(hold_s=30.0)  # keep sockets open until the parent has read everything


# ---------------------------------------------------------------------------------------------
# parent side
class _Session:
    """One spawned child with the control hub, the frame PUSH and (optionally) a drain of its output."""

    def __init__(self, kind: str, cfg: TransportConfig, cfg_dict: dict, kwargs: dict, drain_output: bool) -> None:
        self.ep = Endpoints.create(cfg)
        self.cfg = cfg
        self.hub = ControlHub(self.ep, cfg)
        self.ctx = zmq.Context()
        self.push = self.ctx.socket(zmq.PUSH)
        self.push.setsockopt(zmq.LINGER, 0)
        self.push.setsockopt(zmq.SNDHWM, cfg.work_hwm)
        self.push.bind(self.ep.frames)
        self.drained = 0
        self._drain_stop = threading.Event()
        self._drain: Optional[threading.Thread] = None
        if drain_output:
            self._drain = threading.Thread(target=self._drain_loop, daemon=True)
            self._drain.start()
        self.proc = mp.get_context("spawn").Process(
            target=_child_main, args=(kind, self.ep.to_dict(), cfg_dict, kwargs)
        )
        self.proc.start()
        self._wait(HeartbeatMsg, 120)  # the child is set up and connected

    def _drain_loop(self) -> None:
        pull = self.ctx.socket(zmq.PULL)
        pull.setsockopt(zmq.LINGER, 0)
        pull.connect(self.ep.tracker)
        while not self._drain_stop.is_set():
            if pull.poll(50):
                pull.recv()
                self.drained += 1
        pull.close()

    def _wait(self, kind, timeout_s: float):
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            m = self.hub.recv(100)
            if isinstance(m, kind):
                return m
            if not self.proc.is_alive():
                raise RuntimeError(f"benchmark child exited with {self.proc.exitcode}")
        raise RuntimeError(f"no {kind.__name__} from the benchmark child within {timeout_s} s")

    def send(self, data: bytes) -> None:
        while True:
            try:
                self.push.send(data, zmq.NOBLOCK)
                return
            except zmq.Again:
                self.push.poll(100, zmq.POLLOUT)

    def finish(self) -> Dict[str, Any]:
        done = self._wait(DoneMsg, 300)
        while self.proc.is_alive():
            self.hub.stop("benchmark over")
            self.proc.join(0.1)
        self._drain_stop.set()
        if self._drain is not None:
            self._drain.join()
        self.push.close()
        self.ctx.term()
        self.hub.close()
        sweep_segments(self.ep.shm_prefix)
        self.ep.cleanup()
        if not done.ok:
            raise RuntimeError(f"benchmark child failed: {done.error}")
        return done.summary


def bench_frame_path(
    frames: List[RGBDFrame], warmup: int, inline: bool, rate_hz: Optional[float] = None
) -> Dict[str, Any]:
    """Frames/s and latency of source -> reader for ``frames`` (after ``warmup`` extra ones).

    Unpaced (``rate_hz`` None) the source writes as fast as the reader releases slots, so latency
    includes waiting behind the frames queued ahead; paced, it is the latency of a lone frame.
    """
    cfg_dict = {"ring_slots": 8, "work_hwm": 8}  # queue no deeper than the ring
    cfg = TransportConfig(**cfg_dict)
    n = len(frames)
    s = _Session("reader", cfg, cfg_dict, {"n": n, "warmup": warmup}, drain_output=False)
    h, w = frames[0].height, frames[0].width
    ring = (
        None if inline else FrameRing.create(s.ep.ring_name(), cfg.ring_slots, h, w, policy="wait", wait_timeout_s=60)
    )
    try:
        t_next = time.monotonic()
        for f in frames[:warmup] + frames:
            if rate_hz:
                t_next += 1.0 / rate_hz
                time.sleep(max(0.0, t_next - time.monotonic()))
            stamp = time.time_ns()
            msg = frame_to_message(f, ring)
            msg.stamp_ns = stamp
            s.send(encode(msg))
        summary = s.finish()
    finally:
        if ring is not None:
            ring.close()
            ring.unlink()
    lat = summary["latencies_ns"]
    span_s = (summary["last_done"] - summary["first_stamp"]) / 1e9
    return {"frames": len(lat), "fps": len(lat) / span_s, **_stats_ms(lat)}


def bench_tracker(frames: List[RGBDFrame], warmup: int, spill_dir: str) -> Dict[str, Any]:
    """The stub tracker directly on in-memory frames, then inside a tracker node fed by the ring."""
    from semslam.tracking.gt import GtTracker

    # warm-up frames first, then the measured ones (renumbered: a tracker wants increasing indices)
    all_frames = frames[:warmup] + [
        RGBDFrame(f.index + warmup, f.timestamp + warmup / 30, f.rgb, f.depth, T_world_cam=f.T_world_cam)
        for f in frames
    ]
    tracker = GtTracker()
    for f in all_frames[:warmup]:
        tracker.track(f)
    direct = []
    t_start = time.perf_counter_ns()
    for f in all_frames[warmup:]:
        t0 = time.perf_counter_ns()
        tracker.track(f)
        direct.append(time.perf_counter_ns() - t0)
    direct_wall = (time.perf_counter_ns() - t_start) / 1e9
    tracker.close()

    cfg_dict = {"ring_slots": 8, "work_hwm": 8}  # queue no deeper than the ring
    cfg = TransportConfig(**cfg_dict)
    n = len(frames)
    s = _Session("tracker", cfg, cfg_dict, {"n": n, "warmup": warmup, "spill_dir": spill_dir}, drain_output=True)
    h, w = frames[0].height, frames[0].width
    ring = FrameRing.create(s.ep.ring_name(), cfg.ring_slots, h, w, policy="wait", wait_timeout_s=60)
    try:
        t_first = None
        for f in all_frames:
            if f.index == warmup:
                t_first = time.perf_counter_ns()
            s.send(encode(frame_to_message(f, ring)))
        summary = s.finish()
        runtime_wall = (time.perf_counter_ns() - t_first) / 1e9
    finally:
        ring.close()
        ring.unlink()
    d = _stats_ms(direct)
    b = _stats_ms(summary["busy_ns"])
    t = _stats_ms(summary["track_ns"])
    return {
        "tracker": TRACKER_NAME,
        "frames": n,
        "keyframes": summary["keyframes"],
        "direct_ms_per_frame": d["mean_ms"],
        "direct_median_ms": d["median_ms"],
        "direct_fps": n / direct_wall,
        "runtime_busy_ms_per_frame": b["mean_ms"],
        "runtime_busy_median_ms": b["median_ms"],
        "runtime_busy_p95_ms": b["p95_ms"],
        "runtime_track_ms_per_frame": t["mean_ms"],
        "runtime_read_ms_per_frame": _stats_ms(summary["read_ns"])["mean_ms"],
        "runtime_send_ms_per_frame": _stats_ms(summary["emit_ns"])["mean_ms"],
        "runtime_keyframe_ms_per_frame": b["mean_ms"] - t["mean_ms"] - _stats_ms(summary["read_ns"])["mean_ms"]
        - _stats_ms(summary["emit_ns"])["mean_ms"],
        "runtime_fps": n / runtime_wall,
        "overhead_ms_per_frame": b["mean_ms"] - d["mean_ms"],
        "ratio": b["mean_ms"] / d["mean_ms"],
        "messages_out": s.drained,
    }


def main(argv: Optional[List[str]] = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=300, help="measured frames per run (default 300)")
    ap.add_argument("--warmup", type=int, default=20, help="unmeasured frames first (default 20)")
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--json", type=Path, help="write the figures here")
    args = ap.parse_args(argv)
    if args.frames < 2 or args.warmup < 0:
        ap.error("--frames must be >= 2 and --warmup >= 0")

    frames = make_frames(args.frames, args.height, args.width)
    results: Dict[str, Any] = {
        "frame_size": f"{args.width}x{args.height}",
        "frame_mb": (frames[0].rgb.nbytes + frames[0].depth.nbytes) / 2**20,
        "cpus": os.cpu_count(),
    }
    results["ring"] = bench_frame_path(frames, args.warmup, inline=False)
    results["inline"] = bench_frame_path(frames, args.warmup, inline=True)
    paced = frames[: min(len(frames), 90)]
    results["ring_30hz"] = bench_frame_path(paced, min(args.warmup, 10), inline=False, rate_hz=30.0)
    results["inline_30hz"] = bench_frame_path(paced, min(args.warmup, 10), inline=True, rate_hz=30.0)
    with tempfile.TemporaryDirectory(prefix="bench-ipc-") as spill:
        results["tracker"] = bench_tracker(frames, args.warmup, spill)

    r, i, t = results["ring"], results["inline"], results["tracker"]
    print(f"transport benchmark: {results['frame_size']} RGB-D ({results['frame_mb']:.2f} MB/frame), "
          f"{args.frames} frames after {args.warmup} warm-up, {results['cpus']} CPUs")
    print(f"{'path':<34}{'frames/s':>10}{'median ms':>11}{'p95 ms':>9}")
    print(f"{'ring + zmq ipc (same host)':<34}{r['fps']:>10.1f}{r['median_ms']:>11.2f}{r['p95_ms']:>9.2f}")
    print(f"{'inline arrays + zmq ipc (remote)':<34}{i['fps']:>10.1f}{i['median_ms']:>11.2f}{i['p95_ms']:>9.2f}")
    for key, label in (("ring_30hz", "ring, source paced at 30 Hz"), ("inline_30hz", "inline, source paced at 30 Hz")):
        p = results[key]
        print(f"{label:<34}{p['fps']:>10.1f}{p['median_ms']:>11.2f}{p['p95_ms']:>9.2f}")
    print(f"tracker overhead ({t['tracker']}, {t['keyframes']} keyframes):")
    print(f"  direct, in one process     {t['direct_ms_per_frame']:8.3f} ms/frame  ({t['direct_fps']:.1f} frames/s)")
    print(f"  runtime tracker node busy  {t['runtime_busy_ms_per_frame']:8.3f} ms/frame  "
          f"(median {t['runtime_busy_median_ms']:.3f}, p95 {t['runtime_busy_p95_ms']:.3f}; of which track "
          f"{t['runtime_track_ms_per_frame']:.3f}; {t['runtime_fps']:.1f} frames/s end to end)")
    print(f"    ring read + ack {t['runtime_read_ms_per_frame']:.3f}, track {t['runtime_track_ms_per_frame']:.3f}, "
          f"encode + send {t['runtime_send_ms_per_frame']:.3f}, keyframe store + message "
          f"{t['runtime_keyframe_ms_per_frame']:.3f} ms/frame (mean)")
    print(f"  overhead {t['overhead_ms_per_frame']:.3f} ms/frame, ratio runtime/direct {t['ratio']:.2f}")
    if args.json:
        args.json.write_text(json.dumps(results, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
