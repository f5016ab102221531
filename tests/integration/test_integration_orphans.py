"""SIGKILL of ``semslam-app`` leaves nothing: killed during start-up, mid-sequence and in the final
phase, within 10 s no process of the run is alive and no segment or ipc folder of it is left.
The next start sweeps what a run whose owner died left (here: a segment made by hand)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_integration_app import FAST, _alive, _processes, _shm_prefix, _start, _wait_for

from semslam.ipc.segment import Segment, segment_exists, unlink_segment

#: the bar: every process of the run gone and its shared memory removed this long after the kill
GONE_WITHIN_S = 10.0


def _session(sid: int) -> set:
    """Pids of the live (not zombie) processes of session ``sid`` (``_start`` makes one per run)."""
    pids = set()
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            rest = (d / "stat").read_text().rsplit(")", 1)[1].split()
        except (OSError, IndexError):
            continue
        if int(rest[3]) == sid and _alive(int(d.name)):
            pids.add(int(d.name))
    return pids


def _data_lines(path: Path) -> int:
    try:
        return sum(1 for line in path.read_text().splitlines() if line and not line.startswith("#"))
    except OSError:
        return 0


def _kill_and_watch(out: Path, proc: subprocess.Popen) -> dict:
    prefix = _shm_prefix(out)
    run_id = prefix.split("-", 1)[1].rstrip("-")
    children = _session(proc.pid) - {proc.pid}
    t0 = time.monotonic()
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    left = procs = dirs = None
    while time.monotonic() - t0 < GONE_WITHIN_S + 20:  # watch past the bar, to report how long it took
        procs = _session(proc.pid)
        left = [p.name for p in Path("/dev/shm").iterdir() if p.name.startswith(prefix)]
        dirs = [str(p) for p in Path("/tmp").glob(f"ss-{run_id}-*")]
        if not procs and not left and not dirs:
            break
        time.sleep(0.05)
    took = time.monotonic() - t0
    print(f"\n{out.parent.name}: {len(children)} children, all gone {took:.2f} s after the SIGKILL")
    return {"took": took, "children": children, "procs": procs, "segments": left, "dirs": dirs}


def _check(res: dict) -> None:
    assert res["children"], "no child process was running at the kill"
    assert not res["procs"], f"processes of the run outlived the orchestrator: {res['procs']}"
    assert not res["segments"], f"shared-memory segments left: {res['segments']}"
    assert not res["dirs"], f"ipc folders left: {res['dirs']}"
    assert res["took"] < GONE_WITHIN_S, f"the run took {res['took']:.1f} s to go"


def _run(tmp_path_factory, extra=()):
    out = tmp_path_factory.mktemp("orphans") / "run"
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    # the grid placed at the first keyframe: a worker trains (and the tracker waits for it) from the start
    args = ["--dataset", "synthetic/small", "--max-frames", "30", "--viewer", "none", *FAST,
            "--set", "keyframes.placement_keyframes=1", *extra]
    return out, _start(args, out, env)


def _stale_segment() -> str:
    """A segment named like a run of a dead orchestrator (as a killed run would leave)."""
    dead = subprocess.Popen(["true"])
    dead.wait()
    name = f"semslam-0badc0de-p{dead.pid}-ring-frames"
    seg = Segment.create(name, 4096)
    seg.close()
    return name


def test_sigkill_during_start_up(tmp_path_factory):
    stale = _stale_segment()
    try:
        out, proc = _run(tmp_path_factory)
        # every process is spawned, none has finished its imports and setup yet
        assert _wait_for(lambda: "source" in _processes(out), proc, timeout=120)
        _check(_kill_and_watch(out, proc))
        assert not segment_exists(stale)
        log = (out / "run.log").read_text()
        assert f"removed what run 0badc0de-p{stale.rsplit('-p', 1)[1].split('-')[0]} left" in log
        assert "1 shared-memory segment(s)" in log
    finally:
        unlink_segment(stale)


def test_sigkill_mid_sequence(tmp_path_factory):
    out, proc = _run(tmp_path_factory)
    mid = _wait_for(
        lambda: (
            _data_lines(out / "frames.txt") >= 5
            and any(r.startswith("mapper/") for r in _processes(out))
            and not (out / "trajectory.txt").exists()
        ),
        proc,
        timeout=300,
    )
    assert mid, "the run never reached mid-sequence"
    _check(_kill_and_watch(out, proc))
    assert _data_lines(out / "trajectory_online.txt") >= 5  # what was written stays


def test_sigkill_in_the_final_phase(tmp_path_factory):
    # a long final refinement, so the kill lands while the workers train after the last frame
    out, proc = _run(tmp_path_factory, ["--set", "runtime.final_iterations=400"])
    final = _wait_for(
        lambda: (out / "trajectory.txt").exists() and not (out / "metrics.json").exists(), proc, timeout=400
    )
    assert final, "the run never reached its final phase"
    time.sleep(1.0)
    assert not (out / "metrics.json").exists(), "the final phase was over before the kill"
    _check(_kill_and_watch(out, proc))
