"""Fixtures the loader tests share: a module names its tiny scene, ``SCENE = (writer, folder name)``,
and its ``FORMAT``; these write the scene under ``tmp_path``, open it and check how it fails."""

from __future__ import annotations

import functools
from pathlib import Path

import pytest

from semslam.data import open_dataset
from semslam.errors import DatasetError


@pytest.fixture
def scene(request, tmp_path) -> Path:
    """The folder of the test module's ``SCENE``, written under ``tmp_path`` (the folder name may
    matter: TUM tells the camera from it)."""
    write, name = request.module.SCENE
    return write(tmp_path / name)


@pytest.fixture
def open_scene(request, scene):
    """``open_scene(**options)``: ``open_dataset`` of ``scene`` in the test module's ``FORMAT``."""
    return functools.partial(open_dataset, scene, format=request.module.FORMAT)


@pytest.fixture
def opens_as(open_scene):
    """``opens_as(frames, intrinsics, **options)``: the opened scene, checked to hold ``frames``
    frames with reference poses and exactly ``intrinsics``."""

    def check(frames, intrinsics, **options):
        seq = open_scene(**options)
        assert len(seq) == frames and seq.has_poses
        assert seq.intrinsics == intrinsics
        return seq

    return check


@pytest.fixture
def rejects_corrupt(scene, open_scene):
    """``rejects_corrupt(corrupt, match)``: once ``corrupt(scene)`` has edited the folder, opening it
    raises a ``DatasetError`` matching ``match``."""

    def check(corrupt, match):
        corrupt(scene)
        with pytest.raises(DatasetError, match=match):
            open_scene()

    return check
