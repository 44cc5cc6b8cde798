"""The keys of a config schema, walked over its dataclasses, for the tests that hold every key to its documentation
and to its consumer."""

from __future__ import annotations

import collections.abc
import dataclasses
import typing
from collections.abc import Iterator

CAMERA = "<id>"
"""Stands for a key of a table of tables (``detect.cameras.<id>.mask``)."""


def leaves(cls: type, prefix: str = "") -> Iterator[tuple[str, type, str]]:
    """``(key path, dataclass, field name)`` of every key of the config dataclass ``cls`` that holds a value, not a
    table: a table's keys are walked (``detect.threshold_dn``), an array of tables' keys as ``capture.cameras[].id``
    and a table of tables' as ``detect.cameras.<id>.mask``."""
    hints = typing.get_type_hints(cls)
    for field in dataclasses.fields(cls):
        path = f"{prefix}{field.name}"
        tp, args = hints[field.name], typing.get_args(hints[field.name])
        if dataclasses.is_dataclass(tp):
            yield from leaves(tp, f"{path}.")
        elif (
            typing.get_origin(tp) is tuple
            and len(args) == 2
            and args[1] is Ellipsis
            and dataclasses.is_dataclass(args[0])
        ):
            yield from leaves(args[0], f"{path}[].")
        elif typing.get_origin(tp) in (dict, collections.abc.Mapping) and dataclasses.is_dataclass(args[1]):
            yield from leaves(args[1], f"{path}.{CAMERA}.")
        else:
            yield path, cls, field.name


def tables(cls: type) -> Iterator[type]:
    """The dataclasses that hold the keys of ``cls`` (:func:`leaves`), each once."""
    seen = []
    for _, owner, _ in leaves(cls):
        if owner not in seen:
            seen.append(owner)
            yield owner


def values(obj: object, path: str) -> list:
    """The values at ``path`` (a key path as :func:`leaves` writes it) in the config ``obj``: one per element of the
    arrays of tables and per table of the tables of tables on the way (none when they are empty)."""
    found = [obj]
    for part in path.split("."):
        if part == CAMERA:
            found = [table for tables_ in found for table in tables_.values()]
        elif part.endswith("[]"):
            found = [table for o in found for table in getattr(o, part[:-2])]
        else:
            found = [getattr(o, part) for o in found]
    return found
