"""tools/experiments.py: the tables' runs on a tiny scene, resume, the report, the keyframe replay.

The offline rows run ``tools/map_offline.py`` for real (in-process) on 8 frames of
``synthetic/small`` with a few iterations and few samples per ray. The app rows copy a recorded
``semslam-app`` run folder (``data/app_small_gt``: a real run, ``synthetic/small --tracker gt
--max-frames 8``): a real app run takes minutes here, and the app is tested by tests/app and
tests/integration; what is tested here is what the runner and the report do with its folder.
"""

from __future__ import annotations

import importlib.util
import json
import re
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "tools"))

from paperexp import report, runner, tables  # noqa: E402
from paperexp.results import KEYS  # noqa: E402
from paperexp.tables import Budget, build_tables  # noqa: E402

RECORDED = Path(__file__).parent / "data" / "app_small_gt"
TINY_MAPPING = ("render_coarse_samples=4", "render_fine_samples=2", "init_iters=5", "n_coarse=4", "n_importance=2",
                "rays_per_step=64")
TINY = Budget("tiny", max_frames=8, app_args=(), offline_iterations=2, offline_minutes=1.0, holdout_every=4,
              eval_every=2, tracker="gt",
              offline_args=("--mesh-voxel", "0.25", "--keyframe-every", "2",
                            *[a for kv in TINY_MAPPING for a in ("--mapping", kv)]))



class Executor:
    """Runs offline rows in-process, copies the recorded run for app rows; keeps every argv."""

    def __init__(self, tool) -> None:
        self.tool = tool
        self.calls = []

    def __call__(self, argv, log):
        self.calls.append(argv)
        out = Path(argv[argv.index("--output") + 1])
        log.write_text("$ " + " ".join(argv) + "\n")
        if "semslam_app" in argv:
            shutil.copytree(RECORDED, out)
            return 0
        assert argv[1].endswith("map_offline.py")
        return self.tool.main(argv[2:])


@pytest.fixture(scope="module")
def suite(tmp_path_factory, map_offline):
    out = tmp_path_factory.mktemp("experiments")
    ts = build_tables("synthetic/small", TINY)
    ex = Executor(map_offline)
    for t in ts:
        runner.run_table(t, out, ex, runner.Progress(TINY, stream=open("/dev/null", "w")))
    return ts, out, ex


def by_name(ts):
    return {t.name: t for t in ts}


def test_tables_are_the_issues():
    ts = by_name(build_tables("synthetic/room0", tables.QUICK))
    assert tuple(ts) == tables.TABLE_NAMES
    assert [r.x for r in ts["sparsity"].rows] == [0, 10, 30, 50, 70]
    assert [r.label for r in ts["trials"].rows] == [f"seed {s}" for s in range(5)]
    slam = ts["tracking"].rows[0].run
    # one SLAM run is the tracking row, the 0 % sparsity row and the first trial
    assert ts["sparsity"].rows[0].run is slam and ts["trials"].rows[0].run is slam
    assert len({r.run.key for r in ts["sparsity"].rows}) == 5 and len({r.run.key for r in ts["trials"].rows}) == 5
    poses = ts["poses"].rows
    assert poses[0].run.needs is slam and poses[1].run.needs is slam
    assert "--keyframe-poses" in poses[1].run.args and "--keyframe-poses" not in poses[0].run.args
    # the same keyframes and the same iterations on both sides of a comparison
    strip = lambda run: [a for a in run.args if a not in ("--keyframe-poses", "file")]  # noqa: E731
    assert strip(poses[0].run) == strip(poses[1].run)
    assert "orbslam3" in slam.args and "--max-frames" in slam.args
    assert ts["sparsity"].rows[4].run.args[-1] == "dataset.depth_sparsity=0.7"
    argv = poses[1].run.argv(Path("/x"), "py")
    assert argv[argv.index("--output") + 1].startswith("/x/runs/offline-orbslam3-poses-")
    assert f"/x/runs/{slam.key}/keyframes.txt" in argv
    full = by_name(build_tables("synthetic/room0", tables.FULL))
    assert "--max-frames" not in full["tracking"].rows[0].run.args
    # the quick app rows score fewer held-out views, and the mapping table's note says how many
    n = tables.QUICK.app_heldout_frames
    assert f"runtime.heldout_max_frames={n}" in slam.args and f"at most {n})" in ts["mapping"].note
    assert not any("heldout_max_frames" in a for a in full["tracking"].rows[0].run.args)
    assert "at most 10)" in full["mapping"].note
    with pytest.raises(ValueError, match="unknown table 'nosuch'"):
        tables.select(list(ts.values()), ["tracking", "nosuch"])


def test_every_table_row_runs_on_a_tiny_scene(suite):
    ts, out, ex = suite
    for t in ts:
        for row in t.rows:
            res = runner.load_result(row.run, out)
            assert res is not None, (t.name, row.label, runner.failed_path(row.run, out))
            assert row.run.folder(out).is_dir()
            assert set(res["values"]) == set(KEYS)
            for key, v in res["values"].items():
                assert v is not None or res["why"].get(key), (t.name, row.label, key)
            assert res["command"] == row.run.display(out)
    t = by_name(ts)
    slam = runner.load_result(t["tracking"].rows[0].run, out)["values"]
    assert slam["frames"] == 8 and slam["keyframes"] == 4
    assert slam["kf_ate_rmse_cm"] == pytest.approx(0.0, abs=1e-6)  # the gt tracker replays the reference
    mapped = runner.load_result(t["mapping"].rows[0].run, out)
    assert mapped["values"]["resolution"] == "320x240" and mapped["values"]["iterations"] == 2
    assert mapped["class_iou"] and all(0 <= v <= 100 for v in mapped["class_iou"].values())
    assert Path(mapped["figures"]["views"]).is_file()
    kf, allf = (runner.load_result(r.run, out)["values"] for r in t["semantics"].rows)
    # 8 frames, 3 and 7 held out: the recorded run's keyframes 0, 2, 4, 6 against all six others
    assert (kf["keyframes"], allf["keyframes"]) == (4, 6)
    m_kf = json.loads((t["semantics"].rows[0].run.folder(out) / "metrics.json").read_text())
    m_all = json.loads((t["semantics"].rows[1].run.folder(out) / "metrics.json").read_text())
    assert m_kf["run"]["heldout_indices"] == m_all["run"]["heldout_indices"] == [3]
    l2, robust = (json.loads((r.run.folder(out) / "metrics.json").read_text()) for r in t["labels"].rows)
    assert l2["run"]["mapping"]["semantic_loss"] == "l2" and robust["run"]["mapping"]["semantic_loss"] == "robust"
    # the robust loss starts within the budget (after its L2 warm start), or the two rows are one run
    assert robust["run"]["mapping"]["semantic_robust_after"] < mapped["values"]["iterations"]
    assert runner.load_result(t["labels"].rows[0].run, out)["values"]["input_miou"] < 100.0
    rgb, rgbsem = (json.loads((r.run.folder(out) / "metrics.json").read_text()) for r in t["rgbonly"].rows[1:])
    assert not rgb["run"]["mapping"]["use_depth"] and rgb["run"]["mapping"]["w_semantic"] == 0
    assert not rgbsem["run"]["mapping"]["use_depth"] and rgbsem["run"]["mapping"]["w_semantic"] > 0
    assert rgb["heldout"]["depth_aligned"] == "scale" and l2["heldout"]["depth_aligned"] == "none"
    rgb_res = runner.load_result(t["rgbonly"].rows[1].run, out)
    assert rgb_res["values"]["depth_scale"] is not None or "no surface" in rgb_res["why"]["depth_scale"]
    mem = runner.load_result(t["memory"].rows[0].run, out)["values"]
    assert mem["parameters"] > 0 and mem["mb_on_disk"] > 0
    # each distinct run ran once, the needed SLAM run first
    outs = [c[c.index("--output") + 1] for c in ex.calls]
    assert len(outs) == len(set(outs)) == len({r.key for tb in ts for r in tb.runs()})
    assert "semslam_app" in ex.calls[0]


def test_a_finished_run_is_not_run_again(suite):
    ts, out, ex = suite

    def refuse(argv, log):
        raise AssertionError(f"ran again: {argv}")

    for t in ts:
        got = runner.run_table(t, out, refuse, runner.Progress(TINY, stream=open("/dev/null", "w")))
        assert all(v is not None for v in got.values())


def test_a_run_cut_off_is_run_afresh_and_a_failure_is_recorded(tmp_path, map_offline):
    t = by_name(build_tables("synthetic/small", TINY))["tracking"]
    run = t.rows[0].run
    run.folder(tmp_path).mkdir(parents=True)
    (run.folder(tmp_path) / "half-written").write_text("x")  # a run killed midway: no figures recorded
    md = report.to_markdown(report.table_blocks(t, tmp_path))
    assert "not run (cut off before it finished: run the table again to run it afresh)" in md

    def fails(argv, log):
        log.write_text("starting\nsemslam-app: error: boom\n")
        return 2

    progress = runner.Progress(TINY, stream=open("/dev/null", "w"))
    assert runner.run_table(t, tmp_path, fails, progress) == {run.key: None}
    assert runner.failed_path(run, tmp_path).read_text().strip() == "exit status 2: semslam-app: error: boom"
    assert not (run.folder(tmp_path) / "half-written").exists()
    md = report.to_markdown(report.table_blocks(t, tmp_path))
    assert "not run (failed: exit status 2: semslam-app: error: boom)" in md
    ex = Executor(map_offline)
    runner.run_table(t, tmp_path, ex, progress)
    assert len(ex.calls) == 1 and runner.load_result(run, tmp_path) is not None
    assert not runner.failed_path(run, tmp_path).exists()


def _cells(md: str):
    for line in md.splitlines():
        if line.startswith("| ") and not line.startswith("| row") and not line.startswith("| bar"):
            yield [c.strip() for c in re.split(r"(?<!\\)\|", line)[1:-1]]


FILLED = re.compile(r"^(-?\d+(\.\d+)?( ± \d+(\.\d+)?)?|\d+x\d+|n/a \(.+\)|not run \(.+\)|not found|"
                    r"(not )?met: .+|not measured \(.+\))$")


def test_report_on_recorded_results(suite):
    ts, out, _ = suite
    md_path, html_path = report.build_report(ts, out, ["tiny test suite"])
    md, page = md_path.read_text(), html_path.read_text()
    cells = [c for row in _cells(md) for c in row[1:]]
    assert cells and all(FILLED.match(c) for c in cells), [c for c in cells if not FILLED.match(c)]
    assert "n/a (no LPIPS weights on this machine)" in md
    assert "70 %: paper (Replica)" in md and "0.560" in md
    for name in ("sparsity.png", "class_iou.png", "trajectory.png", "views.png"):
        png = out / report.FIGURES / name
        assert png.is_file() and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 5000
        assert f"](figures/{name})" in md
    assert page.count('src="data:image/png;base64,') == 4
    for t in ts:
        for r in t.rows:
            assert r.run.display(out) in md
    assert "<table>" in page and page.count("<table>") == len(ts) + 1  # and the bars


def test_report_without_runs_says_why_in_every_cell(tmp_path):
    ts = build_tables("synthetic/small", TINY)
    md_path, html_path = report.build_report(ts, tmp_path)
    md = md_path.read_text()
    cells = [c for row in _cells(md) for c in row[1:]]
    ours = [c for c in cells if not c.startswith("not found") and not re.match(r"^\d", c)]
    assert ours and all(c.startswith(("not run (the table was not run", "n/a (0 run(s)", "not measured"))
                        for c in ours), set(ours)
    assert "not made" in md and "data:image/png" not in html_path.read_text()


def test_progress_line_says_the_row_and_the_time_left():
    t = by_name(build_tables("synthetic/small", TINY))["sparsity"]
    lines = []
    p = runner.Progress(TINY, stream=None)
    p.show = lines.append
    runs = t.runs()
    want = "[experiments] sparsity: run 3/5 (30 %); about 15 min left in this table"  # 3 app runs, 5 min each
    assert p.line(t, "30 %", 3, 5, runs[2:]) == want
    p.done("app", 120.0)
    assert p.line(t, "30 %", 3, 5, runs[2:]).endswith("about 6 min left in this table")


def test_experiments_cli_bad_table_is_one_line(capsys):
    spec = importlib.util.spec_from_file_location("experiments", REPO / "tools" / "experiments.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    with pytest.raises(SystemExit) as e:
        mod.main(["nosuch", "--output", "/nonexistent-unused"])
    assert e.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["experiments: error: unknown table 'nosuch' (known: " + ", ".join(tables.TABLE_NAMES) + ")"]


def test_keyframes_replay_into_the_mapper(tmp_path, map_offline):
    """A run's keyframes.txt drives the offline mapper: the frames at its timestamps are the keyframes
    (held-out ones dropped), at their reference poses or at the file's poses aligned to them."""
    from semslam.data.registry import open_dataset
    from semslam.eval.trajectory import Trajectory, write_tum
    from semslam.geometry import se3
    from semslam.mapping.checkpoint import load_checkpoint

    tool = map_offline
    ds = open_dataset("synthetic/small", max_frames=8)
    idx = [0, 1, 3, 5, 6]
    frames = [ds[i] for i in idx]
    # the file's poses in another frame (a SLAM map's): a rigid motion of the reference, plus 5 mm noise on one
    q = np.array([0.1, -0.3, 0.2, 0.9])
    G = se3.make_T(se3.quat_to_rot(q / np.linalg.norm(q)), np.array([0.5, -1.0, 2.0]))
    poses = np.stack([np.linalg.inv(G) @ f.T_world_cam for f in frames])
    poses[2, 0, 3] += 0.005
    kf_file = tmp_path / "keyframes.txt"
    write_tum(kf_file, Trajectory(np.array([f.timestamp for f in frames]), poses))

    got, file_poses = tool.read_keyframe_file(str(kf_file), np.array([ds[i].timestamp for i in range(len(ds))]))
    assert got == idx and np.allclose(file_poses, poses)
    moved, res = tool.aligned_to_reference(file_poses, np.stack([f.T_world_cam for f in frames]))
    assert res["poses"] == 5 and 0.05 < res["ate_rmse_cm"] < 0.5
    assert np.allclose(moved[[0, 1, 3, 4], :3, 3], np.stack([f.T_world_cam for f in frames])[[0, 1, 3, 4], :3, 3],
                       atol=0.003)
    assert tool.split_frames(8, 2, 1, holdout_every=4, keyframe_ids=idx) == ([0, 1, 5, 6], [3, 7])

    args = ["--dataset", "synthetic/small", "--max-frames", "8", "--holdout-every", "4", "--eval-every", "1",
            "--max-iterations", "2", "--grids", "0", "--no-progress", "--mesh-voxel", "0.25",
            "--keyframes", str(kf_file), "--keyframe-poses", "file"]
    for kv in TINY_MAPPING:
        args += ["--mapping", kv]
    assert tool.main(args + ["--output", str(tmp_path / "run")]) == 0
    m = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert m["keyframes"]["indices"] == [0, 1, 5, 6] and m["keyframes"]["dropped_held_out"] == 1
    assert m["keyframes"]["poses"] == "file" and m["keyframes"]["alignment"]["poses"] == 4
    assert m["train"]["keyframes"] == 4 and m["run"]["heldout_indices"] == [3, 7]
    ck = load_checkpoint(tmp_path / "run" / "checkpoint.pt")
    held = np.stack([ck.keyframe_poses[i] for i in (0, 1, 5, 6)])
    # the mapper got the file's poses moved into the reference frame, not the reference poses themselves
    ref = np.stack([ds[i].T_world_cam for i in (0, 1, 5, 6)])
    assert np.abs(held[:, :3, 3] - ref[:, :3, 3]).max() < 0.01
    assert not np.allclose(held, poses[[0, 1, 3, 4]])

    bad = tmp_path / "none.txt"
    write_tum(bad, Trajectory(np.array([100.0, 101.0, 102.0]), poses[:3]))
    assert tool.main(args[:-4] + ["--keyframes", str(bad), "--output", str(tmp_path / "bad")]) == 2


@pytest.mark.parametrize("name", sorted(tables.BUDGETS))
def test_the_robust_label_row_turns_robust_within_its_budget(name):
    """The robust loss begins after an L2 warm start (``mapping.semantic_robust_after``): a row whose
    warm start outlasts its iterations is an L2 run under another name."""
    budget = tables.BUDGETS[name]
    row = {t.name: t for t in build_tables("synthetic/room0", budget, [])}["labels"].rows[1]
    after = [int(a.split("=")[1]) for a in row.run.args if a.startswith("semantic_robust_after=")]
    assert "semantic_loss=robust" in row.run.args and len(after) == 1
    assert 0 < after[0] < budget.offline_iterations
