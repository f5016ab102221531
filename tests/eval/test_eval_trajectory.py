"""ATE/RPE against evo on the same TUM files, TUM round trip, association and alignment."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from semslam.errors import DatasetError
from semslam.eval.trajectory import (
    Trajectory,
    associate,
    ate,
    ate_per_map,
    map_ids_at,
    pooled_stats,
    read_tum,
    rpe,
    umeyama,
    write_tum,
)
from semslam.geometry import make_T

evo_sync = pytest.importorskip("evo.core.sync")
from evo.core import metrics  # noqa: E402
from evo.tools import file_interface  # noqa: E402


def _walk(n: int, seed: int, step: float = 0.01) -> Trajectory:
    """A smooth random camera path with timestamps at 30 Hz."""
    rng = np.random.default_rng(seed)
    pos = np.cumsum(rng.normal(0, step, (n, 3)), axis=0)
    rot = Rotation.from_rotvec(np.cumsum(rng.normal(0, 0.02, (n, 3)), axis=0)).as_matrix()
    return Trajectory(np.arange(n) / 30.0 + 100.0, np.stack([make_T(R, p) for R, p in zip(rot, pos)]))


def _noisy_estimate(ref: Trajectory, seed: int, scale: float = 1.0) -> Trajectory:
    """``ref`` in another frame (rigid + optional scale), with noise, a time jitter and dropped poses."""
    rng = np.random.default_rng(seed)
    G = make_T(Rotation.from_rotvec([0.3, -0.5, 1.1]).as_matrix(), [1.0, -2.0, 0.5])
    poses = []
    for T in ref.poses:
        N = make_T(Rotation.from_rotvec(rng.normal(0, 0.01, 3)).as_matrix(), rng.normal(0, 0.005, 3))
        P = G @ T @ N
        P[:3, 3] *= scale
        poses.append(P)
    keep = np.sort(rng.choice(len(ref), size=int(0.9 * len(ref)), replace=False))
    t = ref.timestamps + rng.uniform(-0.003, 0.003, len(ref))
    return Trajectory(t[keep], np.stack(poses)[keep])


@pytest.fixture
def tum_pair(tmp_path):
    ref = _walk(200, 0)
    est = _noisy_estimate(ref, 1)
    return write_tum(tmp_path / "ref.txt", ref), write_tum(tmp_path / "est.txt", est)


def _evo_pair(ref_path, est_path):
    r = file_interface.read_tum_trajectory_file(str(ref_path))
    e = file_interface.read_tum_trajectory_file(str(est_path))
    return evo_sync.associate_trajectories(r, e, max_diff=0.01)


@pytest.mark.parametrize("align", ["se3", "sim3"])
def test_ate_matches_evo(tum_pair, align):
    ref_path, est_path = tum_pair
    r, e = _evo_pair(ref_path, est_path)
    e.align(r, correct_scale=(align == "sim3"))
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((r, e))
    want = ape.get_all_statistics()

    got = ate(read_tum(ref_path), read_tum(est_path), align=align).stats
    assert got.n == len(r.timestamps)
    for key in ("rmse", "mean", "median", "std", "min", "max", "sse"):
        assert getattr(got, key) == pytest.approx(want[key], abs=1e-6), key
    assert 0.003 < got.rmse < 0.02  # the injected 5 mm noise, not the 2 m frame offset


@pytest.mark.parametrize("delta", [1, 5])
def test_rpe_matches_evo(tum_pair, delta):
    ref_path, est_path = tum_pair
    for relation, field in ((metrics.PoseRelation.translation_part, "translation"),
                            (metrics.PoseRelation.rotation_angle_deg, "rotation_deg")):
        r, e = _evo_pair(ref_path, est_path)
        m = metrics.RPE(relation, delta=delta, delta_unit=metrics.Unit.frames, all_pairs=False)
        m.process_data((r, e))
        want = m.get_all_statistics()
        got = getattr(rpe(read_tum(ref_path), read_tum(est_path), delta=delta), field)
        for key in ("rmse", "mean", "median", "max", "min"):
            assert getattr(got, key) == pytest.approx(want[key], abs=1e-6), (field, key)


def test_sim3_recovers_scale(tmp_path):
    ref = _walk(150, 2, step=0.05)
    est = _noisy_estimate(ref, 3, scale=0.37)
    res = ate(ref, est, align="sim3")
    assert res.alignment.scale == pytest.approx(1 / 0.37, rel=0.05)
    assert res.stats.rmse < 0.02
    assert ate(ref, est, align="se3").stats.rmse > 5 * res.stats.rmse


def test_tum_round_trip(tmp_path):
    traj = _walk(20, 4)
    back = read_tum(write_tum(tmp_path / "t.txt", traj))
    np.testing.assert_allclose(back.timestamps, traj.timestamps, atol=1e-6)
    np.testing.assert_allclose(back.poses, traj.poses, atol=1e-7)


def test_umeyama_exact():
    rng = np.random.default_rng(5)
    src = rng.normal(size=(50, 3))
    R = Rotation.from_rotvec([0.2, 0.4, -0.1]).as_matrix()
    dst = 2.5 * src @ R.T + [1, 2, 3]
    al = umeyama(src, dst, with_scale=True)
    np.testing.assert_allclose(al.R, R, atol=1e-10)
    assert al.scale == pytest.approx(2.5)
    np.testing.assert_allclose(al.t, [1, 2, 3], atol=1e-10)


def test_associate_nearest_within_max_diff():
    ref = np.array([0.0, 0.1, 0.2, 0.3])
    est = np.array([0.004, 0.105, 0.25, 0.299])
    ir, ie = associate(ref, est, max_diff=0.01)
    assert ir.tolist() == [0, 1, 3] and ie.tolist() == [0, 1, 3]


def test_bad_files(rejects):
    rejects(read_tum, DatasetError, "does not exist", name="missing.txt")
    rejects(read_tum, DatasetError, "line 1", "0 1 2 3\n", name="bad.txt")
    ref = _walk(10, 6)
    late = Trajectory(ref.timestamps + 50.0, ref.poses)
    with pytest.raises(DatasetError, match="no estimated pose matches"):
        ate(ref, late)


def _run_folder(tmp_path, two_maps: bool):
    ref = _walk(120, 7, step=0.02)
    est = _noisy_estimate(ref, 8)
    run = tmp_path / "run"
    run.mkdir()
    write_tum(run / "reference.txt", ref)
    if two_maps:
        # the second half is a new map in its own frame
        G = make_T(Rotation.from_rotvec([0, 0, 0.7]).as_matrix(), [3.0, 0, 0])
        half = len(est) // 2
        poses = est.poses.copy()
        poses[half:] = G @ poses[half:]
        est = Trajectory(est.timestamps, poses)
        lines = [f"{i} {t:.6f} {0 if i < half else 1} ok 0" for i, t in enumerate(est.timestamps)]
        (run / "frames.txt").write_text("\n".join(lines) + "\n")
    write_tum(run / "trajectory.txt", est)
    return run, ref, est


def test_semslam_eval_cli(tmp_path, capsys):
    from semslam_app.eval_cli import main

    run, ref, est = _run_folder(tmp_path, two_maps=False)
    assert main([str(run), "--json", str(tmp_path / "out.json")]) == 0
    out = capsys.readouterr().out
    assert "ATE rmse" in out and "frames" in out
    png = run / "trajectory.png"
    assert png.is_file() and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    import json

    rows = json.loads((tmp_path / "out.json").read_text())
    assert rows[0]["ate_rmse"] == pytest.approx(ate(ref, est).stats.rmse, abs=1e-9)


def test_semslam_eval_aligns_each_map(tmp_path, capsys):
    from semslam_app.eval_cli import evaluate_run

    run, ref, est = _run_folder(tmp_path, two_maps=True)
    rows, per_map = evaluate_run(run)
    assert [r.name for r in rows] == ["map 0", "map 1", "all maps"]
    assert all(r.ate.rmse < 0.02 for r in rows)  # each map aligned on its own
    # one alignment for both maps would see the 3 m jump
    assert ate(ref, est).stats.rmse > 0.3


def test_semslam_eval_errors(tmp_path, capsys):
    from semslam_app.eval_cli import main

    with pytest.raises(SystemExit) as e:
        main([str(tmp_path / "nope")])
    assert e.value.code == 2
    assert "semslam-eval: error: run folder" in capsys.readouterr().err
    (tmp_path / "r").mkdir()
    write_tum(tmp_path / "r" / "trajectory.txt", _walk(10, 1))
    with pytest.raises(SystemExit):
        main([str(tmp_path / "r")])
    assert "reference trajectory" in capsys.readouterr().err
    # --frames picks the views of --map's renders: alone, or not a list of indices, it is refused
    for bad in (["--frames", "4,9"], ["--map", "--frames", "4,x"], ["--map", "--frames", ","]):
        with pytest.raises(SystemExit) as e:
            main([str(tmp_path / "r"), *bad])
        assert e.value.code == 2
    err = capsys.readouterr().err
    assert "--frames needs --map" in err and "not a comma-separated list of frame indices: '4,x'" in err
    assert "names no frame" in err


def test_map_ids_at_nearest_frame_and_per_map_ate():
    ids = map_ids_at(np.array([0.0, 0.049, 0.051, 0.2, 9.0]), np.array([0.1, 0.0, 0.2]), np.array([1, 0, 2]))
    np.testing.assert_array_equal(ids, [0, 0, 1, 2, 2])
    assert map_ids_at(np.array([1.0, 2.0]), np.zeros(0), np.zeros(0)).tolist() == [0, 0]
    ref = _walk(60, 3)
    est = _noisy_estimate(ref, 4)
    maps = np.where(np.arange(len(est)) < 2, 5, 0)  # map 5 has two poses: too few to align
    per_map = ate_per_map(ref, est, maps)
    assert list(per_map) == [0]
    assert per_map[0].stats.rmse == pytest.approx(ate(ref, est.subset(np.arange(2, len(est)))).stats.rmse)
    assert pooled_stats(per_map).n == len(est) - 2
    # the alignment moves points as it moves the poses' positions
    al = per_map[0].alignment
    np.testing.assert_allclose(al.apply_points(est.positions[2:]), al.apply(est.poses[2:])[:, :3, 3], atol=1e-12)


def test_metrics_json_and_semslam_eval_give_the_same_ate(tmp_path):
    from types import SimpleNamespace

    from semslam.config.loader import load_config
    from semslam_app.eval_cli import evaluate_run
    from semslam_app.finalize import finalize_run

    run, ref, est = _run_folder(tmp_path, two_maps=True)
    rows, per_map = evaluate_run(run)
    result = SimpleNamespace(summaries={}, restarts=0, wall_s=1.0, interrupted=False, error=None)
    m = finalize_run(load_config(), run, result, log=lambda line: None, evaluate=False)
    pooled = rows[-1].ate
    assert rows[-1].name == "all maps" and m["ate"]["maps_aligned"] == len(per_map) == 2
    assert m["ate"]["rmse_cm"] == round(pooled.rmse * 100, 3) and m["ate"]["max_cm"] == round(pooled.max * 100, 3)
    assert m["ate"]["frames"] == pooled.n
