"""Where an argparse Namespace ends: a command's parsed flags as the typed options (a frozen
dataclass whose field names are the flags' destinations) of the library function it runs."""
from __future__ import annotations

import argparse
from dataclasses import fields
from typing import TYPE_CHECKING, TypeVar

if TYPE_CHECKING:
    from _typeshed import DataclassInstance

T = TypeVar('T', bound='DataclassInstance')


def options_from(cls: type[T], args: argparse.Namespace, **overrides) -> T:
    """`cls` from the values of `args` named like its fields (lists as tuples), then `overrides`;
    a field the command's parser does not define keeps its default."""
    parsed = vars(args)
    values = {f.name: tuple(parsed[f.name]) if isinstance(parsed[f.name], list) else parsed[f.name]
              for f in fields(cls) if f.name in parsed}
    return cls(**{**values, **overrides})
