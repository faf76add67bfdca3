"""Strict reading of TOML tables: every missing, unknown or ill-typed field is a ValueError that
names the file and the field (``file.toml: [cam_1].matrix: expected 3x3 numbers, got ...``)."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any, Sequence

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - exercised on Python 3.10 only
    import tomli as tomllib

_MISSING = object()


def load_toml(path: str | Path) -> dict:
    """Parse a TOML file; raises ValueError naming the file on a syntax error or a missing file."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            return tomllib.load(f)
    except FileNotFoundError:
        raise ValueError(f"{path}: file not found") from None
    except tomllib.TOMLDecodeError as error:
        raise ValueError(f"{path}: not valid TOML: {error}") from None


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

    def str(self, key: str, default: Any = _MISSING) -> str:
        value = self.raw(key, default)
        if not isinstance(value, str):
            raise ValueError(f"{self._field(key)}: expected a string, got {value!r}")
        return value

    def choice(self, key: str, options: Sequence[str], default: Any = _MISSING) -> str:
        value = self.str(key, default)
        if value not in options:
            raise ValueError(f"{self._field(key)}: expected one of {list(options)}, got {value!r}")
        return value

    def float(self, key: str, default: Any = _MISSING) -> float:
        value = self.raw(key, default)
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ValueError(f"{self._field(key)}: expected a number, got {value!r}")
        return float(value)

    def int(self, key: str, default: Any = _MISSING) -> int:
        value = self.raw(key, default)
        if isinstance(value, bool) or not isinstance(value, int):
            raise ValueError(f"{self._field(key)}: expected an integer, got {value!r}")
        return value

    def bool(self, key: str, default: Any = _MISSING) -> bool:
        value = self.raw(key, default)
        if not isinstance(value, bool):
            raise ValueError(f"{self._field(key)}: expected true or false, got {value!r}")
        return value

    def str_list(self, key: str, default: Any = _MISSING) -> list[str]:
        value = self.raw(key, default)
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
            or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value)
        ):
            raise ValueError(f"{self._field(key)}: expected {n} numbers, got {value!r}")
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

    def finish(self) -> None:
        """Raise ValueError if the table holds fields that were never read (unknown keys)."""
        unknown = [k for k in self._data if k not in self._read]
        if unknown:
            known = sorted(self._read)
            raise ValueError(f"{self.where}: unknown field(s) {unknown}; known fields: {known}")
