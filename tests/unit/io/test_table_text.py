"""Tables and documents written fast are the text pandas and json write (known answers)."""

import json

import numpy as np
import pandas as pd
import pytest

from drakehand.io.results_files import write_points_trc
from drakehand.io.table_text import delimited, json_text


@pytest.fixture
def table():
    rng = np.random.default_rng(0)
    a = rng.normal(0, 50, (40, 5)) * 10.0 ** rng.integers(-8, 8, (40, 5))
    a[3, 1], a[7, 4], a[9, 0], a[9, 2] = np.nan, np.inf, -np.inf, -0.0
    data = {"time": np.arange(40) / 30}
    data.update({f"c{i}": a[:, i] for i in range(5)})
    data["frame_ok"] = rng.uniform(size=40) > 0.3
    data["n"] = rng.integers(-5, 5, 40)
    return pd.DataFrame(data)


@pytest.mark.parametrize("sep, float_format, na_rep", [(",", "%.6g", ""), ("\t", "%.6f", "NaN")])
def test_a_table_is_written_as_pandas_writes_it(table, sep, float_format, na_rep):
    assert delimited(table, sep=sep, float_format=float_format, na_rep=na_rep) == table.to_csv(
        index=False, sep=sep, float_format=float_format, na_rep=na_rep)


def test_a_column_of_text_is_refused(table):
    with pytest.raises(ValueError, match="column 'name' is object"):
        delimited(table.assign(name="a"))


def test_marker_files_write_each_value_as_before(tmp_path):
    rng = np.random.default_rng(1)
    points = rng.normal(0, 0.3, (6, 2, 3))
    points[1, 0, 2], points[4, 1, 0] = np.nan, np.inf
    times = np.arange(6) / 60
    text = write_points_trc(["a", "b"], times, points, tmp_path / "m.trc").read_text().splitlines()
    for f, line in enumerate(text[6:]):  # value by value, as the file has always been written
        values = ["NaN" if not np.isfinite(v) else f"{v:.4f}" for v in 1e3 * points[f].ravel()]
        assert line == f"{f + 1}\t{times[f]:.6f}\t" + "\t".join(values)
    assert len(text) == 6 + 6


def test_a_document_reads_back_as_itself_with_a_list_of_numbers_a_line():
    document = {"schema": "x", "empty": {}, "values": [1.5, None, -2], "rows": [[1.0, 2.0], [None, 3.25]],
                "recordings": [{"name": "r\"1", "times": [0.0, 0.1], "nested": {"k": [[1]]}}], "none": None,
                "blank": []}
    text = json_text(document)
    assert json.loads(text) == document
    assert "\n  [1.0, 2.0],\n  [null, 3.25]\n" in text and '"values": [1.5, null, -2]' in text
    with pytest.raises(ValueError, match="Out of range float values"):
        json_text({"a": [float("nan")]})
