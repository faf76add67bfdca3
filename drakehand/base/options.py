"""String options: each is a ``Literal`` type, and one check refuses a value outside it.

A config dataclass types a string option as a ``Literal`` and calls :func:`check_choices` first in
its ``__post_init__``; a function checks its string arguments with :func:`check_choice` at its
entry. Either way a wrong value is one line naming the field, the value and what was expected::

    solver: expected one of ['lm', 'ceres', 'snopt', 'ipopt', 'al'], got 'newton'
"""

from __future__ import annotations

import dataclasses
import functools
import types
import typing
from typing import Any, Literal


def choices(kind: Any) -> tuple:
    """The values a ``Literal`` type allows (``Literal["a", "b"]`` -> ``("a", "b")``; nested
    literals are flattened; for ``Literal[...] | None``, the literal's values and None)."""
    origin = typing.get_origin(kind)
    if origin is Literal:
        out: list = []
        for arg in typing.get_args(kind):
            out += list(choices(arg)) if typing.get_origin(arg) is Literal else [arg]
        return tuple(out)
    if origin in (typing.Union, types.UnionType):
        out = []
        for arg in typing.get_args(kind):
            out += [None] if arg is type(None) else list(choices(arg))
        return tuple(out)
    raise TypeError(f"expected a Literal type, got {kind!r}")


def check_choice(name: str, value: Any, allowed: Any, *, note: str = "") -> None:
    """Raise ValueError ``"<name>: expected one of [...], got <value>"`` (then `` (<note>)``) unless
    ``value`` is one of ``allowed``: a ``Literal`` type or a sequence of values."""
    options = choices(allowed) if is_literal(allowed) else tuple(allowed)
    if not any(isinstance(value, type(option)) and value == option for option in options):
        listed = [o for o in options if o is not None]
        message = f"{name}: expected one of {listed}" + (" or None" if None in options else "")
        raise ValueError(message + f", got {value!r}" + (f" ({note})" if note else ""))


def check_choices(instance: Any) -> None:
    """:func:`check_choice` of every ``Literal``-typed field of a dataclass instance."""
    for name, allowed in literal_fields(type(instance)):
        check_choice(name, getattr(instance, name), allowed)


@functools.lru_cache(maxsize=None)
def literal_fields(cls: type) -> tuple[tuple[str, Any], ...]:
    """(field name, its ``Literal`` type) of each such field of a dataclass, in field order."""
    hints = typing.get_type_hints(cls)
    return tuple((f.name, hints[f.name]) for f in dataclasses.fields(cls) if is_literal(hints[f.name]))


def is_literal(kind: Any) -> bool:
    """True for a ``Literal`` type (or ``Literal[...] | None``)."""
    origin = typing.get_origin(kind)
    if origin is Literal:
        return True
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(kind) if a is not type(None)]
        return bool(args) and all(typing.get_origin(a) is Literal for a in args)
    return False

