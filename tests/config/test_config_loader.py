from pathlib import Path

import pytest
import yaml

from semslam.config import Config, load_config
from semslam.config.loader import CONFIG_DIR, save_config
from semslam.errors import ConfigError


def write(path: Path, data: dict) -> Path:
    path.write_text(yaml.safe_dump(data))
    return path


def test_base_config_loads_with_defaults():
    cfg = load_config()
    assert isinstance(cfg, Config)
    assert cfg.dataset.spec == "synthetic/room0"
    assert cfg.device in ("auto", "cpu", "cuda")


def test_every_shipped_config_is_valid():
    files = sorted(CONFIG_DIR.rglob("*.yaml"))
    assert len(files) >= 2
    for f in files:
        load_config(f)  # raises on any unknown key or bad value


def test_inheritance_chain_and_overrides(tmp_path):
    write(tmp_path / "a.yaml", {"inherit_from": "base", "seed": 3, "dataset": {"stride": 2, "max_frames": 10}})
    write(tmp_path / "b.yaml", {"inherit_from": "a.yaml", "dataset": {"stride": 4}})
    cfg = load_config(tmp_path / "b.yaml", overrides=["dataset.max_frames=7", "device=cpu"])
    assert cfg.seed == 3  # from a.yaml
    assert cfg.dataset.stride == 4  # b.yaml wins over a.yaml
    assert cfg.dataset.max_frames == 7  # --set wins over files
    assert cfg.device == "cpu"
    assert cfg.dataset.spec == "synthetic/room0"  # the dataclass default, through base.yaml


def test_unknown_key_names_key_and_file(tmp_path):
    f = write(tmp_path / "bad.yaml", {"inherit_from": "base", "dataset": {"strid": 2}})
    with pytest.raises(ConfigError, match=r"dataset\.strid.*bad\.yaml"):
        load_config(f)
    with pytest.raises(ConfigError, match=r"unknown config key 'nosuch'.*--set"):
        load_config(overrides=["nosuch=1"])


def test_wrong_types_and_values(tmp_path):
    with pytest.raises(ConfigError, match="dataset.stride.*integer"):
        load_config(overrides=["dataset.stride=fast"])
    with pytest.raises(ConfigError, match="device"):
        load_config(overrides=["device=tpu"])
    with pytest.raises(ConfigError, match="stride must be >= 1"):
        load_config(overrides=["dataset.stride=0"])
    with pytest.raises(ConfigError, match="section.key=value"):
        load_config(overrides=["novalue"])
    with pytest.raises(ConfigError, match="does not exist"):
        load_config(tmp_path / "missing.yaml")
    (tmp_path / "broken.yaml").write_text("dataset: [unclosed\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_config(tmp_path / "broken.yaml")


def test_inheritance_cycle_is_an_error(tmp_path):
    write(tmp_path / "x.yaml", {"inherit_from": "y.yaml"})
    write(tmp_path / "y.yaml", {"inherit_from": "x.yaml"})
    with pytest.raises(ConfigError, match="inherits from itself"):
        load_config(tmp_path / "x.yaml")


def test_saved_config_reloads_identically(tmp_path):
    cfg = load_config(overrides=["seed=11", "dataset.stride=3"])
    save_config(cfg, tmp_path / "config.yaml")
    assert load_config(tmp_path / "config.yaml") == cfg


def test_exponent_numbers_without_a_dot_are_numbers(tmp_path):
    # PyYAML (YAML 1.1) reads "3e-4" as a string; a user writes it in a file or in --set alike
    (tmp_path / "lr.yaml").write_text("inherit_from: base\nmapping:\n  lr: 2e-3\n")
    cfg = load_config(tmp_path / "lr.yaml", overrides=["mapping.pose_lr=3e-4"])
    assert cfg.mapping.lr == pytest.approx(2e-3)
    assert cfg.mapping.pose_lr == pytest.approx(3e-4)
    with pytest.raises(ConfigError, match="mapping.lr.*number"):
        load_config(overrides=["mapping.lr=3e"])
