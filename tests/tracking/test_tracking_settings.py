"""ORB-SLAM3 v1.0 settings generation and the checks that run before the binding reads a file."""

from __future__ import annotations

import pytest

from semslam.errors import ConfigError
from semslam.geometry import Intrinsics
from semslam.tracking.settings import OrbSettings, read_settings, settings_text, validate_settings, write_settings

KINECT = Intrinsics(585.0, 585.0, 320.0, 240.0, 640, 480)


def test_generated_rgbd_settings(tmp_path):
    path = write_settings(tmp_path, KINECT, OrbSettings(n_features=1200, fps=30.0))
    p = read_settings(path)
    assert p["File.version"] == "1.0" and p["Camera.type"] == "PinHole"
    assert p["Camera1.fx"] == 585.0 and isinstance(p["Camera1.fx"], float)  # a real, as ORB-SLAM3 demands
    assert p["Camera1.cy"] == 240.0 and p["Camera.width"] == 640 and p["Camera.height"] == 480
    assert p["RGBD.DepthMapFactor"] == 1.0  # float32 metres go in as they are
    assert p["ORBextractor.nFeatures"] == 1200 and p["Camera.fps"] == 30 and p["Camera.RGB"] == 1
    assert p["Stereo.b"] * p["Stereo.ThDepth"] == pytest.approx(1.6)  # close/far threshold in metres
    text = path.read_text()
    assert text.startswith("%YAML:1.0\n") and "Camera1.fx: 585.0\n" in text


def test_monocular_and_distortion(tmp_path):
    intr = Intrinsics(525.0, 525.0, 319.5, 239.5, 640, 480, distortion=(0.1, -0.2, 0.001, 0.002, 0.05))
    path = write_settings(tmp_path, intr, OrbSettings(), monocular=True)
    p = read_settings(path)
    assert "RGBD.DepthMapFactor" not in p and "Stereo.b" not in p
    assert p["Camera1.k1"] == pytest.approx(0.1) and p["Camera1.k3"] == pytest.approx(0.05)
    with pytest.raises(ConfigError, match="lacks the required parameter Stereo.ThDepth"):
        validate_settings(path, monocular=False)


def test_integer_where_real_is_needed(rejects):
    text = settings_text(KINECT, OrbSettings()).replace("Camera1.fx: 585.0", "Camera1.fx: 585")
    rejects(validate_settings, ConfigError, r"Camera1.fx must be a real number", text, name="bad.yaml")


def test_missing_parameter_and_bad_files(rejects):
    text = settings_text(KINECT, OrbSettings())
    without = "\n".join(line for line in text.splitlines() if "nFeatures" not in line) + "\n"
    rejects(validate_settings, ConfigError, "lacks the required parameter ORBextractor.nFeatures", without,
            name="missing.yaml")
    rejects(validate_settings, ConfigError, "does not exist", name="none.yaml")
    rejects(validate_settings, ConfigError, "must start with '%YAML:1.0'", "Camera.fx: [1, 2\n", name="garbage.yaml")
    rejects(validate_settings, ConfigError, "v1.0 format", text.replace('File.version: "1.0"\n', ""), name="old.yaml")


def test_size_mismatch(tmp_path):
    path = write_settings(tmp_path, KINECT, OrbSettings())
    with pytest.raises(ConfigError, match="640x480 images but the dataset's are 320x240"):
        validate_settings(path, intrinsics=KINECT.scaled(0.5))


def test_bad_orb_parameters():
    with pytest.raises(ConfigError, match="orb_features"):
        OrbSettings(n_features=10)
    with pytest.raises(ConfigError, match="FAST"):
        OrbSettings(ini_th_fast=5, min_th_fast=7)
