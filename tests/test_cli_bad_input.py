"""semslam-app answers bad input with one argparse-style line and a non-zero exit, never a traceback."""

import subprocess
import sys

import pytest
import yaml


def run_app(*args, cwd=None):
    return subprocess.run(
        [sys.executable, "-m", "semslam_app", *args], capture_output=True, text=True, cwd=cwd, timeout=120
    )


def assert_one_line_error(res, *fragments):
    assert res.returncode in (1, 2), res
    assert "Traceback" not in res.stderr
    last = res.stderr.strip().splitlines()[-1]
    assert last.startswith("semslam-app: error: "), last
    for f in fragments:
        assert f in last, last


def test_help_lists_the_options():
    res = run_app("--help")
    assert res.returncode == 0
    for opt in ("--dataset", "--format", "--config", "--data-root", "--output", "--device", "--max-frames", "--set"):
        assert opt in res.stdout


@pytest.mark.parametrize(
    "args, fragments",
    [
        (["--dataset", "nosuch/scene"], ["unknown dataset", "synthetic/<scene>"]),
        (["--dataset", "/definitely/not/here", "--format", "tum"], ["/definitely/not/here", "does not exist"]),
        (["--set", "mapping.bogus=1"], ["mapping.bogus"]),
        (["--config", "no_such_config.yaml"], ["no_such_config.yaml"]),
    ],
)
def test_bad_input(args, fragments, tmp_path):
    assert_one_line_error(run_app(*args, "--output", str(tmp_path / "run")), *fragments)


def test_unknown_key_in_a_config_file_names_the_file(tmp_path):
    cfg = tmp_path / "mine.yaml"
    cfg.write_text(yaml.safe_dump({"inherit_from": "base", "tracking": {"backend": "gt", "speed": 3}}))
    assert_one_line_error(
        run_app("--config", str(cfg), "--output", str(tmp_path / "run")), "tracking.speed", "mine.yaml"
    )
