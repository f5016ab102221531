"""KeyframeStore: shared memory under a budget, spill of the oldest to .npy, reads from anywhere."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
import ipc_child_procs as child

from semslam.ipc.codec import decode, encode
from semslam.ipc.errors import KeyframeMissingError, TransportError
from semslam.ipc.keyframe_store import KeyframeStore, keyframe_arrays, read_keyframe
from semslam.ipc.messages import KeyframeMsg
from semslam.ipc.segment import list_segments

H, W = 480, 640
KF_BYTES = 1024 + H * W * (3 + 4 + 4)  # header + rgb + depth + semantic (all 64-aligned at this size)


def _images(i: int):
    rgb, depth, semantic = child.pattern_frame(i, H, W)
    rgb = rgb.copy()
    rgb[i % H, :, 2] = 255  # something that differs per row too
    return rgb, depth, semantic


def test_put_get_in_ram_then_spill_oldest_past_budget(prefix, tmp_path):
    spill = tmp_path / "spill"
    with KeyframeStore.create(prefix, spill, ram_budget_bytes=2 * KF_BYTES) as store:
        refs = {i: store.put(i, *_images(i)) for i in range(5)}
        # the newest two fit the budget; older ones moved to disk
        assert [store.location(i) for i in range(5)] == ["disk", "disk", "disk", "shm", "shm"]
        assert store.shm_bytes <= store.ram_budget_bytes
        assert sorted(list_segments(prefix)) == sorted([prefix + "kf3", prefix + "kf4"])
        assert sorted(p.name for p in spill.iterdir()) == sorted(
            f"kf{i}_{plane}.npy" for i in range(3) for plane in ("rgb", "depth", "semantic")
        )
        reader = KeyframeStore.attach(prefix, spill)
        for i in range(5):
            rgb, depth, semantic = _images(i)
            # by the reference made at put time (it was in shm then, on disk now for 0-2), by id
            # in the owner, by id in a reader that knows only the prefix and folder
            for got in (store.get(refs[i]), store.get(i), reader.get(i), read_keyframe(refs[i])):
                assert np.array_equal(got["rgb"], rgb) and got["rgb"].dtype == np.uint8
                assert np.array_equal(got["depth"], depth) and got["depth"].dtype == np.float32
                assert np.array_equal(got["semantic"], semantic) and got["semantic"].dtype == np.int32
    assert list_segments(prefix) == []
    assert list(spill.iterdir()) == []


def test_keyframe_too_big_for_the_budget_goes_straight_to_disk(prefix, tmp_path):
    with KeyframeStore.create(prefix, tmp_path, ram_budget_bytes=KF_BYTES // 2) as store:
        ref = store.put(0, *_images(0)[:2])
        assert store.location(0) == "disk" and list_segments(prefix) == []
        assert set(store.get(ref)) == {"rgb", "depth"}


def test_remove_and_missing(prefix, tmp_path):
    with KeyframeStore.create(prefix, tmp_path, ram_budget_bytes=KF_BYTES) as store:
        r0 = store.put(0, *_images(0))
        r1 = store.put(1, *_images(1))  # pushes 0 to disk
        assert store.location(0) == "disk"
        assert store.remove(0) and store.remove(1)
        assert not store.remove(1)
        for ref in (r0, r1):
            with pytest.raises(KeyframeMissingError, match=f"keyframe {ref.kf_id}"):
                read_keyframe(ref)
        with pytest.raises(KeyframeMissingError):
            KeyframeStore.attach(prefix, tmp_path).get(1)
        assert list_segments(prefix) == [] and list(tmp_path.iterdir()) == []
        # putting an id again replaces it
        store.put(2, *_images(2))
        store.put(2, *_images(3))
        assert np.array_equal(store.get(2)["semantic"], _images(3)[2]) and len(store) == 1


def test_bad_images_are_rejected(prefix, tmp_path):
    with KeyframeStore.create(prefix, tmp_path, ram_budget_bytes=KF_BYTES) as store:
        rgb, depth, _ = _images(0)
        with pytest.raises(TransportError, match="keyframe 4: rgb"):
            store.put(4, rgb[:, :, :2], depth)
        with pytest.raises(TransportError, match="keyframe 4: semantic"):
            store.put(4, rgb, depth, semantic=np.zeros((10, 10), np.int32))
        with pytest.raises(TransportError, match="read-only"):
            KeyframeStore.attach(prefix, tmp_path).put(4, rgb, depth)


def test_refs_travel_in_messages_and_resolve_in_another_process(prefix, tmp_path, child_report):
    with KeyframeStore.create(prefix, tmp_path / "spill", ram_budget_bytes=KF_BYTES) as store:
        msgs = [
            encode(KeyframeMsg(i, 0, i / 30, np.eye(4), store.put(i, *_images(i)), {"fx": 525.0})) for i in range(2)
        ]
        assert store.location(0) == "disk" and store.location(1) == "shm"
        report, exitcode = child_report.run(child.read_keyframes, msgs, child_report.endpoint("reply"))
    assert exitcode == 0
    sums = report.summary
    for i in range(2):
        expected = sum(float(a.astype(np.float64).sum()) for a in _images(i))
        assert sums[str(i)] == expected
    assert list_segments(prefix) == []


def test_inline_keyframe_images():
    rgb, depth, semantic = _images(1)
    msg = decode(encode(KeyframeMsg(1, 0, 0.0, np.eye(4), {"rgb": rgb, "depth": depth, "semantic": semantic})))
    arrays = keyframe_arrays(msg.images)
    assert np.array_equal(arrays["rgb"], rgb) and np.array_equal(arrays["semantic"], semantic)


def test_a_full_dev_shm_spills_instead_of_failing(prefix, tmp_path, monkeypatch):
    from semslam.ipc import keyframe_store as ks
    from semslam.ipc.errors import ShmFullError

    def full(name, size):
        raise ShmFullError(f"no room for {name}")

    with KeyframeStore.create(prefix, tmp_path, ram_budget_bytes=4 * KF_BYTES) as store:
        monkeypatch.setattr(ks.Segment, "create", full)
        ref = store.put(0, *_images(0))
        assert store.location(0) == "disk" and store.shm_full_spills == 1
        assert np.array_equal(store.get(ref)["rgb"], _images(0)[0])
