"""tools/map_offline.py end to end on the small synthetic scene (slow: generates the scene)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]



@pytest.mark.slow
def test_map_offline_writes_every_output(tmp_path, map_offline):
    tool = map_offline
    out = tmp_path / "run"
    rc = tool.main([
        "--dataset", "synthetic/small", "--minutes", "0.2", "--max-iterations", "20", "--output", str(out),
        "--eval-every", "25", "--grids", "1", "--mesh-voxel", "0.1", "--no-progress", "--labels", "inconsistent",
    ])
    assert rc == 0
    for name in ("mesh.ply", "mesh_semantic.ply", "checkpoint.pt", "metrics.json"):
        assert (out / name).is_file(), name
    assert list(out.glob("grid_*.png"))
    m = json.loads((out / "metrics.json").read_text())
    assert set(m) >= {"heldout", "map", "train", "mesh"}
    h = m["heldout"]
    # 60 frames, keyframes every 10th: 54 held out, every 25th of them evaluated
    assert h["frames"] == len(range(0, 54, 25))
    assert set(h) >= {"frames", "depth_l1_cm", "psnr_db", "ssim", "lpips", "semantic", "semantic_input_labels"}
    assert set(h["semantic"]) == {"total_accuracy", "class_accuracy", "miou", "fwiou"}
    assert set(m["mesh"]) == {"accuracy_cm", "completion_cm", "completion_ratio"}
    assert m["train"]["iterations"] == 20 and m["train"]["profile"] == "cpu"
    assert m["map"]["parameters"] > 0 and m["map"]["mb_on_disk"] > 0

    # the same map evaluated again from its checkpoint: nothing trained, the same figures
    again = tmp_path / "again"
    rc = tool.main([
        "--dataset", "synthetic/small", "--output", str(again), "--from-checkpoint", str(out / "checkpoint.pt"),
        "--eval-every", "25", "--grids", "0", "--mesh-voxel", "0.1", "--no-progress", "--labels", "inconsistent",
    ])
    assert rc == 0
    m2 = json.loads((again / "metrics.json").read_text())
    assert m2["train"]["iterations"] == 20 and m2["train"]["seconds"] == m["train"]["seconds"]
    assert m2["train"]["from_checkpoint"] == str(out / "checkpoint.pt")
    assert m2["heldout"]["depth_l1_cm"] == pytest.approx(m["heldout"]["depth_l1_cm"], rel=1e-3)
    assert m2["heldout"]["semantic"]["miou"] == pytest.approx(m["heldout"]["semantic"]["miou"], abs=0.5)
    # --eval-scale: the same map scored at half the resolution (the app's protocol is a quarter)
    half = tmp_path / "half"
    assert tool.main(["--dataset", "synthetic/small", "--output", str(half), "--from-checkpoint",
                      str(out / "checkpoint.pt"), "--eval-every", "25", "--grids", "0", "--mesh-voxel", "0.1",
                      "--no-progress", "--labels", "inconsistent", "--eval-scale", "0.5"]) == 0
    m3 = json.loads((half / "metrics.json").read_text())
    assert m3["heldout"]["resolution"] == [r // 2 for r in m["heldout"]["resolution"]]
    assert m3["run"]["eval_scale"] == 0.5 and m3["heldout"]["frames"] == h["frames"]
    # a checkpoint of another network size is a one-line error
    rc = tool.main(
        [
            "--dataset",
            "synthetic/small",
            "--output",
            str(tmp_path / "bad"),
            "--from-checkpoint",
            str(out / "checkpoint.pt"),
            "--mapping",
            "hash_log2_table_size=10",
            "--no-progress",
        ]
    )
    assert rc == 2


def test_map_offline_bad_input_is_one_line(tmp_path, capsys, map_offline):
    tool = map_offline
    rc = tool.main(["--dataset", "nosuch/scene", "--output", str(tmp_path / "x"), "--no-progress"])
    assert rc == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("map_offline: error: ") and len(err) == 1
    rc = tool.main(
        ["--dataset", "synthetic/small", "--output", str(tmp_path / "y"), "--mapping", "nokey=1", "--no-progress"]
    )
    assert rc == 2
    assert "unknown config key 'mapping.nokey'" in capsys.readouterr().err
    rc = tool.main(["--dataset", "synthetic/small", "--output", str(tmp_path / "z"), "--eval-scale", "1.5",
                    "--no-progress"])
    assert rc == 2
    assert "--eval-scale must be in (0, 1], got 1.5" in capsys.readouterr().err
