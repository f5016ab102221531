"""The numbered-file scan every loader uses: one behaviour on duplicate numbers."""

from __future__ import annotations

import pytest

from semslam.data.loader_utils import numbered_files
from semslam.data.registry import open_dataset
from semslam.errors import DatasetError


def test_numbered_files_prefix_suffix_and_case(tmp_path):
    for name in ("frame000002.JPG", "frame10.png", "depth000002.png", "frame-3.png", "frameX.png", "notes.txt"):
        (tmp_path / name).write_bytes(b"")
    found = numbered_files(tmp_path, (".jpg", ".png"), prefix="frame")
    assert found == {2: tmp_path / "frame000002.JPG", 10: tmp_path / "frame10.png"}
    assert numbered_files(tmp_path, (".txt",)) == {}


@pytest.mark.parametrize("pair", [("5.jpg", "5.png"), ("frame5.png", "frame005.png")])
def test_two_files_of_one_number_name_both(tmp_path, pair):
    for name in pair:
        (tmp_path / name).write_bytes(b"")
    prefix = "frame" if pair[0].startswith("frame") else ""
    with pytest.raises(DatasetError) as e:
        numbered_files(tmp_path, (".jpg", ".png"), prefix=prefix)
    msg = str(e.value)
    assert "\n" not in msg and msg.startswith("two files for frame 5: ") and all(n in msg for n in pair)


def test_scannet_and_replica_refuse_a_duplicate_frame(tmp_path):
    scannet = tmp_path / "scene0000_00"
    for sub in ("color", "depth", "pose"):
        (scannet / "frames" / sub).mkdir(parents=True)
    for name in ("0.jpg", "1.jpg", "1.png"):
        (scannet / "frames" / "color" / name).write_bytes(b"")
    with pytest.raises(DatasetError, match=r"^two files for frame 1: '.*color/1\.jpg' and '.*color/1\.png'$"):
        open_dataset(scannet, format="scannet")
    replica = tmp_path / "room" / "results"
    replica.mkdir(parents=True)
    for name in ("frame000000.jpg", "frame000001.jpg", "frame000001.png", "depth000000.png"):
        (replica / name).write_bytes(b"")
    with pytest.raises(DatasetError, match=r"^two files for frame 1: '.*frame000001\.jpg' and '.*frame000001\.png'$"):
        open_dataset(replica.parent, format="replica")
