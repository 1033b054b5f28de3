"""Configuration files (YAML): loading with defaults, and the simulator they describe."""

from __future__ import annotations

import copy
from pathlib import Path

import yaml

DEFAULT_CONFIG = Path(__file__).resolve().parents[1] / "configs" / "paper.yaml"


class ConfigError(ValueError):
    """A configuration file is missing or malformed."""


def load_config(path: str | Path | None = None) -> dict:
    """Read a YAML configuration; sections missing from it fall back to configs/paper.yaml."""
    path = Path(path) if path is not None else DEFAULT_CONFIG
    if not path.exists():
        raise ConfigError(f"{path}: no such configuration file")
    try:
        config = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as err:
        raise ConfigError(f"{path}: not valid YAML ({err})") from None
    if not isinstance(config, dict):
        raise ConfigError(f"{path}: expected a mapping of sections at the top level")
    if path.resolve() != DEFAULT_CONFIG.resolve() and DEFAULT_CONFIG.exists():
        base = yaml.safe_load(DEFAULT_CONFIG.read_text())
        for section, defaults in base.items():
            if isinstance(defaults, dict):
                config[section] = {**copy.deepcopy(defaults), **(config.get(section) or {})}
            else:
                config.setdefault(section, defaults)
    return config
