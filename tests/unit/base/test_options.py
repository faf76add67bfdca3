"""String options: a ``Literal`` type gives the values, and one check refuses any other value with
one line naming the field, the value and what was expected."""

from dataclasses import dataclass
from typing import Literal

import pytest

from drakehand.base.options import check_choice, check_choices, choices, is_literal
from drakehand.base.strict_toml import TableReader, dataclass_from_table

Kind = Literal["huber", "cauchy"]


@dataclass(frozen=True)
class Options:
    kind: Kind = "huber"
    side: Literal["right", "left"] | None = None
    name: str = "free text"

    def __post_init__(self):
        check_choices(self)


def test_choices_of_literal_types():
    assert choices(Kind) == ("huber", "cauchy")
    assert choices(Literal[Kind, "none"]) == ("huber", "cauchy", "none")
    assert choices(Literal["a"] | None) == ("a", None)
    assert is_literal(Kind) and is_literal(Literal["a"] | None) and not is_literal(str)
    with pytest.raises(TypeError):
        choices(str)


def test_one_line_naming_the_field_the_value_and_the_choices():
    check_choice("kind", "cauchy", Kind)
    check_choice("unit", "mm", {"m": 1.0, "mm": 1e-3})  # (a mapping: its keys)
    with pytest.raises(ValueError, match=r"^kind: expected one of \['huber', 'cauchy'\], got 'tukey'$"):
        check_choice("kind", "tukey", Kind)
    with pytest.raises(ValueError, match=r"^solver: expected one of \['snopt'\], got 'al' \(see elsewhere\)$"):
        check_choice("solver", "al", ("snopt",), note="see elsewhere")
    with pytest.raises(ValueError, match=r"^side: expected one of \['right', 'left'\] or None, got 'both'$"):
        check_choice("side", "both", Literal["right", "left"] | None)
    with pytest.raises(ValueError, match=r"^kind: expected one of \['huber', 'cauchy'\], got 3$"):
        check_choice("kind", 3, Kind)


def test_a_dataclass_checks_every_literal_field():
    assert Options(kind="cauchy", side=None, name="anything").kind == "cauchy"
    with pytest.raises(ValueError, match=r"^kind: expected one of \['huber', 'cauchy'\], got 'l2'$"):
        Options(kind="l2")
    with pytest.raises(ValueError, match=r"^side: expected one of \['right', 'left'\] or None, got 'up'$"):
        Options(side="up")


def test_a_literal_field_is_read_from_toml_as_a_string_and_checked_by_the_dataclass():
    assert dataclass_from_table(Options, TableReader({"kind": "cauchy"}, "c.toml")).kind == "cauchy"
    with pytest.raises(ValueError, match=r"^c\.toml: kind: expected one of \['huber', 'cauchy'\], got 'l2'$"):
        dataclass_from_table(Options, TableReader({"kind": "l2"}, "c.toml"))
    with pytest.raises(ValueError, match=r"^c\.toml: kind: expected a string, got 2$"):
        dataclass_from_table(Options, TableReader({"kind": 2}, "c.toml"))
