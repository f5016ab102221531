"""The application's options map onto config keys (the one validation point)."""

from __future__ import annotations

import pytest

from semslam.errors import ConfigError
from semslam_app.cli import build_parser, resolve


def _cfg(*argv):
    return resolve(build_parser().parse_args(list(argv)))


def test_runtime_options_map_onto_config_keys():
    cfg = _cfg("--tracker", "orbslam3", "--viewer", "connect", "--rerun-url", "rerun+http://127.0.0.1:9999/proxy",
               "--realtime", "--device", "cpu")
    assert cfg.tracking.backend == "orbslam3"
    assert cfg.viewer.mode == "connect" and cfg.viewer.url == "rerun+http://127.0.0.1:9999/proxy"
    assert cfg.runtime.realtime is True and cfg.device == "cpu"


def test_defaults_are_the_headless_lossless_run():
    cfg = _cfg()
    assert cfg.tracking.backend == "orbslam3" and cfg.viewer.mode == "save" and cfg.runtime.realtime is False
    assert cfg.dataset.spec == "synthetic/room0"


def test_set_overrides_options_and_runtime_keys_are_checked():
    cfg = _cfg("--viewer", "none", "--set", "viewer.mode=save", "--set", "runtime.final_iterations=7")
    assert cfg.viewer.mode == "save" and cfg.runtime.final_iterations == 7
    with pytest.raises(ConfigError, match="runtime.max_training_workers"):
        _cfg("--set", "runtime.max_training_workers=0")
    with pytest.raises(ConfigError, match="runtime.bogus"):
        _cfg("--set", "runtime.bogus=1")


def test_worker_kernels_are_capped_in_realtime_runs_only():
    assert _cfg("--realtime").runtime.worker_kernels() == "avx2"
    assert _cfg().runtime.worker_kernels() is None  # lossless: training keeps every instruction
    assert _cfg("--realtime", "--set", "runtime.worker_cpu_capability=native").runtime.worker_kernels() is None
    with pytest.raises(ConfigError):
        _cfg("--set", "runtime.worker_cpu_capability=sse9")
