"""Config from a YAML file and ``--set`` items, validated; back to a dict or YAML.

:func:`load_config` starts from the defaults of :class:`PipelineConfig`, applies the file, then
each ``--set section.key=value`` (parsed as YAML), converts every value to its field's type and
validates the result (:func:`caelo_graph.config.rules.validate_config`); an unknown key, a bad
value or a bad file is a one-line :class:`ConfigError`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable
from dataclasses import fields, is_dataclass
from pathlib import Path
from typing import Any

import yaml

from caelo_graph.config.rules import first_line, coerce, field_hints, validate_config, yaml_value
from caelo_graph.config.sections import DataConfig, PipelineConfig
from caelo_graph.errors import ConfigError


def _apply(obj: Any, overrides: dict[str, Any], prefix: str = "") -> Any:
    known = {f.name: f for f in fields(obj)}
    hints = field_hints(type(obj))
    changes: dict[str, Any] = {}
    for key, value in overrides.items():
        where = f"{prefix}{key}"
        if key not in known:
            raise ConfigError(f"unknown config key '{where}' (known: {', '.join(known)})")
        current = getattr(obj, key)
        if is_dataclass(current):
            if not isinstance(value, dict):
                raise ConfigError(f"config section '{where}' must be a mapping")
            changes[key] = _apply(current, value, where + ".")
        else:
            changes[key] = coerce(value, hints[key], f"config {where}")
    return dataclasses.replace(obj, **changes)


def _set_key(item: str) -> str:
    return item.split("=", 1)[0].strip()


def parse_set(items: list[str] | None) -> dict[str, Any]:
    """``["a.b=v", ...]`` -> nested dict; values parsed as YAML scalars."""
    out: dict[str, Any] = {}
    for item in items or []:
        if "=" not in item:
            raise ConfigError(f"--set expects key=value, got '{item}'")
        key, raw = _set_key(item), item.split("=", 1)[1]
        node = out
        parts = key.split(".")
        for p in parts[:-1]:
            child = node.setdefault(p, {})
            if not isinstance(child, dict):
                raise ConfigError(f"--set {item}: '{p}' was already given a value")
            node = child
        node[parts[-1]] = yaml_value(raw, f"--set {key}") if raw.strip() else ""
    return out


def _read_yaml(path: Path) -> dict[str, Any]:
    """The mapping in a UTF-8 YAML file (a leading BOM is dropped)."""
    if path.is_dir():
        raise ConfigError(f"{path}: is a directory, not a config file")
    if not path.is_file():
        raise ConfigError(f"{path}: config file not found")
    try:
        raw = path.read_bytes()
    except OSError as err:
        raise ConfigError(f"{path}: cannot read ({err.strerror or err})") from err
    try:
        text = raw.decode("utf-8").removeprefix("\ufeff")
    except UnicodeDecodeError as err:
        at = err.start
        raise ConfigError(f"{path}: not UTF-8 text (byte 0x{raw[at]:02x} at offset {at})") from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as err:
        raise ConfigError(f"{path}: not valid YAML ({first_line(err)})") from err
    except RecursionError:
        raise ConfigError(f"{path}: not a config file (YAML nested too deeply to read)") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: top level must be a mapping")
    return data


def load_config(path: str | Path | None = None, overrides: list[str] | None = None) -> PipelineConfig:
    """Defaults, then the YAML file at ``path`` (if any), then ``--set`` overrides, validated.

    Every value is checked here (:func:`validate_config`), before any stage runs, and
    ``model.device="auto"`` is resolved; a bad key, value or file is a :class:`ConfigError`.
    """
    cfg = PipelineConfig()
    if path is not None:
        cfg = _apply(cfg, _read_yaml(Path(path)))
    return validate_config(_apply(cfg, parse_set(overrides)))


def explicit_vertical_correction(cfg: PipelineConfig, sets: Iterable[str] = ()) -> float | None:
    """``data.vertical_correction_deg`` when the user set it, else None (then each reader's own
    default applies: KITTI's 0.22 deg to a KITTI tree, 0 to a tree written by ``synth``, a bag or
    a folder). Set means: named by one of the ``--set`` items ``sets`` (any value, 0.22 too), or
    differing from the default (a config file or a ``--set``); a copy of the bundled default.yaml,
    which names every key, does not turn KITTI's fix on for a bag."""
    value = cfg.data.vertical_correction_deg
    named = any(_set_key(item) == "data.vertical_correction_deg" for item in sets)
    return value if named or value != DataConfig().vertical_correction_deg else None


def config_to_dict(cfg: Any) -> dict[str, Any]:
    """A config (or one section) as nested plain dicts, tuples as lists, in field order."""
    out = {}
    for f in fields(cfg):
        v = getattr(cfg, f.name)
        out[f.name] = config_to_dict(v) if is_dataclass(v) else (list(v) if isinstance(v, tuple) else v)
    return out


def config_yaml(cfg: PipelineConfig) -> str:
    """``cfg`` as the YAML text ``dump-config`` prints and results folders keep (field order)."""
    return yaml.safe_dump(config_to_dict(cfg), sort_keys=False)


def dump_config(cfg: PipelineConfig, path: str | Path) -> None:
    Path(path).write_text(config_yaml(cfg))
