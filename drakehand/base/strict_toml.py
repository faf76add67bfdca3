"""Strict reading of TOML tables: every missing, unknown or ill-typed field is a ValueError that
names the file and the field (``file.toml: [cam_1].matrix: expected 3x3 numbers, got ...``).

:func:`dataclass_from_table` fills a typed (frozen) dataclass from a table: options keep their
defaults in the dataclass, a file sets only what it changes."""

from __future__ import annotations

import collections.abc
import dataclasses
import math
import sys
import types
import typing
from pathlib import Path
from typing import Any, Sequence

from drakehand.base.locations import location
from drakehand.base.options import check_choice

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - exercised on Python 3.10 only
    import tomli as tomllib

_MISSING = object()


def load_toml(path: str | Path) -> dict:
    """Parse a TOML file (a path or URL, ``drakehand.base.locations``); raises ValueError naming the
    file on a syntax error or a missing file."""
    path = location(path)
    try:
        with path.open("rb") as f:
            return tomllib.load(f)
    except FileNotFoundError:
        raise ValueError(f"{path}: file not found") from None
    except IsADirectoryError:
        raise ValueError(f"{path}: is a folder, expected a TOML file") from None
    except OSError as error:
        raise ValueError(f"{path}: cannot be read ({error.strerror or error})") from None
    except UnicodeDecodeError:
        raise ValueError(f"{path}: not valid TOML: not UTF-8 text") from None
    except tomllib.TOMLDecodeError as error:
        raise ValueError(f"{path}: not valid TOML: {error}") from None
    except RecursionError:  # arrays nested deeper than the parser follows
        raise ValueError(f"{path}: not valid TOML here: nested deeper than {sys.getrecursionlimit()} levels") from None


class TableReader:
    """Reads fields of one table, remembering which were read; :meth:`finish` rejects the rest."""

    def __init__(self, data: Any, file: str, path: str = ""):
        self.file = file
        self.path = path  # e.g. "[model]" or "[[segments]] #3 ('humerus')"; "" for the root
        if not isinstance(data, dict):
            raise ValueError(f"{self.where}: expected a table, got {type(data).__name__}")
        self._data = data
        self._read: set[str] = set()

    @property
    def where(self) -> str:
        return f"{self.file}: {self.path}" if self.path else self.file

    def __contains__(self, key: str) -> bool:
        return key in self._data

    def keys(self) -> list[str]:
        return list(self._data)

    def raw(self, key: str, default: Any = _MISSING) -> Any:
        self._read.add(key)
        if key not in self._data:
            if default is _MISSING:
                raise ValueError(f"{self._field(key)}: missing field")
            return default
        return self._data[key]

    def _field(self, key: str) -> str:
        return f"{self.file}: {self.path}.{key}" if self.path else f"{self.file}: {key}"

    def _absent(self, key: str, default: Any) -> bool:
        """True when ``key`` is absent and a default was given (the default is returned as is)."""
        self._read.add(key)
        return key not in self._data and default is not _MISSING

    def str(self, key: str, default: Any = _MISSING) -> str:
        if self._absent(key, default):
            return default
        value = self.raw(key)
        if not isinstance(value, str):
            raise ValueError(f"{self._field(key)}: expected a string, got {value!r}")
        return value

    def choice(self, key: str, options: Sequence[str], default: Any = _MISSING) -> str:
        if self._absent(key, default):
            return default
        value = self.str(key)
        check_choice(self._field(key), value, options)
        return value

    def float(self, key: str, default: Any = _MISSING) -> float:
        if self._absent(key, default):
            return default
        value = self.raw(key)
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ValueError(f"{self._field(key)}: expected a number, got {value!r}")
        if not math.isfinite(value):  # TOML's inf and nan: no option means "unbounded" by them
            raise ValueError(f"{self._field(key)}: expected a finite number, got {value!r}")
        return float(value)

    def int(self, key: str, default: Any = _MISSING) -> int:
        if self._absent(key, default):
            return default
        value = self.raw(key)
        if isinstance(value, bool) or not isinstance(value, int):
            raise ValueError(f"{self._field(key)}: expected an integer, got {value!r}")
        return value

    def bool(self, key: str, default: Any = _MISSING) -> bool:
        if self._absent(key, default):
            return default
        value = self.raw(key)
        if not isinstance(value, bool):
            raise ValueError(f"{self._field(key)}: expected true or false, got {value!r}")
        return value

    def str_list(self, key: str, default: Any = _MISSING) -> list[str]:
        if self._absent(key, default):
            return default
        value = self.raw(key)
        if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
            raise ValueError(f"{self._field(key)}: expected a list of strings, got {value!r}")
        return list(value)

    def vector(self, key: str, n: int, *, required: bool = True) -> tuple[float, ...] | None:
        value = self.raw(key, _MISSING if required else None)
        if value is None:
            return None
        if (
            not isinstance(value, list)
            or len(value) != n
            or not all(_is_number(v) for v in value)
        ):
            raise ValueError(f"{self._field(key)}: expected {n} numbers, got {value!r}")
        if not all(math.isfinite(v) for v in value):
            raise ValueError(f"{self._field(key)}: expected finite numbers, got {value!r}")
        return tuple(float(v) for v in value)

    def table(self, key: str, *, required: bool = True) -> "TableReader":
        value = self.raw(key, _MISSING if required else {})
        if not self.path:
            path = f"[{key}]"
        elif self.path.startswith("[") and self.path.endswith("]") and not self.path.startswith("[["):
            path = f"{self.path[:-1]}.{key}]"
        else:
            path = f"{self.path}.{key}"
        return TableReader(value, self.file, path)

    def table_list(self, key: str) -> list["TableReader"]:
        value = self.raw(key, [])
        if not isinstance(value, list):
            raise ValueError(f"{self._field(key)}: expected an array of tables, got {value!r}")
        out = []
        for i, item in enumerate(value):
            name = item.get("name") if isinstance(item, dict) else None
            label = f"[[{key}]] #{i + 1}" + (f" ('{name}')" if name else "")
            out.append(TableReader(item, self.file, label))
        return out

    def finish(self, known: Sequence[str] | None = None) -> None:
        """Raise ValueError if the table holds fields that were never read (unknown keys).

        Args:
            known: every field the table may hold, for the message (default: those read).
        """
        unknown = [k for k in self._data if k not in self._read]
        if unknown:
            listed = sorted(self._read if known is None else known)
            raise ValueError(f"{self.where}: unknown field(s) {unknown}; known fields: {listed}")


def dataclass_from_table(cls, table: TableReader):
    """Build ``cls`` from a table: fields absent keep their defaults; nested dataclasses are
    sub-tables; unknown keys raise ValueError naming the file and field."""
    hints = typing.get_type_hints(cls)
    fields = [f for f in dataclasses.fields(cls) if f.init]
    values = {}
    for f in fields:
        if f.name not in table:
            continue
        kind = hints[f.name]
        if dataclasses.is_dataclass(kind):
            values[f.name] = dataclass_from_table(kind, table.table(f.name))
        else:
            values[f.name] = _convert(table, f.name, kind)
    table.finish(known=[f.name for f in fields])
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
    if kind is str or (typing.get_origin(kind) is typing.Literal and all(isinstance(a, str) for a in args)):
        return table.str(key)  # (a Literal's values are checked by the dataclass: check_choices)
    if origin in (typing.Union, types.UnionType) and type(None) in args:  # X | None: TOML has no null
        inner = next(a for a in args if a is not type(None))
        return _convert(table, key, inner)
    if origin is tuple and all(a is float for a in args):
        return table.vector(key, len(args))
    if origin in (dict, collections.abc.Mapping):
        value = table.raw(key)
        if not isinstance(value, dict) or not all(_is_number(v) for v in value.values()):
            raise ValueError(f"{table._field(key)}: expected a table of numbers, got {value!r}")
        if not all(math.isfinite(v) for v in value.values()):
            raise ValueError(f"{table._field(key)}: expected finite numbers, got {value!r}")
        return {str(k): float(v) for k, v in value.items()}
    raise ValueError(f"{table._field(key)}: unsupported option type {kind}")


def _is_number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)
