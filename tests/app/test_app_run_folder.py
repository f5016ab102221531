"""The run folder is never shared by accident (--resume, --overwrite, unique default names) and a
failed write is one line naming the path, with no temporary file left (faults injected into the
writers here; a real full tmpfs where this machine lets us mount one)."""

from __future__ import annotations

import errno
import os
import subprocess
import sys
from pathlib import Path

import pytest

from semslam.config.loader import save_config
from semslam.errors import SemslamError
from semslam.writes import WriteError
from semslam_app import cli, runfolder
from semslam_app.cli import build_parser, first_difference, prepare_run_folder, resolve


def _cfg(*argv):
    return resolve(build_parser().parse_args(["--dataset", "synthetic/small", *argv]))


def _a_run(folder: Path, cfg) -> Path:
    """A folder holding a (finished) run of ``cfg``."""
    folder.mkdir(parents=True)
    save_config(cfg, folder / runfolder.CONFIG)
    (folder / runfolder.RUN_LOG).write_text("12:00:00 run finished\n")
    ck = runfolder.subspace_dir(folder, 0, "0_0_0")
    ck.mkdir(parents=True)
    (ck / runfolder.CHECKPOINT).write_bytes(b"weights")
    return folder


def test_output_holding_a_run_is_refused(tmp_path):
    cfg = _cfg()
    out = _a_run(tmp_path / "run", cfg)
    with pytest.raises(SemslamError, match=r"holds a run; give --resume to continue it or --overwrite to replace it"):
        prepare_run_folder(str(out), cfg)
    # an empty or new folder is fine
    (tmp_path / "empty").mkdir()
    assert prepare_run_folder(str(tmp_path / "empty"), cfg) == (tmp_path / "empty", False)
    assert prepare_run_folder(str(tmp_path / "new" / "run"), cfg) == (tmp_path / "new" / "run", False)
    assert (tmp_path / "new" / "run").is_dir()


def test_resume_checks_the_dataset_and_config(tmp_path):
    cfg = _cfg()
    out = _a_run(tmp_path / "run", cfg)
    assert prepare_run_folder(str(out), cfg, resume=True) == (out, True)
    assert (runfolder.subspace_dir(out, 0, "0_0_0") / runfolder.CHECKPOINT).is_file()  # what resumes
    with pytest.raises(
        SemslamError, match=r"--resume: the run in .* has dataset.spec='synthetic/small', this one 'synthetic/room0'"
    ):
        prepare_run_folder(str(out), resolve(build_parser().parse_args([])), resume=True)
    with pytest.raises(SemslamError, match=r"has mapping.rays_per_step=.*this one 333"):
        prepare_run_folder(str(out), _cfg("--set", "mapping.rays_per_step=333"), resume=True)
    (tmp_path / "none").mkdir()
    with pytest.raises(SemslamError, match="--resume: .* holds no run"):
        prepare_run_folder(str(tmp_path / "none"), cfg, resume=True)


def test_overwrite_removes_the_run_and_only_the_run(tmp_path):
    cfg = _cfg()
    out = _a_run(tmp_path / "run", cfg)
    (out / "notes.txt").write_text("mine")
    (out / ".metrics.json.123.tmp").write_text("{")
    assert prepare_run_folder(str(out), cfg, overwrite=True) == (out, False)
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt"]


def test_first_difference():
    assert first_difference({"a": {"b": 1, "c": [1, 2]}}, {"a": {"b": 1, "c": [1, 2]}}) is None
    assert first_difference({"a": {"b": 1}}, {"a": {"b": 2}}) == ("a.b", 1, 2)
    assert first_difference({"a": {}}, {"a": {"n": 1}}) == ("a.n", "<absent>", 1)


def test_default_run_folders_started_in_the_same_second_differ(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(cli.time, "strftime", lambda fmt: "20250101-120000")
    cfg = _cfg()
    first, _ = prepare_run_folder(None, cfg)
    second, _ = prepare_run_folder(None, cfg)
    third = runfolder.create_unique(Path("runs") / "synthetic-small-20250101-120000")
    assert [first, second, third] == [Path("runs/synthetic-small-20250101-120000"),
                                      Path("runs/synthetic-small-20250101-120000-2"),
                                      Path("runs/synthetic-small-20250101-120000-3")]
    assert all(p.is_dir() for p in (first, second, third))
    with pytest.raises(SemslamError, match="--resume needs --output"):
        prepare_run_folder(None, cfg, resume=True)


def test_unwritable_output_is_one_line_naming_it():
    with pytest.raises(WriteError) as e:
        prepare_run_folder("/proc/semslam-run", _cfg())
    assert str(e.value).startswith("cannot write /proc/semslam-run: ") and "\n" not in str(e.value)


def test_cli_refuses_a_run_folder_in_one_line(tmp_path):
    out = _a_run(tmp_path / "run", _cfg())
    for args, fragment in ((["--output", str(out)], "holds a run"),
                           (["--output", "/proc/semslam-run"], "cannot write /proc/semslam-run")):
        res = subprocess.run([sys.executable, "-m", "semslam_app", "--dataset", "synthetic/small", "--tracker", "gt",
                              "--viewer", "none", *args], capture_output=True, text=True, timeout=300)
        assert res.returncode == 2 and "Traceback" not in res.stderr, res.stderr[-2000:]
        last = res.stderr.strip().splitlines()[-1]
        assert last.startswith("semslam-app: error: ") and fragment in last, last
    assert (out / runfolder.RUN_LOG).read_text() == "12:00:00 run finished\n"  # untouched


# --------------------------------------------------------------------------------------------------
# failed writes, injected
# --------------------------------------------------------------------------------------------------

def _no_space(*args, **kwargs):
    raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))


def test_atomic_write_failure_names_the_file_and_keeps_the_old_content(tmp_path, monkeypatch):
    target = tmp_path / "processes.json"
    runfolder.write_json_atomic(target, {"tracker": 1})
    monkeypatch.setattr(runfolder.os, "fsync", _no_space)
    with pytest.raises(WriteError, match=rf"^cannot write {target}: No space left on device$"):
        runfolder.write_json_atomic(target, {"tracker": 2})
    assert target.read_text().strip().endswith("}") and '"tracker": 1' in target.read_text()
    assert runfolder.remove_temporary(tmp_path) == []  # the writer removed its own


def test_run_log_keeps_echoing_and_reports_its_failure(tmp_path):
    echoed = []
    log = runfolder.RunLog(tmp_path / "run.log", echo=echoed.append)
    log("first")

    class Full:
        closed = False

        def write(self, text):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

        def flush(self):
            pass

        def close(self):
            self.closed = True

    log._f.close()
    log._f = Full()
    log("second")
    log("third")
    assert echoed == ["first", "second", "third"]
    assert str(log.write_error) == f"cannot write {tmp_path / 'run.log'}: No space left on device"
    log.close()


def test_a_node_that_cannot_write_exits_with_its_own_status():
    from semslam.ipc.config import TransportConfig
    from semslam.ipc.endpoints import Endpoints
    from semslam.ipc.node import EXIT_WRITE_FAILED, Node, run_node

    class Writer(Node):
        def step(self):
            raise WriteError("/runs/x/trajectory_online.txt", "No space left on device")

    ep = Endpoints.create(TransportConfig())
    try:
        node = Writer("tracker", ep, TransportConfig())
        node.install_signal_handlers = lambda: None  # in the test process: keep pytest's handlers
        assert run_node(node) == EXIT_WRITE_FAILED
    finally:
        ep.cleanup()


# --------------------------------------------------------------------------------------------------
# a real full disk and a read-only one (tmpfs; needs the right to mount)
# --------------------------------------------------------------------------------------------------

@pytest.fixture
def small_disk(tmp_path):
    """A 2 MB tmpfs, unmounted afterwards; skips where mounting is not allowed."""
    disk = tmp_path / "disk"
    disk.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=2m", "tmpfs", str(disk)], capture_output=True).returncode:
        pytest.skip("cannot mount a tmpfs here")
    try:
        yield disk
    finally:
        subprocess.run(["umount", "-l", str(disk)], capture_output=True)


def test_full_and_read_only_disks_are_named(small_disk):
    from semslam.mapping.checkpoint import CheckpointWriteError, save_checkpoint

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "mapping"))
    from test_mapping_checkpoint import trained_mapper  # the checkpoint tests' small trained mapper

    (small_disk / "ballast").write_bytes(b"\0" * (2 * 2**20 - 8192))
    big = "x" * 200_000
    with pytest.raises(WriteError, match=rf"cannot write {small_disk}/frames.json: No space left on device"):
        runfolder.write_json_atomic(small_disk / "frames.json", big)
    # torch.save's own failure (a RuntimeError that names no cause) is named as what it is
    ck = small_disk / "maps" / "0" / "0_0_0" / "checkpoint.pt"
    with pytest.raises(CheckpointWriteError, match=rf"cannot write {ck}: No space left on device"):
        save_checkpoint(trained_mapper(hash_log2_table_size=14), ck)
    assert runfolder.remove_temporary(small_disk) == []
    (small_disk / "ballast").unlink()
    subprocess.run(["mount", "-o", "remount,ro", str(small_disk)], check=True)
    with pytest.raises(WriteError, match=rf"cannot write {small_disk}/run: Read-only file system"):
        prepare_run_folder(str(small_disk / "run"), _cfg())


def _layout_names():
    return {v for k, v in vars(runfolder).items() if k.isupper() and isinstance(v, str)}


def test_run_folder_names_are_spelled_only_in_runfolder():
    import ast

    app = Path(runfolder.__file__).parent
    names = _layout_names()
    assert {"worker.json", "config.yaml", "trajectory.txt", "maps"} <= names
    spelled = []
    for path in sorted(app.glob("*.py")):
        if path.name == "runfolder.py":
            continue
        tree = ast.parse(path.read_text())
        # a folder name counts where it is joined onto a path ("maps" is also a metrics key)
        joined = {id(n.right) for n in ast.walk(tree) if isinstance(n, ast.BinOp) and isinstance(n.op, ast.Div)}
        for node in ast.walk(tree):
            if isinstance(node, ast.Constant) and node.value in names and ("." in node.value or id(node) in joined):
                spelled.append(f"{path.name}:{node.lineno}: {node.value!r}")
    assert not spelled, "use the runfolder constants: " + ", ".join(spelled)


def test_worker_state_is_the_file_the_workers_write_and_the_final_phase_reads(tmp_path):
    from semslam.keyframes.cube import Cube
    from semslam_app import mapper_node
    from semslam_app.finalize import map_cubes

    # the workers write it through runfolder (no name of their own)
    assert not hasattr(mapper_node, "STATE_FILE") and "runfolder.WORKER_STATE" in Path(mapper_node.__file__).read_text()
    cube = Cube(key=(0, 0, 0), center=(1.0, 0.0, 0.0), size=2.0, margin=0.1)
    folder = runfolder.subspace_dir(tmp_path, 0, "0_0_0")
    folder.mkdir(parents=True)
    runfolder.write_json_atomic(folder / runfolder.WORKER_STATE, cube.to_dict())
    lines = []
    found = map_cubes(tmp_path, lines.append)
    assert [c.to_dict() for c, _ in found[0]] == [cube.to_dict()] and found[0][0][1] == folder and not lines
    assert runfolder.map_dir(tmp_path, 0) == folder.parent == tmp_path / runfolder.MAPS / "0"
