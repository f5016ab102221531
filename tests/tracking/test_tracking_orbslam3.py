"""The orbslam3 tracker with the real binding: end to end on a short synthetic sequence, bad input.

Tests that need ``orbslam3-python`` skip when it is absent; the missing-binding message is checked
without it.
"""

from __future__ import annotations

import sys
import time

import numpy as np
import pytest

from semslam.data.frame import RGBDFrame
from semslam.errors import ConfigError, DatasetError, SemslamError
from semslam.geometry import Intrinsics
from semslam.tracking.config import OrbSlam3Config
from semslam.tracking.orbslam3 import binding_available, check_depth_scale, import_binding
from semslam.tracking.settings import OrbSettings, settings_text

needs_binding = pytest.mark.skipif(not binding_available(), reason="orbslam3-python is not installed")

SMALL = Intrinsics(262.5, 262.5, 159.5, 119.5, 320, 240)


def test_missing_binding_says_how_to_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "orbslam3", None)  # makes `import orbslam3` fail
    with pytest.raises(SemslamError) as e:
        import_binding()
    msg = str(e.value)
    assert "pip install --no-deps orbslam3-python==2.0.0" in msg and "libgl1" in msg and "\n" not in msg


def test_missing_binding_no_fallback(monkeypatch, tmp_path):
    from semslam.tracking.orbslam3 import OrbSlam3Tracker

    monkeypatch.setitem(sys.modules, "orbslam3", None)
    with pytest.raises(SemslamError, match="orbslam3-python"):
        OrbSlam3Tracker(SMALL, OrbSlam3Config(), work_dir=tmp_path)


def test_loop_correction_policy():
    """``auto`` rejects ORB-SLAM3's loop corrections monocular and applies them with depth; the
    choice reaches the bookkeeping; ``reject`` without the announcements it hangs on is refused."""
    from semslam.tracking.orbslam3 import core_params

    assert core_params(OrbSlam3Config(monocular=True)).reject_loop_corrections
    assert not core_params(OrbSlam3Config()).reject_loop_corrections
    assert not core_params(OrbSlam3Config(monocular=True, loop_correction="apply")).reject_loop_corrections
    assert core_params(OrbSlam3Config(loop_correction="reject")).reject_loop_corrections
    assert not OrbSlam3Config(monocular=True, loop_signal="poses").rejects_loop_corrections
    with pytest.raises(ConfigError, match="reject needs loop_signal: log"):
        OrbSlam3Config(loop_correction="reject", loop_signal="poses")
    with pytest.raises(ConfigError, match="loop_correction must be auto, apply or reject"):
        OrbSlam3Config(loop_correction="undo")


def test_depth_scale_check():
    d = np.full((48, 64), 1500.0, np.float32)
    with pytest.raises(DatasetError, match="depth looks like millimetres"):
        check_depth_scale(d, 3)
    with pytest.raises(DatasetError, match="too small for metres"):
        check_depth_scale(d / 1e6, 3)
    check_depth_scale(d / 1000.0, 3)
    check_depth_scale(np.zeros((48, 64), np.float32), 0)  # no depth: nothing to judge


@needs_binding
def test_bad_vocabulary_path(tmp_path):
    from semslam.tracking.orbslam3 import OrbSlam3Tracker

    with pytest.raises(ConfigError, match="vocabulary file .*ORBvoc.txt' does not exist"):
        OrbSlam3Tracker(SMALL, OrbSlam3Config(vocabulary=str(tmp_path / "ORBvoc.txt")), work_dir=tmp_path)


@needs_binding
def test_settings_file_the_binding_would_reject(tmp_path):
    from semslam.tracking.orbslam3 import OrbSlam3Tracker

    bad = tmp_path / "mine.yaml"
    bad.write_text(settings_text(SMALL, OrbSettings()).replace("Camera1.fy: 262.5", "Camera1.fy: 262"))
    with pytest.raises(ConfigError, match="Camera1.fy must be a real number"):
        OrbSlam3Tracker(SMALL, OrbSlam3Config(settings_file=str(bad)), work_dir=tmp_path)
    wrong_size = tmp_path / "vga.yaml"
    wrong_size.write_text(settings_text(SMALL.scaled(2.0), OrbSettings()))
    with pytest.raises(ConfigError, match="640x480 images but the dataset's are 320x240"):
        OrbSlam3Tracker(SMALL, OrbSlam3Config(settings_file=str(wrong_size)), work_dir=tmp_path)


@needs_binding
def test_depth_in_millimetres_is_refused(tmp_path, room0_frames):
    from semslam.tracking.orbslam3 import OrbSlam3Tracker

    intr, frames = room0_frames
    f = frames[0]
    mm = RGBDFrame(0, 0.0, f.rgb, f.depth * 1000.0)
    with OrbSlam3Tracker(intr, OrbSlam3Config(), work_dir=tmp_path) as trk:
        with pytest.raises(DatasetError, match="depth looks like millimetres"):
            trk.track(mm)


def _track_all(intr, frames, tmp_path):
    from semslam.tracking.orbslam3 import OrbSlam3Tracker

    with OrbSlam3Tracker(intr, OrbSlam3Config(), work_dir=tmp_path) as trk:
        assert (tmp_path / "orbslam3_settings.yaml").is_file()
        outs = [trk.track(f) for f in frames]
        t0 = time.monotonic()
        settled = trk.finish()  # waits until ORB-SLAM3's poses stop moving (settle_s of quiet)
        assert 2.0 <= time.monotonic() - t0 < 30.0
        if settled is not None:  # a last local BA may land: pose updates, never a keyframe or a pose
            assert settled.T_world_cam is None and not settled.is_keyframe and not settled.events
            outs.append(settled)
        return outs, trk.trajectory(), trk.keyframe_poses()


def _check_run(frames, outs, traj, kfs, max_ate):
    from semslam.eval.trajectory import Trajectory, ate, from_tracker

    tracked = [o for o in outs if o.tracked]
    assert len(tracked) == len(frames)
    assert outs[0].is_keyframe and outs[0].keyframe_id == 0
    kf_ids = [o.keyframe_id for o in outs if o.is_keyframe]
    assert len(kf_ids) >= 3 and set(kf_ids) == set(kfs)
    assert all(o.T_world_cam.dtype == np.float64 and o.T_world_cam.shape == (4, 4) for o in tracked)
    assert not any(e for o in outs for e in o.events)  # one map, no loss
    assert len(traj) == len(tracked) and {m for _, _, m in traj} == {0}
    # ORB-SLAM3's world is the first camera
    np.testing.assert_allclose(traj[0][1], np.eye(4), atol=1e-5)
    ref = Trajectory(np.array([f.timestamp for f in frames]), np.stack([f.T_world_cam for f in frames]))
    res = ate(ref, from_tracker(traj))
    path = ref.path_length()
    assert res.stats.rmse < max_ate, (res.stats, path)
    return res


@needs_binding
def test_end_to_end_synthetic_room0(tmp_path, room0_frames):
    """30 frames (0.5 m) of the synthetic room. Measured 1.5 cm ATE; the Voronoi textures of the
    generator make ORB-SLAM3 jump by a centimetre or two now and then, hence the 5 cm bound."""
    intr, frames = room0_frames
    outs, traj, kfs = _track_all(intr, frames, tmp_path)
    _check_run(frames, outs, traj, kfs, max_ate=0.05)


_SEVEN_SCENES_RUN = """
import json, sys
import numpy as np
from semslam.data.registry import open_dataset
from semslam.eval.trajectory import Trajectory, ate, from_tracker
from semslam.tracking.config import OrbSlam3Config
from semslam.tracking.orbslam3 import OrbSlam3Tracker

seq = open_dataset(sys.argv[1], format="7scenes", max_frames=90)
frames = list(seq)
with OrbSlam3Tracker(seq.intrinsics, OrbSlam3Config(), work_dir=sys.argv[2]) as trk:
    outs = [trk.track(f) for f in frames]
    traj = trk.trajectory()
    kfs = trk.keyframe_poses()
ref = Trajectory(np.array([f.timestamp for f in frames]), seq.reference_poses())
print("RESULT " + json.dumps({
    "tracked": sum(o.tracked for o in outs), "frames": len(frames),
    "keyframes": sorted(o.keyframe_id for o in outs if o.is_keyframe), "kf_poses": sorted(kfs),
    "events": sum(len(o.events) for o in outs), "traj": len(traj), "ate": ate(ref, from_tracker(traj)).stats.rmse,
}))
"""


@needs_binding
def test_end_to_end_7scenes(tmp_path, redkitchen_dir):
    """90 real Kinect frames (7-Scenes redkitchen; measured about 0.8 cm ATE). In a child process:
    ORB-SLAM3 serves one camera per process, and this module's other tests use the synthetic one."""
    import json
    import subprocess

    proc = subprocess.run([sys.executable, "-c", _SEVEN_SCENES_RUN, str(redkitchen_dir), str(tmp_path)],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    res = json.loads(next(line for line in proc.stdout.splitlines() if line.startswith("RESULT "))[7:])
    assert res["tracked"] == res["frames"] == 90 == res["traj"]
    assert res["keyframes"][0] == 0 and len(res["keyframes"]) >= 5 and res["keyframes"] == res["kf_poses"]
    assert res["events"] == 0
    assert res["ate"] < 0.02, res["ate"]


@needs_binding
def test_one_camera_per_process(tmp_path, room0_frames):
    from semslam.tracking.orbslam3 import OrbSlam3Tracker

    intr, frames = room0_frames
    with OrbSlam3Tracker(intr, OrbSlam3Config(), work_dir=tmp_path) as trk:
        trk.track(frames[0])  # the process's camera is now room0's
    with pytest.raises(SemslamError, match="in a new process"):
        OrbSlam3Tracker(SMALL, OrbSlam3Config(), work_dir=tmp_path)


def test_stdout_tap_counts_and_passes_through(capfd):
    import os
    import time

    from semslam.tracking.orbslam3 import StdoutTap

    tap = StdoutTap()
    try:
        os.write(1, b"Loop closing thread says:\n*Loop detected\nsomething else\n*Merge detected\n")
        deadline = time.time() + 5
        n = 0
        while n < 2 and time.time() < deadline:
            n += tap.take()
            time.sleep(0.01)
    finally:
        tap.close()
    assert n == 2 and tap.take() == 0
    out = capfd.readouterr().out
    assert "*Loop detected\nsomething else\n" in out


_MONO_RUN = """
import json, sys
import numpy as np
from semslam.data.frame import RGBDFrame
from semslam.data.synthetic import SyntheticScene
from semslam.eval.trajectory import Trajectory, ate, from_tracker
from semslam.tracking.config import OrbSlam3Config
from semslam.tracking.orbslam3 import OrbSlam3Tracker

sc = SyntheticScene("room0")
poses = sc.poses()[:40]
frames = [RGBDFrame(i, i / 30.0, sc.render(T)["rgb"], np.zeros((480, 640), np.float32)) for i, T in enumerate(poses)]
with OrbSlam3Tracker(sc.intrinsics, OrbSlam3Config(monocular=True), work_dir=sys.argv[1]) as trk:
    outs = [trk.track(f) for f in frames]
    traj = trk.trajectory()
    first = next(o.frame_index for o in outs if o.tracked)
    res = {"tracked": sum(o.tracked for o in outs), "first": first, "localized": trk.localized,
           "not_localized": trk.not_localized, "traj": sorted(round(t * 30) for t, _, _ in traj)}
ref = Trajectory(np.array([f.timestamp for f in frames]), np.stack(poses))
a = ate(ref, from_tracker(traj), align="sim3")
res["ate"] = a.stats.rmse
early = np.round(a.timestamps * 30).astype(int) < first
res["early_max"] = float(a.errors[early].max())
res["tracked_max"] = float(a.errors[~early].max())
print("RESULT " + json.dumps(res))
"""


@needs_binding
def test_monocular_frames_before_the_first_map_are_localised_afterwards(tmp_path):
    """Monocular ORB-SLAM3 on 40 frames of synthetic/room0 tracks from its initialisation a few
    frames in; the frames before it get their pose by PnP against the first tracked frame's map
    points, so the trajectory has every frame, and those frames are as close to the reference as
    the tracked ones after a Sim(3) alignment. In a child process (one ORB-SLAM3 camera and sensor
    per process). Monocular ORB-SLAM3 over 40 frames is itself 0.9-1.7 cm off (RMSE, alone on 2
    cores) and more under load: the bounds leave it that room; a wrong PnP pose is decimetres off."""
    import json
    import subprocess

    proc = subprocess.run([sys.executable, "-c", _MONO_RUN, str(tmp_path)], capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    res = json.loads(next(line for line in proc.stdout.splitlines() if line.startswith("RESULT "))[7:])
    assert res["first"] > 0 and res["tracked"] == 40 - res["first"]
    assert res["localized"] == res["first"] and res["not_localized"] == 0
    assert res["traj"] == list(range(40))
    assert res["ate"] < 0.04, res
    assert res["early_max"] < max(0.03, 1.5 * res["tracked_max"]), res


@needs_binding
@pytest.mark.slow
def test_monocular_whole_room0_rejects_the_loop_correction(tmp_path):
    """The whole synthetic/room0 sequence monocular, paced as the app's lossless mode paces it
    (through ``tools/bench_tracking.py``): ORB-SLAM3 closes the loop where the orbit comes back, the
    default ``loop_correction: auto`` rejects its correction, and the trajectory holds every frame
    within 3 cm after Sim(3) alignment (``loop_correction=apply``: 2.6-28 cm in 5 recorded runs)."""
    import json
    import subprocess
    from pathlib import Path

    out = tmp_path / "bench.json"
    tool = Path(__file__).resolve().parents[2] / "tools" / "bench_tracking.py"
    proc = subprocess.run([sys.executable, str(tool), "--dataset", "synthetic/room0", "--monocular", "--no-app",
                           "--pace-s", "0.1", "--json", str(out)],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    run = json.loads(out.read_text())["runs"][0]
    assert run["loop_closures"] >= 1 and run["maps"] == 1, run
    assert run["trajectory_frames"] == run["frames"] == 300, run
    assert run["ate_rmse_m"] < 0.03, run
