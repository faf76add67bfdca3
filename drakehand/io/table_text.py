"""Long tables and documents as text, fast enough for 10,000-frame recordings.

:func:`delimited` writes a table exactly as ``pandas.DataFrame.to_csv(index=False, sep=..., float_format=...,
na_rep=...)`` does for float, integer and bool columns, a row at a time with one ``%`` format
(pandas formats value by value: 1.5 s for 10,000 rows of 70 columns, against 0.35 s). :func:`json_text`
writes JSON indented one space per level with every list of numbers on one line, so that the C
encoder writes the numbers (``json.dumps(indent=1)`` puts one number a line, in Python: 1.4 s for
700,000 numbers against 0.85 s).
"""

from __future__ import annotations

import json

import numpy as np
import pandas as pd


def delimited(table: pd.DataFrame, *, sep: str = ",", float_format: str = "%.6g", na_rep: str = "") -> str:
    """``table.to_csv(index=False, sep=sep, float_format=float_format, na_rep=na_rep)`` for numeric
    and bool columns (a ValueError for any other)."""
    formats, columns = [], []
    for name in table.columns:
        values = table[name].to_numpy()
        if values.dtype == bool:
            formats.append("%s")
        elif np.issubdtype(values.dtype, np.integer):
            formats.append("%d")
        elif np.issubdtype(values.dtype, np.floating):
            formats.append(float_format)
        else:
            raise ValueError(f"delimited: column '{name}' is {values.dtype}, not numbers")
        columns.append(values.tolist())
    return "\n".join([sep.join(str(c) for c in table.columns)] + formatted_rows(sep.join(formats), zip(*columns),
                                                                               na_rep)) + "\n"


def formatted_rows(row_format: str, rows, na_rep: str) -> list[str]:
    """``row_format % row`` for each row (tuples of numbers and bools), NaN written as ``na_rep``
    (infinities stay ``inf``, as pandas writes them)."""
    out = [row_format % tuple(values) for values in rows]
    return [line.replace("nan", na_rep) if "nan" in line else line for line in out]


def json_text(document, indent: int = 0) -> str:
    """``document`` (dicts, lists, numbers, strings, None) as JSON: one space of indent per level, a
    list of numbers (or a list of such lists: one a line) on one line; NaN and infinities refused."""
    pad = "\n" + " " * (indent + 1)
    end = "\n" + " " * indent
    if isinstance(document, dict):
        if not document:
            return "{}"
        return "{" + ",".join(pad + json.dumps(str(k)) + ": " + json_text(v, indent + 1)
                              for k, v in document.items()) + end + "}"
    if isinstance(document, list) and any(isinstance(v, (dict, list)) for v in document):
        if all(isinstance(v, list) and not any(isinstance(x, (dict, list)) for x in v) for v in document):
            return "[" + ",".join(pad + json.dumps(v, allow_nan=False) for v in document) + end + "]"
        return "[" + ",".join(pad + json_text(v, indent + 1) for v in document) + end + "]"
    return json.dumps(document, allow_nan=False)
