"""``semslam-app`` honours the ``semantics:`` section, end to end in a subprocess (CPU, stub tracker).

- ``semantics.labels=inconsistent``: the keyframes the mapper workers read hold the corrupted
  labels, not the dataset's. The observable: with ``transport.keyframe_ram_mb`` tiny, every
  keyframe spills to ``<run>/spill/kf<id>_semantic.npy``, the very files the workers read; they
  live until the tracker's teardown, so a watcher copies them while the run goes.
- ``folder:`` naming a missing folder: a one-line error before anything starts.
- a label id outside the palette: the run stops with a one-line error naming the id and the
  frame, exits non-zero and still writes its run folder.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
from pathlib import Path
from typing import Dict, List

import numpy as np
import pytest
import yaml

from semslam.config.schema import Config
from semslam.config.typed import from_dict
from semslam.data import open_dataset
from semslam.data.io import write_labels
from semslam_app.labels import run_label_source

RUN_TIMEOUT_S = 600
# tiny budgets: these runs check where the labels go, not the map
FEW = [
    "--dataset", "synthetic/small", "--device", "cpu", "--tracker", "gt", "--viewer", "none",
    "--set", "runtime.iterations_per_keyframe=5",
    "--set", "runtime.final_iterations=10",
    "--set", "runtime.worker_nice=0",
    "--set", "runtime.mesh_voxel=0.1",
    "--set", "runtime.heldout_max_frames=2",
    "--set", "mapping.rays_per_step=128",
    "--set", "keyframes.subspace_size=8",
    "--set", "tracking.gt.keyframe_every=5",
    "--set", "tracking.gt.keyframe_translation=0",
    "--set", "tracking.gt.keyframe_rotation_deg=0",
]


def _app(args: List[str], out: Path, **popen) -> subprocess.Popen:
    env = dict(os.environ, PYTHONUNBUFFERED="1")  # the per-session scene cache of tests/conftest.py
    return subprocess.Popen([sys.executable, "-m", "semslam_app.cli", "--output", str(out), *args],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
                            start_new_session=True, **popen)


def _finish(proc: subprocess.Popen) -> tuple:
    try:
        stdout, stderr = proc.communicate(timeout=RUN_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, 9)
        stdout, stderr = proc.communicate()
        pytest.fail(f"semslam-app did not finish in {RUN_TIMEOUT_S} s:\n{stderr[-3000:]}")
    return proc.returncode, stdout, stderr


def _watch_spill(folder: Path, proc: subprocess.Popen, got: Dict[int, np.ndarray]) -> threading.Thread:
    """Copy every ``kf<id>_semantic.npy`` into ``got`` (id -> labels) while ``proc`` runs (written
    by rename: a file seen is whole)."""

    def loop():
        while proc.poll() is None:
            for p in folder.glob("kf*_semantic.npy") if folder.is_dir() else []:
                kf = int(p.name[2:].split("_")[0])
                if kf not in got:
                    try:
                        got[kf] = np.load(p)
                    except (OSError, ValueError):
                        pass  # removed at teardown between glob and load
            threading.Event().wait(0.05)

    t = threading.Thread(target=loop, daemon=True)
    t.start()
    return t


def test_workers_train_on_the_inconsistent_labels(tmp_path):
    out = tmp_path / "run"
    proc = _app([*FEW, "--max-frames", "15", "--set", "semantics.labels=inconsistent",
                 "--set", "transport.keyframe_ram_mb=0.01"], out)
    got: Dict[int, np.ndarray] = {}
    watcher = _watch_spill(out / "spill", proc, got)
    rc, stdout, stderr = _finish(proc)
    watcher.join(5)
    assert rc == 0, stderr[-3000:]
    assert sorted(got) == [0, 5, 10], sorted(got)  # gt keyframe ids are frame indices
    ds = open_dataset("synthetic/small", max_frames=15)
    cfg = from_dict(Config, yaml.safe_load((out / "config.yaml").read_text()))
    corrupt = run_label_source(ds, cfg.semantics)
    for kf, stored in got.items():
        frame = ds[kf]
        assert np.array_equal(stored, corrupt.labels(frame)), f"keyframe {kf}: not the inconsistent labels"
        assert (stored != frame.semantic).mean() > 0.01, f"keyframe {kf}: the dataset's labels"
    # the workers read those keyframes: their checkpoints list them
    ckpt_ids = set()
    import torch

    for ck in (out / "maps").glob("*/*/checkpoint.pt"):
        ckpt_ids.update(torch.load(ck, map_location="cpu", weights_only=True)["keyframe_ids"])
    assert ckpt_ids == set(got)
    assert "frames carry the labels of inconsistent" in (out / "run.log").read_text()
    metrics = json.loads((out / "metrics.json").read_text())
    assert "heldout" in metrics  # scored against the dataset's labels, not dropped


def test_missing_label_folder_is_a_one_line_error_at_start(tmp_path):
    out = tmp_path / "run"
    missing = tmp_path / "no-such-labels"
    rc, stdout, stderr = _finish(_app([*FEW, "--set", f"semantics.labels=folder:{missing}"], out))
    assert rc == 2
    assert stderr.strip() == f"semslam-app: error: semantics.labels: label folder '{missing}' does not exist"
    assert not out.exists()  # nothing started


def test_label_id_outside_the_palette_stops_the_run(tmp_path):
    ds = open_dataset("synthetic/small", max_frames=6)
    labels = tmp_path / "labels"
    labels.mkdir()
    for i in range(len(ds)):
        lab = ds[i].semantic.copy()
        if i == 3:
            lab[:4, :4] = 200  # synthetic/small names 15 classes
        write_labels(labels / f"{i:06d}.png", lab)
    out = tmp_path / "run"
    rc, stdout, stderr = _finish(_app([*FEW, "--max-frames", "6", "--set", f"semantics.labels=folder:{labels}"], out))
    assert rc == 2, stderr[-3000:]
    line = "frame 3: label id 200 is outside the palette's ids 0..14; set semantics.num_classes to at least 201"
    assert f"source: error: {line}" in stderr and "Traceback" not in stderr
    assert stderr.strip().splitlines()[-1].startswith("semslam-app: error: ")
    assert line in (out / "run.log").read_text()
    assert (out / "config.yaml").is_file() and (out / "metrics.json").is_file()
