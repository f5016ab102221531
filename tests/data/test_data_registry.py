"""open_dataset: folder + format, name/scene resolution under the data root, and its errors."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from semslam.data import get_loader, known_formats, open_dataset
from semslam.data.azure import AzureSequence
from semslam.data.io import write_depth, write_rgb
from semslam.data.scannet import ScanNetSequence
from semslam.data.sevenscenes import SevenScenesSequence
from semslam.data.tum import TUMSequence
from semslam.errors import DatasetError

W, H = 8, 6
EYE = "1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n"


def make_7scenes(folder: Path, n: int = 2) -> Path:
    folder.mkdir(parents=True)
    for k in range(n):
        write_rgb(folder / f"frame-{k:06d}.color.png", np.full((H, W, 3), k, np.uint8))
        cv2.imwrite(str(folder / f"frame-{k:06d}.depth.png"), np.full((H, W), 1000 + k, np.uint16))
        (folder / f"frame-{k:06d}.pose.txt").write_text(EYE)
    return folder


def write_frame(color: Path, depth: Path, depth_scale: float, color_scale: int = 1) -> None:
    """One frame: black colour ``color_scale`` times the depth's H x W, and 1 m depth stored as raw =
    metres * ``depth_scale`` (the folders are made)."""
    for p in (color, depth):
        p.parent.mkdir(parents=True, exist_ok=True)
    write_rgb(color, np.zeros((color_scale * H, color_scale * W, 3), np.uint8))
    write_depth(depth, np.ones((H, W), np.float32), depth_scale)


def make_tum(folder: Path) -> Path:
    write_frame(folder / "rgb" / "1.0.png", folder / "depth" / "1.01.png", 5000.0)
    (folder / "rgb.txt").write_text("1.0 rgb/1.0.png\n")
    (folder / "depth.txt").write_text("1.01 depth/1.01.png\n")
    return folder


def make_scannet(folder: Path) -> Path:
    frames = folder / "frames"
    write_frame(frames / "color" / "0.jpg", frames / "depth" / "0.png", 1000.0, color_scale=2)
    (frames / "pose").mkdir()
    (frames / "pose" / "0.txt").write_text(EYE)
    (folder / "intrinsic").mkdir()
    (folder / "intrinsic" / "intrinsic_depth.txt").write_text("7 0 3.5 0\n0 7 2.5 0\n0 0 1 0\n0 0 0 1\n")
    return folder


def make_azure(folder: Path) -> Path:
    write_frame(folder / "color" / "00000.jpg", folder / "depth" / "00000.png", 1000.0)
    return folder


MAKERS = {"7scenes": (make_7scenes, SevenScenesSequence), "tum": (make_tum, TUMSequence),
          "scannet": (make_scannet, ScanNetSequence), "azure": (make_azure, AzureSequence)}


@pytest.mark.parametrize("fmt", list(MAKERS))
def test_folder_with_format(tmp_path, capsys, fmt):
    make, cls = MAKERS[fmt]
    folder = make(tmp_path / "fr1_scene")
    opts = {"intrinsics": {"width": W, "height": H}} if fmt == "azure" else {}
    seq = open_dataset(folder, format=fmt, **opts)
    assert isinstance(seq, cls) and seq.name == "fr1_scene" and len(seq) >= 1
    f = seq[0]
    assert f.depth.shape == (H, W) and f.rgb.shape == (H, W, 3) and f.depth[2, 2] == pytest.approx(1.0)
    assert capsys.readouterr().out == ""  # loading prints nothing on stdout
    assert get_loader(fmt) is get_loader(fmt)


def test_known_formats_include_mine():
    assert {"tum", "scannet", "7scenes", "azure"} <= set(known_formats())


def test_name_scene_under_root_env_and_cwd(tmp_path, monkeypatch):
    root_a, root_b, cwd = tmp_path / "a", tmp_path / "b", tmp_path / "cwd"
    make_7scenes(root_a / "7scenes" / "redkitchen", n=2)
    make_7scenes(root_b / "7-scenes" / "redkitchen", n=3)  # an alternative folder name
    make_7scenes(cwd / "data" / "7Scenes" / "redkitchen", n=4)
    monkeypatch.chdir(cwd)
    monkeypatch.delenv("SEMSLAM_DATA", raising=False)
    seq = open_dataset("7scenes/redkitchen")
    assert len(seq) == 4 and seq.name == "7scenes/redkitchen"  # ./data
    monkeypatch.setenv("SEMSLAM_DATA", str(root_b))
    assert len(open_dataset("7scenes/redkitchen")) == 3  # $SEMSLAM_DATA beats ./data
    assert len(open_dataset("7scenes/redkitchen", root=root_a)) == 2  # root beats both
    assert len(open_dataset("7scenes/redkitchen", root=str(root_a), stride=2)) == 1  # options pass through


def test_tum_short_names(tmp_path):
    make_tum(tmp_path / "tum" / "rgbd_dataset_freiburg2_xyz")
    seq = open_dataset("tum/fr2_xyz", root=tmp_path)
    assert seq.name == "tum/fr2_xyz"
    assert seq.intrinsics.fx == pytest.approx(520.9 * W / 640)  # freiburg2 camera from the folder name


def test_errors(tmp_path):
    with pytest.raises(DatasetError, match=r"unknown dataset 'nope/scene' \(known names: .*7scenes/<scene>"):
        open_dataset("nope/scene", root=tmp_path)
    with pytest.raises(DatasetError, match=r"unknown dataset format 'kitti' \(known: .*tum.*scannet.*7scenes.*azure"):
        open_dataset(tmp_path, format="kitti")
    folder = make_7scenes(tmp_path / "x")
    with pytest.raises(DatasetError, match=r"needs --format \(one of: .*7scenes"):
        open_dataset(folder)
    with pytest.raises(DatasetError, match=r"dataset folder '.*scannet/scene0000_00' does not exist"):
        open_dataset("scannet/scene0000_00", root=tmp_path)
    with pytest.raises(DatasetError, match=r"dataset folder '.*missing' does not exist"):
        open_dataset(tmp_path / "missing", format="azure")
    with pytest.raises(DatasetError, match="has no rgb.txt"):
        open_dataset(folder, format="tum")  # a folder of another format names what is missing


CONFIG_DIR = Path(__file__).resolve().parents[2] / "configs"
MY_CONFIGS = sorted(p for d in ("tum", "scannet", "7scenes", "azure") for p in (CONFIG_DIR / d).glob("*.yaml"))


@pytest.mark.parametrize("path", MY_CONFIGS, ids=lambda p: f"{p.parent.name}/{p.name}")
def test_dataset_configs_load_and_name_valid_options(path):
    from semslam.config import load_config
    from semslam.data.registry import parse_dataset_options

    cfg = load_config(path)
    fmt = cfg.dataset.format or cfg.dataset.spec.split("/")[0]
    assert fmt == path.parent.name
    parse_dataset_options(fmt, cfg.dataset.options)
    if path.stem != "default" and cfg.dataset.format is None:
        assert cfg.dataset.spec == f"{fmt}/{path.stem}"  # so default_config_for(spec) finds this file


def test_shared_redkitchen_config_opens(redkitchen_dir):
    from semslam.config import load_config

    cfg = load_config(CONFIG_DIR / "7scenes" / "redkitchen_shared.yaml")
    spec = Path(cfg.dataset.spec)
    assert (CONFIG_DIR.parent / spec).resolve() == redkitchen_dir.resolve()
    seq = open_dataset(CONFIG_DIR.parent / spec, format=cfg.dataset.format, max_frames=5, **cfg.dataset.options)
    assert len(seq) == 5
