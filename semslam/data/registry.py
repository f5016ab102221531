"""One entry point for every dataset: ``open_dataset(spec, root=None, format=None, **options)``.

A loader is a function ``(folder: Path, name: str, options) -> FrameSequence`` registered under a
format name with its options dataclass (what ``dataset.options`` may hold): ``open_dataset`` parses
the options into that dataclass (``parse_dataset_options``) and hands it to the loader. ``spec``
is either ``name/scene`` (resolved under the data root: ``root``, then ``$SEMSLAM_DATA``, then
``./data``; ``synthetic/*`` comes from the generated cache) or a folder path with ``format`` naming
the loader.
"""

from __future__ import annotations

import importlib
import os
from pathlib import Path
from typing import Any, Callable, Dict, List, Mapping, Optional, Type

from semslam.data.base import FrameSequence, SequenceOptions
from semslam.data.loader_utils import parse_options
from semslam.errors import DatasetError

Loader = Callable[..., FrameSequence]

_LOADERS: Dict[str, Loader] = {}
_OPTIONS: Dict[str, Type[SequenceOptions]] = {}

#: format name -> module that registers it (imported on first use)
_MODULES = {
    "synthetic": "semslam.data.synthetic",
    "replica": "semslam.data.replica",
    "tum": "semslam.data.tum",
    "scannet": "semslam.data.scannet",
    "7scenes": "semslam.data.sevenscenes",
    "azure": "semslam.data.azure",
}

#: folder names tried under the data root for each dataset name (first that exists wins)
_ROOT_DIRS = {
    "replica": ["replica", "Replica"],
    "tum": ["tum", "TUM_RGBD", "TUM"],
    "scannet": ["scannet", "ScanNet", "scannet/scans"],
    "7scenes": ["7scenes", "7-scenes", "7Scenes"],
    "azure": ["azure", "Apartment", "apartment"],
}


def register_format(name: str, options: Type[SequenceOptions]) -> Callable[[Loader], Loader]:
    """Decorator: register ``fn`` as the loader of format ``name``, which takes ``options``."""

    def deco(fn: Loader) -> Loader:
        _LOADERS[name] = fn
        _OPTIONS[name] = options
        return fn

    return deco


def known_formats() -> List[str]:
    """Names accepted by ``format=`` and as the first part of a ``name/scene`` spec."""
    return list(_MODULES)


def get_loader(fmt: str) -> Loader:
    """The registered loader of ``fmt`` (imports its module on first use)."""
    if fmt not in _MODULES:
        raise DatasetError(f"unknown dataset format '{fmt}' (known: {', '.join(_MODULES)})")
    if fmt not in _LOADERS:
        importlib.import_module(_MODULES[fmt])
    return _LOADERS[fmt]


def parse_dataset_options(fmt: str, options: Mapping[str, Any]) -> SequenceOptions:
    """``options`` (``dataset.options``) as format ``fmt``'s options dataclass: ``DatasetError``
    naming an unknown key or a value of the wrong type."""
    get_loader(fmt)
    return parse_options(_OPTIONS[fmt], fmt, options)


def _open(fmt: str, folder: Optional[Path], name: str, options: Mapping[str, Any]) -> FrameSequence:
    return get_loader(fmt)(folder, name, parse_dataset_options(fmt, options))


def data_root(root: Optional[str | Path] = None) -> Path:
    """The data root: ``root``, then ``$SEMSLAM_DATA``, then ``./data``."""
    if root is not None:
        return Path(root)
    env = os.environ.get("SEMSLAM_DATA")
    return Path(env) if env else Path("data")


#: TUM short names whose folder is not simply rgbd_dataset_freiburg<N>_<rest>
_TUM_ALIASES = {
    "fr3_office": "rgbd_dataset_freiburg3_long_office_household",
    "fr2_desk": "rgbd_dataset_freiburg2_desk",
}


def _scene_folders(name: str, scene: str) -> List[str]:
    """Folder names a scene may have on disk, most specific first."""
    names = [scene]
    if name == "tum" and scene.startswith("fr"):
        if scene in _TUM_ALIASES:
            names.append(_TUM_ALIASES[scene])
        names.append(f"rgbd_dataset_freiburg{scene[2:]}")
    return names


def _scene_folder(name: str, scene: str, root: Path) -> Path:
    tried = []
    for d in _ROOT_DIRS.get(name, [name]):
        for s in _scene_folders(name, scene):
            cand = root / d / s
            tried.append(cand)
            if cand.is_dir():
                return cand
    raise DatasetError(
        f"dataset folder '{tried[0]}' does not exist (data root '{root}'; set --data-root or $SEMSLAM_DATA)"
    )


def open_dataset(
    spec: str | Path, root: Optional[str | Path] = None, format: Optional[str] = None, **options
) -> FrameSequence:
    """Open a dataset by ``name/scene`` or folder path. Options: ``stride``, ``max_frames``,
    ``depth_sparsity`` (every loader) and loader-specific ones. Prints nothing on stdout."""
    spec_str = str(spec)
    path = Path(spec_str)
    if format is not None:
        if format not in _MODULES:
            raise DatasetError(f"unknown dataset format '{format}' (known: {', '.join(_MODULES)})")
        if format == "synthetic" and not path.is_dir():
            return _open(format, None, spec_str.split("/", 1)[-1], options)
        if not path.is_dir():
            raise DatasetError(f"dataset folder '{path}' does not exist")
        return _open(format, path, path.name, options)
    parts = spec_str.strip("/").split("/")
    if len(parts) == 2 and parts[0] in _MODULES and not path.is_dir():
        name, scene = parts
        if name == "synthetic":
            return _open(name, None, scene, options)
        return _open(name, _scene_folder(name, scene, data_root(root)), f"{name}/{scene}", options)
    if path.is_dir():
        raise DatasetError(f"dataset folder '{path}' needs --format (one of: {', '.join(_MODULES)})")
    if len(parts) == 2 or path.is_absolute() or spec_str.startswith("."):
        if parts[0] not in _MODULES and len(parts) == 2 and not path.is_absolute() and not spec_str.startswith("."):
            raise DatasetError(
                f"unknown dataset '{spec_str}' (known names: {', '.join(n + '/<scene>' for n in _MODULES)})"
            )
        raise DatasetError(f"dataset folder '{path}' does not exist")
    raise DatasetError(f"unknown dataset '{spec_str}' (known names: {', '.join(n + '/<scene>' for n in _MODULES)})")
