"""A checkpoint that cannot be written is a typed one-line error naming it, and the previous one stays."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_mapping_checkpoint import trained_mapper

from semslam.mapping.checkpoint import CheckpointError, CheckpointWriteError, save_checkpoint
from semslam.writes import WriteError


def test_torch_save_failure_is_typed_and_leaves_the_last_good_checkpoint(tmp_path, monkeypatch):
    mapper = trained_mapper()
    path = tmp_path / "maps" / "0" / "0_0_0" / "checkpoint.pt"
    save_checkpoint(mapper, path)
    good = path.read_bytes()

    def torn_save(obj, f, *args, **kwargs):  # what torch does on a full disk: part of the file, then this
        Path(f).write_bytes(b"PK\x03\x04 part")
        raise RuntimeError("[enforce fail at inline_container.cc:672] . unexpected pos 576 vs 534")

    monkeypatch.setattr(torch, "save", torn_save)
    with pytest.raises(CheckpointWriteError) as e:
        save_checkpoint(mapper, path)
    assert isinstance(e.value, WriteError) and isinstance(e.value, CheckpointError) and e.value.path == path
    assert str(e.value).startswith(f"cannot write {path}: ") and "\n" not in str(e.value)
    assert path.read_bytes() == good and sorted(p.name for p in path.parent.iterdir()) == ["checkpoint.pt"]


def test_unwritable_folder_is_named(tmp_path):
    blocker = tmp_path / "maps"
    blocker.write_text("a file where the folder should be")
    with pytest.raises(CheckpointWriteError, match=rf"cannot write {blocker}/0/checkpoint.pt: "):
        save_checkpoint(trained_mapper(), blocker / "0" / "checkpoint.pt")
