"""YAML files that must hold a mapping (configs, scenarios, calibration files, dataset.yaml): one reader, one
set of error messages naming the file (and the line, for a syntax error or a duplicate key).

A key given twice in one mapping is an error (PyYAML alone keeps the last value silently). A leading UTF-8
byte-order mark is dropped; a file that is not UTF-8 (Latin-1, binary) is named as such.
"""

from __future__ import annotations

from pathlib import Path

import yaml

from fusion.errors import ConfigError


class _UniqueKeyLoader(yaml.SafeLoader):
    """``yaml.SafeLoader`` that refuses a duplicate key in a mapping."""

    def construct_mapping(self, node, deep=False):
        if isinstance(node, yaml.MappingNode):
            seen: dict = {}
            for key_node, _ in node.value:
                if key_node.tag == "tag:yaml.org,2002:merge":
                    continue
                key = self.construct_object(key_node, deep=True)
                try:
                    first = seen.setdefault(key, key_node.start_mark.line + 1)
                except TypeError:  # unhashable key: let PyYAML report it
                    continue
                if first != key_node.start_mark.line + 1:
                    raise yaml.constructor.ConstructorError(
                        None, None, f"duplicate key '{key}' (first on line {first})", key_node.start_mark)
        return super().construct_mapping(node, deep)


def safe_load(text: str):
    """``yaml.safe_load`` that refuses duplicate keys (a :class:`yaml.YAMLError` with the line)."""
    return yaml.load(text, Loader=_UniqueKeyLoader)  # noqa: S506 (a SafeLoader subclass)


def yaml_error_line(exc: yaml.YAMLError) -> int | None:
    mark = getattr(exc, "problem_mark", None)
    return mark.line + 1 if mark is not None else None


def read_text(path: str | Path, what: str = "file") -> str:
    """The text of a UTF-8 file; a missing file, a folder, or bytes that are not UTF-8 are one-line errors."""
    path = Path(path)
    try:
        return path.read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise ConfigError(f"{path}: {what} not found") from None
    except IsADirectoryError:
        raise ConfigError(f"{path}: is a folder, expected a {what}") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{path}: not UTF-8 text (byte 0x{exc.object[exc.start]:02x} at offset {exc.start}); "
                          "binary file or another encoding (save it as UTF-8)") from None


def parse_mapping(text: str, where: str, hint: str = "") -> dict:
    """``text`` as a YAML mapping (empty = ``{}``); errors start with ``where``."""
    try:
        raw = safe_load(text) or {}
    except yaml.YAMLError as exc:
        line = yaml_error_line(exc)
        loc = f"{where}:{line}" if line else where
        raise ConfigError(f"{loc}: not valid YAML ({getattr(exc, 'problem', None) or exc})") from None
    if not isinstance(raw, dict):
        raise ConfigError(f"{where}: expected a mapping at the top level{hint}")
    return raw


def read_mapping(path: str | Path, what: str = "file", hint: str = "") -> dict:
    """The YAML mapping in ``path``; a missing file is "``path``: ``what`` not found"."""
    path = Path(path)
    return parse_mapping(read_text(path, what), str(path), hint)
