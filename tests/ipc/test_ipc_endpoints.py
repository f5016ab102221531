"""Endpoints and the transport config: ipc path limits, tcp on loopback only, explicit remote binds."""

from __future__ import annotations

from pathlib import Path

import pytest
import zmq

from semslam.config.typed import from_dict
from semslam.errors import ConfigError
from semslam.ipc.config import TransportConfig
from semslam.ipc.endpoints import CHANNELS, MAX_IPC_PATH, Endpoints
from semslam.ipc.errors import TransportError


def _bind_all(ep: Endpoints, extra=()):
    ctx = zmq.Context()
    socks = []
    try:
        for addr in [ep.channel(c) for c in CHANNELS] + list(extra):
            s = ctx.socket(zmq.PULL)
            s.setsockopt(zmq.LINGER, 0)
            socks.append(s)
            s.bind(addr)
    finally:
        for s in socks:
            s.close()
        ctx.term()


def test_ipc_defaults_are_short_paths_in_a_private_folder():
    ep = Endpoints.create(TransportConfig(), run_id="abc123")
    try:
        assert Path(ep.ipc_dir).is_dir() and ep.ipc_dir.startswith("/tmp/")
        addrs = [ep.channel(c) for c in CHANNELS] + [ep.worker(0, "1_0_-2"), ep.worker(1, "1_0_-2")]
        assert len(set(addrs)) == len(addrs)
        for a in addrs:
            assert a.startswith(f"ipc://{ep.ipc_dir}/") and len(a) - len("ipc://") <= MAX_IPC_PATH
        assert ep.worker(0, "1_0_-2") == addrs[-2]  # stable per key
        assert ep.shm_prefix == "semslam-abc123-" and ep.ring_name().startswith(ep.shm_prefix)
        assert ep.keyframe_prefix.startswith(ep.shm_prefix)
        assert not ep.inline_arrays
        _bind_all(ep, addrs[-2:])
        assert Endpoints.from_dict(ep.to_dict()) == ep
    finally:
        ep.cleanup()
    assert not Path(ep.ipc_dir).exists()


def test_ipc_path_too_long_is_a_clear_error(tmp_path):
    deep = tmp_path / ("d" * 60) / ("e" * 60)
    with pytest.raises(TransportError, match="over the 100-byte limit.*transport.ipc_dir"):
        Endpoints.create(TransportConfig(ipc_dir=str(deep)), run_id="r1")


def test_tcp_free_ports_on_loopback():
    ep = Endpoints.create(TransportConfig(scheme="tcp"), run_id="r2")
    addrs = [ep.channel(c) for c in CHANNELS] + [ep.worker(0, "0_0_0")]
    assert all(a.startswith("tcp://127.0.0.1:") for a in addrs)
    assert len({a.rsplit(":", 1)[1] for a in addrs}) == len(addrs)
    assert not ep.inline_arrays
    _bind_all(ep, addrs[-1:])
    ep.cleanup()


def test_tcp_worker_addresses_agree_across_copies_of_the_endpoints():
    """Each process has its own copy (passed as a dict): the registry makes them agree."""
    ep = Endpoints.create(TransportConfig(scheme="tcp"), run_id="r4")
    try:
        other = Endpoints.from_dict(ep.to_dict())
        a = other.worker(0, "1_0_0")  # first asked in "another process"
        assert ep.worker(0, "1_0_0") == a
        assert Endpoints.from_dict(ep.to_dict()).worker(0, "2_0_0") == other.worker(0, "2_0_0") != a
    finally:
        ep.cleanup()


def test_tcp_port_base():
    ep = Endpoints.create(TransportConfig(scheme="tcp", port_base=47100), run_id="r3")
    assert ep.frames == "tcp://127.0.0.1:47100"
    assert ep.heartbeat == f"tcp://127.0.0.1:{47100 + len(CHANNELS) - 1}"
    assert ep.worker(0, "a") == f"tcp://127.0.0.1:{47100 + len(CHANNELS)}"
    assert ep.worker(0, "b") == f"tcp://127.0.0.1:{47100 + len(CHANNELS) + 1}"
    assert Endpoints.from_dict(ep.to_dict()).worker(0, "b") == ep.worker(0, "b")
    ep.cleanup()


def test_binding_another_host_needs_an_explicit_setting():
    with pytest.raises(ConfigError, match="transport.host '0.0.0.0' is not loopback.*allow_remote"):
        from_dict(TransportConfig, {"scheme": "tcp", "host": "0.0.0.0"}, prefix="transport")
    cfg = from_dict(TransportConfig, {"scheme": "tcp", "host": "0.0.0.0", "allow_remote": True}, prefix="transport")
    assert cfg.arrays_inline  # a remote peer cannot map our shared memory
    assert TransportConfig(inline_arrays=True).arrays_inline and not TransportConfig().arrays_inline


@pytest.mark.parametrize(
    "bad, match",
    [
        ({"ring_slots": 1}, "ring_slots"),
        ({"heartbeat_period_s": 5.0, "heartbeat_timeout_s": 2.0}, "heartbeat_timeout_s"),
        ({"poll_timeout_ms": 0}, "poll_timeout_ms"),
        ({"shm_prefix": "a/b"}, "shm_prefix"),
        ({"scheme": "udp"}, "scheme"),
        ({"ring_policy": "sometimes"}, "ring_policy"),
        ({"bogus": 1}, "unknown config key 'transport.bogus'"),
    ],
)
def test_config_validation(bad, match):
    with pytest.raises(ConfigError, match=match):
        from_dict(TransportConfig, bad, prefix="transport")


def test_ring_policy_follows_the_pace():
    assert TransportConfig().resolved_ring_policy(realtime=True) == "overwrite"
    assert TransportConfig().resolved_ring_policy(realtime=False) == "wait"
    assert TransportConfig(ring_policy="wait").resolved_ring_policy(realtime=True) == "wait"
