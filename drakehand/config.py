"""Method configuration files: TOML sections loaded strictly into the typed option dataclasses.

Defaults live in the dataclasses only (``TwoStageConfig``, ``EndToEndConfig`` and their sections);
a file sets what it changes. Unknown keys and wrong types are errors naming the file and field::

    [two_stage.triangulation]
    reprojection_threshold_px = 12.0

    [two_stage.ik]
    solver = "snopt"
    lock_thorax_after_frames = 10

    [end_to_end]
    smoothness_weight = 50.0
    [end_to_end.loss]
    kind = "cauchy"
    scale_px = 8.0
"""

from __future__ import annotations

import collections.abc
import dataclasses
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path

from drakehand.fit.problem import EndToEndConfig
from drakehand.strict_toml import TableReader, load_toml
from drakehand.twostage.pipeline import TwoStageConfig


@dataclass(frozen=True)
class MethodsConfig:
    two_stage: TwoStageConfig = field(default_factory=TwoStageConfig)
    end_to_end: EndToEndConfig = field(default_factory=EndToEndConfig)


def load_methods_config(path: str | Path | None) -> MethodsConfig:
    """Read a methods TOML (``None``: all defaults)."""
    if path is None:
        return MethodsConfig()
    root = TableReader(load_toml(path), str(path))
    config = dataclass_from_table(MethodsConfig, root)
    return config


def dataclass_from_table(cls, table: TableReader):
    """Build ``cls`` from a table: fields absent keep their defaults; nested dataclasses are
    sub-tables; unknown keys raise ValueError naming the file and field."""
    hints = typing.get_type_hints(cls)
    values = {}
    for f in dataclasses.fields(cls):
        if not f.init or f.name not in table:
            continue
        kind = hints[f.name]
        if dataclasses.is_dataclass(kind):
            values[f.name] = dataclass_from_table(kind, table.table(f.name))
        else:
            values[f.name] = _convert(table, f.name, kind)
    table.finish()
    try:
        return cls(**values)
    except ValueError as error:
        raise ValueError(f"{table.where}: {error}") from None


def _convert(table: TableReader, key: str, kind):
    origin = typing.get_origin(kind)
    args = typing.get_args(kind)
    if kind is bool:
        return table.bool(key)
    if kind is int:
        return table.int(key)
    if kind is float:
        return table.float(key)
    if kind is str:
        return table.str(key)
    if origin in (typing.Union, types.UnionType) and type(None) in args:  # X | None: TOML has no null
        inner = next(a for a in args if a is not type(None))
        return _convert(table, key, inner)
    if origin is tuple:
        value = table.raw(key)
        if not isinstance(value, list) or len(value) != len(args):
            raise ValueError(f"{table.file}: {table.path}.{key}: expected {len(args)} values, got {value!r}")
        return tuple(float(v) if a is float else v for v, a in zip(value, args))
    if origin in (dict, collections.abc.Mapping):
        value = table.raw(key)
        if not isinstance(value, dict) or not all(isinstance(v, (int, float)) for v in value.values()):
            raise ValueError(f"{table.file}: {table.path}.{key}: expected a table of numbers, got {value!r}")
        return {str(k): float(v) for k, v in value.items()}
    raise ValueError(f"{table.file}: {table.path}.{key}: unsupported option type {kind}")
