"""Read YAML configs with ``inherit_from``, apply ``--set`` overrides, validate into ``Config``."""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any, Dict, Iterable, List, Optional, Tuple, Union

import yaml

from semslam.config.schema import Config
from semslam.config.typed import Origins, from_dict, to_dict
from semslam.errors import ConfigError


def find_config_dir(package_dir: Path = Path(__file__).resolve().parents[1]) -> Path:
    """The project's config folder: ``semslam/configs`` where semslam is installed from a wheel
    (``configs/`` ships as the package data of ``semslam.configs``, see pyproject.toml), else the
    ``configs/`` beside the package in the source checkout it is imported from (an editable install,
    the tests)."""
    packaged = package_dir / "configs"
    return packaged if packaged.is_dir() else package_dir.parent / "configs"


#: The project's config folder (``find_config_dir``).
CONFIG_DIR = find_config_dir()


def resolve_config_path(name: Union[str, Path]) -> Path:
    """A config given as a path, or as a name under configs/ with or without ``.yaml``."""
    p = Path(name)
    candidates = [p, CONFIG_DIR / p, CONFIG_DIR / f"{p}.yaml"]
    for c in candidates:
        if c.is_file():
            return c.resolve()
    raise ConfigError(f"config file '{name}' does not exist")


def default_config_for(dataset_spec: str) -> Path:
    """``configs/<name>/<scene>.yaml`` when it exists, else ``configs/<name>/default.yaml``, else base."""
    spec = dataset_spec.strip("/")
    for cand in (CONFIG_DIR / f"{spec}.yaml", CONFIG_DIR / spec.split("/")[0] / "default.yaml"):
        if "/" in spec and cand.is_file():
            return cand
    return CONFIG_DIR / "base.yaml"


def _read_yaml(path: Path) -> Dict[str, Any]:
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f" line {mark.line + 1}" if mark else ""
        raise ConfigError(f"config file '{path}' is not valid YAML{where}") from None
    except OSError as e:
        raise ConfigError(f"config file '{path}' cannot be read: {e.strerror}") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"config file '{path}' must hold a mapping at the top level")
    return data


def _merge(base: Dict[str, Any], over: Dict[str, Any], origins: Origins, src: str, prefix: str = "") -> Dict[str, Any]:
    out = dict(base)
    for k, v in over.items():
        path = f"{prefix}.{k}" if prefix else str(k)
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = _merge(out[k], v, origins, src, path)
        else:
            out[k] = copy.deepcopy(v)
            origins[path] = src
    return out


def _load_tree(path: Path, origins: Origins, seen: Tuple[Path, ...] = ()) -> Dict[str, Any]:
    if path in seen:
        raise ConfigError(f"config file '{path}' inherits from itself")
    data = _read_yaml(path)
    parent = data.pop("inherit_from", None)
    base: Dict[str, Any] = {}
    if parent is not None:
        if not isinstance(parent, str):
            raise ConfigError(f"'inherit_from' in '{path}' must be a file name")
        ppath = (path.parent / parent) if (path.parent / parent).is_file() else None
        ppath = ppath.resolve() if ppath else resolve_config_path(parent)
        base = _load_tree(ppath, origins, seen + (path,))
    return _merge(base, data, origins, str(path))


def parse_overrides(items: Iterable[str]) -> List[Tuple[str, Any]]:
    """``["mapping.lr=0.01", ...]`` -> ``[("mapping.lr", 0.01), ...]`` (values parsed as YAML)."""
    out = []
    for item in items:
        if "=" not in item:
            raise ConfigError(f"override '{item}' must look like section.key=value")
        key, raw = item.split("=", 1)
        key = key.strip()
        if not key:
            raise ConfigError(f"override '{item}' has no key")
        try:
            value = yaml.safe_load(raw) if raw.strip() else ""
        except yaml.YAMLError:
            value = raw
        out.append((key, value))
    return out


def apply_overrides(data: Dict[str, Any], overrides: Iterable[Tuple[str, Any]], origins: Origins) -> Dict[str, Any]:
    """Set dotted keys in a nested dict (a copy), recording ``--set`` as their origin."""
    data = copy.deepcopy(data)
    for key, value in overrides:
        node = data
        parts = key.split(".")
        for p in parts[:-1]:
            nxt = node.get(p)
            if nxt is None:
                nxt = node[p] = {}
            elif not isinstance(nxt, dict):
                raise ConfigError(f"override '{key}': '{p}' is not a section")
            node = nxt
        node[parts[-1]] = value
        origins[key] = "--set"
    return data


def load_config(
    path: Optional[Union[str, Path]] = None,
    overrides: Iterable[str] = (),
    extra: Optional[Dict[str, Any]] = None,
) -> Config:
    """Load and validate a config.

    ``path`` is a file or a name under configs/ (default ``base``); ``extra`` is a nested dict applied
    before ``overrides`` (the CLI's own options); ``overrides`` are ``section.key=value`` strings.
    """
    origins: Origins = {}
    data = _load_tree(resolve_config_path(path or "base"), origins)
    if extra:
        data = _merge(data, extra, origins, "command line")
    data = apply_overrides(data, parse_overrides(overrides), origins)
    return from_dict(Config, data, origins)


def config_to_dict(cfg: Config) -> Dict[str, Any]:
    """The resolved config as plain data (what the run folder's config.yaml holds)."""
    return to_dict(cfg)


def save_config(cfg: Config, path: Union[str, Path]) -> None:
    """Write the resolved config as YAML."""
    Path(path).write_text(yaml.safe_dump(config_to_dict(cfg), sort_keys=False))
