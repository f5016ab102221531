"""Configuration: YAML files under configs/ with ``inherit_from``, typed dataclasses, overrides."""

from semslam.config.loader import CONFIG_DIR, config_to_dict, load_config, parse_overrides
from semslam.config.schema import Config

__all__ = ["CONFIG_DIR", "Config", "config_to_dict", "load_config", "parse_overrides"]
