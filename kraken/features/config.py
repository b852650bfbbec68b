"""Featurizer configuration files (configs/featurize/*.toml) -> FeaturizeConfig, checked.

    from kraken.features.config import load_featurize_config
    config = load_featurize_config("configs/featurize/200px.toml")    # a FeaturizeConfig

A file has two tables, [raster] (kraken.raster.RasterConfig) and [agents]
(kraken.features.AgentConfig); a field left out keeps its default, so an empty file is the
default config (configs/featurize/default.toml lists every field with its default and what it
means). Unknown tables or fields and values of the wrong type are errors that name the file and
the field: a typo must not silently fall back to a default, since the config decides every
sample's bytes (and the config hash recorded in the manifest and each sample's meta).
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

from kraken.errors import UserError
from kraken.features.agents import AgentConfig
from kraken.features.sample import ContentsConfig, FeaturizeConfig
from kraken.raster import RasterConfig
from kraken.scene import SignalState
from kraken.tomlfile import read_toml

__all__ = ["featurize_config_from_dict", "load_featurize_config"]

_TABLES = {"raster": RasterConfig, "agents": AgentConfig, "contents": ContentsConfig}


def _value(where: str, default, value):
    """`value` converted to the type of the field's `default`, or ValueError naming `where`."""
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise ValueError(f"{where} should be true or false, got {value!r}")
        return value
    if isinstance(default, int):
        if isinstance(value, bool) or not isinstance(value, int):
            raise ValueError(f"{where} should be an integer, got {value!r}")
        return value
    if isinstance(default, float):
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise ValueError(f"{where} should be a number, got {value!r}")
        return float(value)  # 1 and 1.0 are one config (and one config hash)
    if isinstance(default, tuple):  # unavailable_states: SignalState names or codes
        if not isinstance(value, list):
            raise ValueError(f"{where} should be a list of SignalState names, got {value!r}")
        names = SignalState.__members__
        states = []
        for v in value:
            if isinstance(v, str) and v in names:
                states.append(names[v])
            elif isinstance(v, int) and not isinstance(v, bool) and v in SignalState._value2member_map_:
                states.append(SignalState(v))
            else:
                raise ValueError(f"{where} should hold SignalState names ({', '.join(names)}), got {v!r}")
        return tuple(states)
    raise TypeError(f"{where}: no TOML conversion for a field of type {type(default).__name__}")


def featurize_config_from_dict(data: dict, where: str = "featurize config") -> FeaturizeConfig:
    """A FeaturizeConfig from the dict form of a config file ({"raster": {...}, "agents": {...}}).

    Raises:
      ValueError: an unknown table or field, a value of the wrong type, or one the config's own
        checks refuse; the message starts with `where` and names the field.
    """
    unknown = sorted(set(data) - set(_TABLES))
    if unknown:
        raise ValueError(f"{where}: unknown table(s) {unknown}; known: {sorted(_TABLES)}")
    parts = {}
    for table, cls in _TABLES.items():
        values = data.get(table, {})
        if not isinstance(values, dict):
            raise ValueError(f"{where}: {table} should be a table ([{table}]), got {values!r}")
        defaults = {f.name: getattr(cls(), f.name) for f in dataclasses.fields(cls)}
        unknown = sorted(set(values) - set(defaults))
        if unknown:
            raise ValueError(
                f"{where}: unknown field(s) {', '.join(f'{table}.{k}' for k in unknown)}; "
                f"known: {', '.join(f'{table}.{k}' for k in defaults)}"
            )
        fields = {k: _value(f"{where}: {table}.{k}", defaults[k], v) for k, v in values.items()}
        try:
            parts[table] = cls(**fields)
        except ValueError as err:  # the dataclass's own range checks
            raise ValueError(f"{where}: [{table}] {err}") from None
    return FeaturizeConfig(**parts)


def load_featurize_config(path: str | Path) -> FeaturizeConfig:
    """Reads a featurizer config file (TOML; see the module docstring).

    Raises:
      FileNotFoundError: no file at `path`.
      UserError: not TOML, or a field that featurize_config_from_dict refuses; names the file.
    """
    data = read_toml(path, "featurize config")
    try:
        return featurize_config_from_dict(data, str(path))
    except ValueError as err:  # the message names the file and the field: the user's file
        raise UserError(str(err)) from err
