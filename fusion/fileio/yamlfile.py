"""YAML files that must hold a mapping (configs, scenarios, calibration files): one reader, one set of
error messages naming the file (and the line, for a syntax error)."""

from __future__ import annotations

from pathlib import Path

import yaml

from fusion.errors import ConfigError


def parse_mapping(text: str, where: str, hint: str = "") -> dict:
    """``text`` as a YAML mapping (empty = ``{}``); errors start with ``where``."""
    try:
        raw = yaml.safe_load(text) or {}
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        loc = f"{where}:{mark.line + 1}" if mark else where
        raise ConfigError(f"{loc}: not valid YAML ({getattr(exc, 'problem', None) or exc})") from None
    if not isinstance(raw, dict):
        raise ConfigError(f"{where}: expected a mapping at the top level{hint}")
    return raw


def read_mapping(path: str | Path, what: str = "file", hint: str = "") -> dict:
    """The YAML mapping in ``path``; a missing file is "``path``: ``what`` not found"."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(f"{path}: {what} not found") from None
    return parse_mapping(text, str(path), hint)
