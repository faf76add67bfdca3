"""Strict TOML reading: every missing, unknown or ill-typed field is an error naming file and field;
typed dataclasses are filled from tables with their defaults kept."""

from dataclasses import dataclass, field
from typing import Mapping

import pytest

from drakehand.base.strict_toml import TableReader, dataclass_from_table, load_toml


def reader(text: str, tmp_path, name="c.toml") -> TableReader:
    path = tmp_path / name
    path.write_text(text)
    return TableReader(load_toml(path), name)


def test_load_toml_errors_name_the_file(tmp_path):
    with pytest.raises(ValueError, match=r"nowhere\.toml: file not found"):
        load_toml(tmp_path / "nowhere.toml")
    (tmp_path / "bad.toml").write_text("a = [1, 2\n")
    with pytest.raises(ValueError, match=r"bad\.toml: not valid TOML"):
        load_toml(tmp_path / "bad.toml")


def test_typed_fields_and_their_messages(tmp_path):
    root = reader('n = 3\nx = 2\nflag = true\nname = "a"\nv = [1, 2.5, 3]\nnames = ["p", "q"]\n'
                  'yes = 1\nkind = "huber"\n', tmp_path)
    assert root.int("n") == 3 and root.float("x") == 2.0 and isinstance(root.float("x"), float)
    assert root.bool("flag") is True and root.str("name") == "a"
    assert root.vector("v", 3) == (1.0, 2.5, 3.0) and root.str_list("names") == ["p", "q"]
    assert root.choice("kind", ("huber", "cauchy")) == "huber"
    with pytest.raises(ValueError, match=r"^c\.toml: yes: expected true or false, got 1$"):
        root.bool("yes")
    with pytest.raises(ValueError, match=r"^c\.toml: flag: expected a number, got True$"):
        root.float("flag")  # a boolean is not a number, although Python says True == 1
    with pytest.raises(ValueError, match=r"^c\.toml: x: expected an integer, got 2\.0$"):
        TableReader({"x": 2.0}, "c.toml").int("x")
    with pytest.raises(ValueError, match=r"^c\.toml: v: expected 2 numbers, got \[1, 2\.5, 3\]$"):
        root.vector("v", 2)
    with pytest.raises(ValueError, match=r"^c\.toml: kind: expected one of \['l2'\], got 'huber'$"):
        root.choice("kind", ("l2",))
    with pytest.raises(ValueError, match=r"^c\.toml: missing: missing field$"):
        root.float("missing")
    assert root.float("missing", default=None) is None


def test_nested_paths_in_messages_and_unknown_fields(tmp_path):
    root = reader('[model]\nname = "m"\n[model.inner]\nk = "x"\n[[items]]\nname = "first"\n'
                  '[[items]]\nname = "second"\nsize = "big"\n', tmp_path)
    model = root.table("model")
    inner = model.table("inner")
    with pytest.raises(ValueError, match=r"^c\.toml: \[model\.inner\]\.k: expected a number, got 'x'$"):
        inner.float("k")
    items = root.table_list("items")
    assert [t.str("name") for t in items] == ["first", "second"]
    with pytest.raises(ValueError, match=r"^c\.toml: \[\[items\]\] #2 \('second'\)\.size: expected a number"):
        items[1].float("size")
    fresh = root.table_list("items")[1]
    fresh.str("name")
    with pytest.raises(ValueError, match=r"unknown field\(s\) \['size'\]; known fields: \['name'\]$"):
        fresh.finish()
    with pytest.raises(ValueError, match=r"^c\.toml: \[model\]: unknown field\(s\) \['inner'\]; "
                                         r"known fields: \['colour', 'name'\]$"):
        partly_read = TableReader({"name": "m", "inner": {}}, "c.toml", "[model]")
        partly_read.str("name")
        partly_read.finish(known=["name", "colour"])
    with pytest.raises(ValueError, match=r"^c\.toml: \[model\.name\]: expected a table, got str$"):
        model.table("name")


@dataclass(frozen=True)
class Inner:
    scale_px: float = 10.0
    kind: str = "huber"

    def __post_init__(self):
        if self.scale_px <= 0:
            raise ValueError(f"scale_px: expected > 0, got {self.scale_px}")


@dataclass(frozen=True)
class Outer:
    iterations: int = 100
    bounds: tuple[float, float] = (0.7, 1.4)
    lock: int | None = None
    weights: Mapping[str, float] = field(default_factory=dict)
    loss: Inner = field(default_factory=Inner)


def test_dataclass_from_table_keeps_defaults_and_checks_everything(tmp_path):
    config = dataclass_from_table(Outer, reader('iterations = 5\nlock = 3\nbounds = [0.5, 2]\n'
                                                '[weights]\nwrist = 2\n[loss]\nscale_px = 4.0\n', tmp_path))
    assert config == Outer(iterations=5, bounds=(0.5, 2.0), lock=3, weights={"wrist": 2.0},
                           loss=Inner(scale_px=4.0))
    assert dataclass_from_table(Outer, reader("", tmp_path)) == Outer()
    with pytest.raises(ValueError, match=r"^c\.toml: unknown field\(s\) \['iteration'\]; known fields: "
                                         r"\['bounds', 'iterations', 'lock', 'loss', 'weights'\]$"):
        dataclass_from_table(Outer, reader("iteration = 5\n", tmp_path))
    with pytest.raises(ValueError, match=r"^c\.toml: bounds: expected 2 numbers, got \['a', 1\]$"):
        dataclass_from_table(Outer, reader('bounds = ["a", 1]\n', tmp_path))
    with pytest.raises(ValueError, match=r"^c\.toml: \[weights\]: expected a table of numbers|"
                                         r"^c\.toml: weights: expected a table of numbers"):
        dataclass_from_table(Outer, reader('weights = {wrist = "heavy"}\n', tmp_path))
    with pytest.raises(ValueError, match=r"^c\.toml: \[loss\]: scale_px: expected > 0, got -1\.0$"):
        dataclass_from_table(Outer, reader("[loss]\nscale_px = -1.0\n", tmp_path))


def test_inf_and_nan_are_refused_wherever_a_number_is_read(tmp_path):
    """TOML spells inf and nan; no option means "unbounded" or "missing" by them (a loss scale of
    inf made a robust fit silently quadratic)."""
    root = reader("s = inf\nn = -inf\nv = [1.0, nan, 2.0]\nw = { a = 1.0, b = nan }\nok = 1e300\n", tmp_path)
    for key in ("s", "n"):
        with pytest.raises(ValueError, match=rf"^c\.toml: {key}: expected a finite number, got -?inf$"):
            root.float(key)
    with pytest.raises(ValueError, match=r"^c\.toml: v: expected finite numbers, got \[1\.0, nan, 2\.0\]$"):
        root.vector("v", 3)
    assert root.float("ok") == 1e300

    @dataclass(frozen=True)
    class Weights:
        w: Mapping[str, float] = field(default_factory=dict)

    with pytest.raises(ValueError, match=r"^c\.toml: w: expected finite numbers, got \{'a': 1\.0, 'b': nan\}$"):
        dataclass_from_table(Weights, reader("w = { a = 1.0, b = nan }\n", tmp_path))


def test_nesting_deeper_than_the_parser_follows_is_a_one_line_error(tmp_path):
    path = tmp_path / "deep.toml"
    path.write_text("a = " + "[" * 100_000 + "]" * 100_000 + "\n")
    with pytest.raises(ValueError, match=r"deep\.toml: not valid TOML here: nested deeper than \d+ levels"):
        load_toml(path)
