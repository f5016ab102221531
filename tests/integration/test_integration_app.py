"""``semslam-app`` end to end, in a subprocess, on CPU, with the stub tracker (the design card's test).

Runs (each shared by the assertions on it, module-scoped):

- the main run on ``synthetic/small`` (viewer saved), during which one mapper worker is killed
  with SIGKILL once it has a checkpoint: run folder contents, metrics, trajectories, meshes, the
  recording's entities, the restart, nothing lost, nothing left behind;
- scripted tracking loss and loop closure (two maps, two sets of checkpoints; the workers' keyframe
  poses change), with the viewer killed early (SLAM goes on);
- SIGINT to the orchestrator alone, started with SIGINT ignored as a shell may do;
- the tracker killed (a critical process): ordered stop, one-line error, non-zero exit;
- a scripted loss and return to map 0, with map 0's worker killed by SIGKILL while it is parked:
  it comes back from its checkpoint when map 0 is active again and goes on counting;
- a scripted loss and a merge of map 1 into map 0: map 1's network re-anchored into map 0's frame,
  one map in one frame in trajectory.txt;
- (slow) a slice of ``synthetic/apartment`` spanning several subspaces.

Iteration budgets are tiny (``--set``): these tests check the runtime, not the map quality.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import trimesh

# Small budgets: a few iterations per keyframe, few rays, coarse meshes, two held-out frames.
BUDGET = [
    "--device", "cpu",
    "--tracker", "gt",  # scripted losses, loops and keyframes (tracking.gt.*)
    "--set", "runtime.iterations_per_keyframe=10",
    "--set", "runtime.final_iterations=40",
    "--set", "runtime.worker_nice=0",
    "--set", "runtime.checkpoint_every_s=2",
    "--set", "runtime.preview_every_s=3",
    "--set", "runtime.mesh_every_s=6",
    "--set", "runtime.mesh_voxel=0.08",
    "--set", "runtime.heldout_max_frames=2",
    "--set", "mapping.rays_per_step=256",
    "--set", "tracking.gt.keyframe_every=10",
    "--set", "tracking.gt.keyframe_translation=0",
    "--set", "tracking.gt.keyframe_rotation_deg=0",
]
# the small room in one or two 8 m cubes: few workers, a short run
FAST = BUDGET + ["--set", "keyframes.subspace_size=8"]
RUN_TIMEOUT_S = 600


def _env(tmp_path_factory) -> dict:
    # os.environ holds the per-session cache tests/conftest.py set (scenes generated once)
    env = dict(os.environ)
    env["PYTHONUNBUFFERED"] = "1"
    return env


def _start(args, out: Path, env: dict, ignore_sigint: bool = False) -> subprocess.Popen:
    def pre():
        if ignore_sigint:
            signal.signal(signal.SIGINT, signal.SIG_IGN)

    return subprocess.Popen([sys.executable, "-m", "semslam_app.cli", "--output", str(out), *args],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
                            start_new_session=True, preexec_fn=pre)


def _processes(out: Path) -> dict:
    try:
        return json.loads((out / "processes.json").read_text())
    except (FileNotFoundError, json.JSONDecodeError):
        return {}


def _wait_for(pred, proc: subprocess.Popen, timeout: float = RUN_TIMEOUT_S):
    """Poll ``pred()`` until it returns something truthy; None if the run ended first."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        v = pred()
        if v:
            return v
        if proc.poll() is not None:
            return None
        time.sleep(0.2)
    return None


def _finish(proc: subprocess.Popen) -> tuple:
    try:
        stdout, stderr = proc.communicate(timeout=RUN_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        stdout, stderr = proc.communicate()
        pytest.fail(f"semslam-app did not finish in {RUN_TIMEOUT_S} s:\n{stderr[-3000:]}")
    return proc.returncode, stdout, stderr


def _shm_prefix(out: Path) -> str:
    for line in (out / "run.log").read_text().splitlines():
        if "shared memory prefix" in line:
            return line.rsplit(" ", 1)[-1]
    raise AssertionError("run.log does not name the run's shared-memory prefix")


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # a zombie (not yet reaped by a dead parent's init) counts as gone
    try:
        return Path(f"/proc/{pid}/stat").read_text().split()[2] != "Z"
    except OSError:
        return False


def _assert_nothing_left(out: Path, pids) -> None:
    prefix = _shm_prefix(out)
    left = [p.name for p in Path("/dev/shm").iterdir() if p.name.startswith(prefix)]
    assert left == [], f"shared-memory segments left behind: {left}"
    deadline = time.monotonic() + 5.0
    while time.monotonic() < deadline and any(_alive(p) for p in pids):
        time.sleep(0.1)
    assert [p for p in pids if _alive(p)] == [], "child processes left behind"


def _worker_state(folder: Path) -> dict:
    p = folder / "worker.json"
    return json.loads(p.read_text()) if p.is_file() else {}


# --------------------------------------------------------------------------------------------------
# the main run, with a worker killed by SIGKILL
# --------------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def main_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("app") / "run"
    env = _env(tmp_path_factory)
    proc = _start(["--dataset", "synthetic/small", "--max-frames", "40", "--viewer", "save", *FAST], out, env)
    seen_pids = set()

    def checkpointed_worker():
        procs = _processes(out)
        seen_pids.update(procs.values())
        for role, pid in procs.items():
            if role.startswith("mapper/") and (out / "maps" / role[len("mapper/"):] / "checkpoint.pt").is_file():
                return role, pid
        return None

    victim = _wait_for(checkpointed_worker, proc)
    before = {}
    policy = None
    if victim is not None:
        before = _worker_state(out / "maps" / victim[0][len("mapper/"):])
        try:
            policy = os.sched_getscheduler(victim[1])
        except OSError:
            pass
        os.kill(victim[1], signal.SIGKILL)
    rc, stdout, stderr = _finish(proc)
    seen_pids.update(_processes(out).values())
    return {"out": out, "rc": rc, "stdout": stdout, "stderr": stderr, "victim": victim, "before": before,
            "pids": seen_pids, "victim_policy": policy}


def test_main_run_succeeds_and_writes_the_run_folder(main_run):
    out = main_run["out"]
    assert main_run["rc"] == 0, main_run["stderr"][-3000:]
    for name in ("config.yaml", "processes.json", "run.log", "trajectory.txt", "trajectory_online.txt",
                 "keyframes.txt", "reference.txt", "frames.txt", "metrics.json", "mesh.ply", "mesh_semantic.ply",
                 "recording.rrd"):
        assert (out / name).is_file(), f"{name} missing from the run folder"
    workers = sorted(p.parent for p in (out / "maps").glob("*/*/checkpoint.pt"))
    assert workers, "no checkpoint in maps/<map>/<subspace>/"
    assert all((w / "mesh.ply").is_file() for w in workers)
    assert "run " in main_run["stdout"] and "ATE" in main_run["stdout"]


def test_main_run_metrics_are_filled_in(main_run):
    m = json.loads((main_run["out"] / "metrics.json").read_text())
    r = m["run"]
    assert set(r) >= {"frames", "tracked", "keyframes", "maps", "subspaces", "restarts", "wall_s", "fps", "map_mb"}
    assert r["frames"] == 40 and r["tracked"] == 40
    assert r["keyframes"] == 4  # every 10th frame with the translation and rotation rules off
    assert r["maps"] == 1 and r["subspaces"] >= 1
    assert r["wall_s"] > 0 and r["fps"] == pytest.approx(40 / r["wall_s"], rel=1e-2)
    assert r["map_mb"] > 0
    # the stub tracker replays the reference poses: no error
    assert m["ate"]["rmse_cm"] < 0.01 and m["ate"]["max_cm"] < 0.01
    h = m["heldout"]
    assert set(h) >= {"frames", "depth_l1_cm", "psnr_db", "ssim", "lpips"}
    assert h["frames"] >= 1 and 3.0 < h["psnr_db"] < 60.0 and 0.0 <= h["depth_l1_cm"] < 500.0


def test_main_run_trajectories_use_the_dataset_timestamps(main_run):
    from semslam.eval.trajectory import read_tum

    out = main_run["out"]
    traj, online, ref = (read_tum(out / n) for n in ("trajectory.txt", "trajectory_online.txt", "reference.txt"))
    assert len(traj) == len(online) == len(ref) == 40
    assert np.allclose(traj.timestamps, np.arange(40) / 30.0, atol=1e-6)
    assert np.allclose(traj.poses, ref.poses, atol=1e-6)
    kf = read_tum(out / "keyframes.txt")
    assert np.allclose(kf.timestamps, np.arange(0, 40, 10) / 30.0, atol=1e-6)


def test_main_run_merged_mesh_is_not_empty(main_run):
    out = main_run["out"]
    mesh = trimesh.load(out / "mesh.ply", process=False, force="mesh")
    sem = trimesh.load(out / "mesh_semantic.ply", process=False, force="mesh")
    assert len(mesh.faces) > 100 and len(sem.faces) > 100
    assert np.all(np.isfinite(mesh.vertices))


def test_processes_json_is_a_flat_role_to_pid_map(main_run):
    procs = _processes(main_run["out"])
    assert {"source", "tracker", "keyframes", "viewer"} <= set(procs)
    assert any(r.startswith("mapper/0/") for r in procs)
    assert all(isinstance(v, int) and v > 0 for v in procs.values())


def test_killed_worker_is_restarted_and_loses_nothing(main_run):
    out = main_run["out"]
    assert main_run["victim"] is not None, "no worker had a checkpoint while the run was alive"
    role, pid = main_run["victim"]
    log = (out / "run.log").read_text()
    assert f"restart {role} " in log
    assert json.loads((out / "metrics.json").read_text())["run"]["restarts"] >= 1
    assert _processes(out)[role] != pid
    assert f"[{role}] resumed from" in main_run["stderr"]
    after = _worker_state(out / "maps" / role[len("mapper/"):])
    assert set(main_run["before"].get("keyframes", [])) <= set(after["keyframes"])
    assert after["iterations"] >= main_run["before"].get("iterations", 0)
    # every keyframe reached some worker
    kf_ids = {int(line.split()[0]) for line in (out / "frames.txt").read_text().splitlines()
              if line and not line.startswith("#") and line.split()[4] == "1"}
    trained = set()
    for w in (out / "maps").glob("*/*"):
        trained |= set(_worker_state(w).get("keyframes", []))
    assert kf_ids <= trained


@pytest.mark.skipif(not hasattr(os, "SCHED_IDLE"), reason="SCHED_IDLE is Linux-only")
def test_mapper_workers_of_a_lossless_run_keep_the_normal_policy(main_run):
    # the idle policy (runtime.worker_sched_idle) is for realtime runs: in a lossless run the tracker
    # waits for the workers, and any other load on the machine would starve them and stall the run
    # (supervisor.scheduling_for; the realtime case in tests/app/test_app_supervision.py)
    assert main_run["victim"] is not None
    assert main_run["victim_policy"] == os.SCHED_OTHER


def test_mapper_workers_report_their_cpu_kernels(main_run):
    # a lossless run leaves torch its own kernels (runtime.worker_kernels caps them in realtime runs)
    import torch

    lines = [ln for ln in main_run["stderr"].splitlines() if ln.startswith("[mapper/") and "torch CPU kernels:" in ln]
    assert lines, "no mapper worker reported its torch CPU kernels"
    native = torch.backends.cpu.get_cpu_capability()
    assert all(ln.endswith(f"torch CPU kernels: {native}") for ln in lines), lines


def test_recording_has_the_expected_entities(main_run):
    import rerun as rr

    paths = {str(p) for p in rr.chunk.RrdReader(str(main_run["out"] / "recording.rrd")).store().schema().entity_paths()}
    paths = {p if p.startswith("/") else "/" + p for p in paths}
    for expected in ("/world/camera", "/world/camera/image/rgb", "/world/camera/image/depth", "/world/trajectory",
                     "/world/keyframes", "/world/subspaces"):
        assert expected in paths, f"{expected} not in the recording ({sorted(paths)[:20]})"
    assert any(p.startswith("/world/mesh/0/") for p in paths)
    # one root per statistic, a line per network under it (semslam.viz.paths)
    assert any(p.startswith("/mapper/stats/log10_loss/0/") for p in paths), sorted(p for p in paths if "mapper" in p)


def test_main_run_leaves_no_segment_and_no_process(main_run):
    _assert_nothing_left(main_run["out"], main_run["pids"])


# --------------------------------------------------------------------------------------------------
# scripted tracking loss + loop closure, viewer killed
# --------------------------------------------------------------------------------------------------

def _copy_with_broken_frame(env: dict, dest: Path, broken: int) -> Path:
    """The small scene copied as a Replica folder, with colour image ``broken`` unreadable."""
    import shutil

    from semslam.data import open_dataset

    folder = open_dataset("synthetic/small").mesh_path.parent  # the session cache env also names
    shutil.copytree(folder, dest)
    (dest / "results" / f"frame{broken:06d}.jpg").write_bytes(b"not a jpeg")
    return dest


@pytest.fixture(scope="module")
def atlas_run(tmp_path_factory):
    base = tmp_path_factory.mktemp("app")
    out = base / "run"
    env = _env(tmp_path_factory)
    data = _copy_with_broken_frame(env, base / "small-replica", broken=33)
    args = ["--dataset", str(data), "--format", "replica", "--max-frames", "50", "--viewer", "save", "--preload", *FAST,
            "--set", "tracking.gt.lose_tracking=[[15, 20]]", "--set", "tracking.gt.loop_closures=[45]",
            "--set", "tracking.gt.drift_translation=0.004", "--set", "tracking.gt.seed=3"]
    proc = _start(args, out, env)
    viewer = _wait_for(lambda: _processes(out).get("viewer"), proc)
    if viewer is not None:
        _wait_for(lambda: (out / "recording.rrd").exists(), proc, timeout=120)
        os.kill(viewer, signal.SIGKILL)
    rc, stdout, stderr = _finish(proc)
    return {"out": out, "rc": rc, "stdout": stdout, "stderr": stderr, "viewer": viewer}


def test_tracking_loss_gives_two_maps_with_their_checkpoints(atlas_run):
    out = atlas_run["out"]
    assert atlas_run["rc"] == 0, atlas_run["stderr"][-3000:]
    m = json.loads((out / "metrics.json").read_text())["run"]
    assert m["maps"] == 2 and m["tracked"] == 44  # 15-19 lost, 33 unreadable
    assert list((out / "maps" / "0").glob("*/checkpoint.pt")) and list((out / "maps" / "1").glob("*/checkpoint.pt"))
    assert (out / "mesh.ply").is_file()


def test_loop_closure_changes_the_workers_keyframe_poses(atlas_run):
    from semslam.eval.trajectory import read_tum
    from semslam.keyframes.cube import Cube
    from semslam.mapping.checkpoint import load_checkpoint

    out = atlas_run["out"]
    final = read_tum(out / "keyframes.txt")
    online = read_tum(out / "trajectory_online.txt")
    final_at = {round(t, 6): T for t, T in zip(final.timestamps, final.poses)}
    online_at = {round(t, 6): T for t, T in zip(online.timestamps, online.poses)}
    moved = 0
    for ck in (out / "maps" / "1").glob("*/checkpoint.pt"):
        cube = Cube.from_dict(json.loads((ck.parent / "worker.json").read_text()))
        for kf_id, T_grid in load_checkpoint(ck).keyframe_poses.items():
            T = cube.pose_to_map(T_grid)  # a worker trains in its map's grid frame
            t = round(kf_id / 30.0, 6)  # keyframe id = frame index; small is at 30 Hz
            assert np.allclose(T, final_at[t], atol=1e-5), "worker keyframe pose is not the corrected one"
            moved += np.linalg.norm(T[:3, 3] - online_at[t][:3, 3]) > 1e-3
    assert moved >= 1, "the loop closure moved no keyframe of the workers"
    assert json.loads((out / "metrics.json").read_text())["run"]["loop_closures"] == 1
    lines = [ln for ln in (out / "run.log").read_text().splitlines() if "loop closure" in ln]
    assert len(lines) == 1 and "at frame 45" in lines[0] and "moved" in lines[0], lines


def test_unreadable_frame_is_reported_and_skipped(atlas_run):
    out = atlas_run["out"]
    assert "[source] frame 33 skipped" in atlas_run["stderr"] and "frame000033" in atlas_run["stderr"]
    assert "[source] 49 frames preloaded" in atlas_run["stderr"]  # --preload: read before playback
    indices = [int(line.split()[0]) for line in (out / "frames.txt").read_text().splitlines()
               if line and not line.startswith("#")]
    assert 33 not in indices and len(indices) == 49


def test_dead_viewer_does_not_stop_slam(atlas_run):
    assert atlas_run["viewer"] is not None
    log = (atlas_run["out"] / "run.log").read_text()
    assert "the viewer died" in log
    assert atlas_run["rc"] == 0


# --------------------------------------------------------------------------------------------------
# scripted loss and return to map 0; map 0's worker killed while parked
# --------------------------------------------------------------------------------------------------

def _log_has(out: Path, text: str) -> bool:
    try:
        return text in (out / "run.log").read_text()
    except FileNotFoundError:
        return False


@pytest.fixture(scope="module")
def return_run(tmp_path_factory):
    """Frames 25-27 lost: map 1 from frame 28; 40-42 lost, then back in map 0 at frame 43. Each map's
    first keyframe places its grid (so map 1 trains before it is parked). Map 0's worker is killed
    by SIGKILL while parked: after it wrote its retirement checkpoint, while it meshes."""
    out = tmp_path_factory.mktemp("app") / "run"
    env = _env(tmp_path_factory)
    args = ["--dataset", "synthetic/small", "--max-frames", "60", "--viewer", "none", *FAST,
            "--set", "keyframes.placement_keyframes=1",
            "--set", "tracking.gt.lose_tracking=[[25, 28], [40, 43]]", "--set", "tracking.gt.returns=[[43, 0]]"]
    proc = _start(args, out, env)

    def parked_and_saved():
        if not _log_has(out, "map 0 non-active at frame 28"):
            return None
        for role, pid in _processes(out).items():
            folder = out / "maps" / role[len("mapper/"):]
            opt, state = folder / "optimizer.pt", folder / "worker.json"
            # optimizer.pt is written at retirement only, then the checkpoint and worker.json: then it meshes
            if role.startswith("mapper/0/") and opt.is_file() and state.is_file() \
                    and state.stat().st_mtime >= opt.stat().st_mtime:
                return role, pid
        return None

    victim = _wait_for(parked_and_saved, proc)
    before = {}
    if victim is not None:
        before = _worker_state(out / "maps" / victim[0][len("mapper/"):])
        try:
            os.kill(victim[1], signal.SIGKILL)
        except ProcessLookupError:
            victim = None  # it exited first: the assertions below say so
    rc, stdout, stderr = _finish(proc)
    return {"out": out, "rc": rc, "stderr": stderr, "victim": victim, "before": before}


def test_a_return_revives_the_parked_map_from_its_checkpoints(return_run):
    out, victim = return_run["out"], return_run["victim"]
    assert return_run["rc"] == 0, return_run["stderr"][-3000:]
    assert victim is not None, "map 0's parked worker exited before it could be killed"
    role = victim[0]
    log = (out / "run.log").read_text()
    assert "map return at frame 43 (map 0)" in log and "map 0 active again at frame 43" in log
    assert f"{role} died (signal 9) while its map is non-active" in log
    assert f"revive {role} from its checkpoint: its map is active again (it had died: signal 9)" in log
    # killed after its retirement checkpoint: weights, iteration count and optimiser state come back
    n = return_run["before"]["iterations"]
    assert n > 0 and f"{role}: resumed from its checkpoint at iteration {n}, optimiser state restored" in log
    run = json.loads((out / "metrics.json").read_text())["run"]
    assert (run["maps"], run["maps_started"], run["merges"]) == (2, 2, 0)
    assert run["workers"][role]["iterations"] > n  # it went on counting from where it stopped
    state = _worker_state(out / "maps" / role[len("mapper/"):])
    assert set(state["keyframes"]) >= {0, 10, 20, 43, 53}  # map 0's keyframes from before and after its return
    # map 1's worker saved its state at the return and was not restarted
    m1 = [r for r in run["workers"] if r.startswith("mapper/1/")]
    assert m1 and all(f"{r} saved its state and exited (its map is non-active)" in log for r in m1)
    assert not any(f"revive {r}" in log for r in m1) and run["restarts"] == 0
    assert (out / "mesh.ply").is_file()


def test_a_merge_reanchors_the_absorbed_network_and_leaves_one_map(tmp_path_factory):
    from semslam.eval.trajectory import read_tum
    from semslam.keyframes.cube import Cube

    out = tmp_path_factory.mktemp("app") / "run"
    proc = _start(["--dataset", "synthetic/small", "--max-frames", "50", "--viewer", "none", *FAST,
                   "--set", "keyframes.placement_keyframes=1", "--set", "tracking.gt.lose_tracking=[[25, 28]]",
                   "--set", "tracking.gt.merges=[[40, 0]]"], out, _env(tmp_path_factory))
    rc, stdout, stderr = _finish(proc)
    assert rc == 0, stderr[-3000:]
    log = (out / "run.log").read_text()
    assert "map merge at frame 40 (map 0): map 1 merged into map 0: 2 keyframes moved" in log
    merged = [ln for ln in log.splitlines() if "keyframes: map 1 merged into map 0 at frame 40" in ln]
    assert len(merged) == 1 and "re-anchored: mapper/1/" in merged[0], merged
    metrics = json.loads((out / "metrics.json").read_text())
    run = metrics["run"]
    assert (run["maps"], run["maps_started"], run["merges"]) == (1, 2, 1)
    # one map at the end: merges.json says so, the ATE aligns one trajectory, mesh.ply holds both maps
    assert json.loads((out / "merges.json").read_text()) == {"merged_into": {"1": 0}}
    assert metrics["ate"]["maps_aligned"] == 1
    assert "meshes: maps 0, 1 were merged into map 0" in log and "subspace(s) of maps 0, 1" in log
    # the gt tracker's map 0 is the dataset's frame: after the merge every final pose is the reference
    traj, ref = read_tum(out / "trajectory.txt"), read_tum(out / "reference.txt")
    ref_at = {round(t, 6): T for t, T in zip(ref.timestamps, ref.poses)}
    assert len(traj.poses) == 47
    for t, T in zip(traj.timestamps, traj.poses):
        np.testing.assert_allclose(T, ref_at[round(t, 6)], atol=1e-4)
    # map 1's network sits in map 0's frame: its cube's centre moved by T_map0_map1 (frame 28's reference pose)
    for folder in [f for f in (out / "maps" / "1").iterdir() if f.is_dir()]:
        line = next(ln for ln in log.splitlines() if f"map 1: subspace {folder.name}, a" in ln)
        c1 = np.array([float(v) for v in line.split("centred at (")[1].split(")")[0].split(",")])
        cube = Cube.from_dict(_worker_state(folder))
        expected = ref_at[round(28 / 30.0, 6)] @ np.r_[c1, 1.0]
        np.testing.assert_allclose(cube.local_to_map(np.zeros((1, 3)))[0], expected[:3], atol=0.01)


# --------------------------------------------------------------------------------------------------
# SIGINT to the orchestrator alone (started with SIGINT ignored)
# --------------------------------------------------------------------------------------------------

def test_sigint_stops_everything_and_writes_the_run_folder(tmp_path_factory):
    out = tmp_path_factory.mktemp("app") / "run"
    env = _env(tmp_path_factory)
    proc = _start(["--dataset", "synthetic/small", "--viewer", "none", *FAST], out, env, ignore_sigint=True)
    assert _wait_for(lambda: any(r.startswith("mapper/") for r in _processes(out)), proc), proc.communicate()[1][-2000:]
    pids = set(_processes(out).values())
    t0 = time.monotonic()
    os.kill(proc.pid, signal.SIGINT)
    rc, stdout, stderr = _finish(proc)
    assert rc == 130, stderr[-2000:]
    assert "SIGINT received" in (out / "run.log").read_text()
    # stop (<= 10 s) plus the run folder's finishing; the log says when the stop ended
    assert time.monotonic() - t0 < 60
    for name in ("config.yaml", "metrics.json", "trajectory_online.txt", "trajectory.txt", "run.log"):
        assert (out / name).is_file(), name
    assert json.loads((out / "metrics.json").read_text())["run"]["interrupted"] is True
    _assert_nothing_left(out, pids | set(_processes(out).values()))


# --------------------------------------------------------------------------------------------------
# a critical process dies
# --------------------------------------------------------------------------------------------------

def test_dead_tracker_stops_the_run_with_a_one_line_error(tmp_path_factory):
    out = tmp_path_factory.mktemp("app") / "run"
    env = _env(tmp_path_factory)
    proc = _start(["--dataset", "synthetic/small", "--viewer", "none", *FAST], out, env)
    assert _wait_for(lambda: any(r.startswith("mapper/") for r in _processes(out)), proc), proc.communicate()[1][-2000:]
    pids = set(_processes(out).values())
    os.kill(_processes(out)["tracker"], signal.SIGKILL)
    rc, stdout, stderr = _finish(proc)
    assert rc == 2
    last = stderr.strip().splitlines()[-1]
    assert last.startswith("semslam-app: error: the tracker process died") and "Traceback" not in stderr
    assert (out / "metrics.json").is_file() and (out / "trajectory.txt").is_file()
    _assert_nothing_left(out, pids)


# --------------------------------------------------------------------------------------------------
# several subspaces (slow: generating the apartment takes minutes)
# --------------------------------------------------------------------------------------------------

@pytest.mark.slow
def test_apartment_slice_spans_several_subspaces(tmp_path_factory):
    out = tmp_path_factory.mktemp("app") / "run"
    env = _env(tmp_path_factory)
    proc = _start(["--dataset", "synthetic/apartment", "--viewer", "none", "--set", "dataset.stride=8",
                   "--max-frames", "60", *BUDGET, "--set", "tracking.gt.keyframe_every=4"], out, env)
    rc, stdout, stderr = _finish(proc)
    assert rc == 0, stderr[-3000:]
    workers = list((out / "maps" / "0").glob("*/checkpoint.pt"))
    assert len(workers) >= 2
    m = json.loads((out / "metrics.json").read_text())
    assert m["run"]["subspaces"] == len(workers)
    merged = trimesh.load(out / "mesh.ply", process=False, force="mesh")
    parts = [trimesh.load(p, process=False, force="mesh") for p in (out / "maps" / "0").glob("*/mesh.ply")]
    assert len([p for p in parts if len(p.faces)]) >= 2
    # one mesh in global coordinates, longer than one 5 m subspace, no larger than its clipped parts
    extent = merged.vertices.max(axis=0) - merged.vertices.min(axis=0)
    assert extent.max() > 5.0 and len(merged.faces) <= sum(len(p.faces) for p in parts)


def test_semslam_eval_scores_the_map_again_as_the_run_did(main_run, tmp_path):
    # `semslam-eval RUN --map`: the held-out and mesh blocks again from the run folder (the same
    # functions as the run's own final phase), without writing into the folder
    out = main_run["out"]
    assert main_run["rc"] == 0
    metrics = json.loads((out / "metrics.json").read_text())
    before = sorted(p.name for p in out.iterdir())
    dest = tmp_path / "eval.json"
    res = subprocess.run([sys.executable, "-m", "semslam_app.eval_cli", str(out), "--map", "--json", str(dest),
                          "--plot", str(tmp_path / "t.png")], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-2000:]
    again = json.loads(dest.read_text())
    assert again["heldout"]["frames"] == metrics["heldout"]["frames"]
    for key in ("depth_l1_cm", "psnr_db"):
        assert again["heldout"][key] == pytest.approx(metrics["heldout"][key], rel=1e-4), key
    assert again["mesh"]["completion_ratio"] == pytest.approx(metrics["mesh"]["completion_ratio"], rel=1e-4)
    # the seams: each network's mesh scored whole and as owned; one network owns all it meshed, so
    # merging adds nothing and all three accuracies are the merged mesh's of the mesh block
    seams = again["seams"]
    assert len(seams["subspaces"]) == metrics["run"]["subspaces"] == 1
    (sub,) = seams["subspaces"].values()
    for acc in (sub["whole"]["accuracy_cm"], sub["owned"]["accuracy_cm"], seams["merged_accuracy_cm"]):
        assert acc == pytest.approx(again["mesh"]["accuracy_cm"], rel=1e-4)
    assert seams["seam_cm"] == pytest.approx(0.0, abs=1e-4) and seams["margin_cm"] == pytest.approx(0.0, abs=1e-4)
    assert sorted(p.name for p in out.iterdir()) == before
