"""Dataclasses back from the plain dicts of a saved env spec.

Gymnasium's ``EnvSpec.to_json`` writes ``gym.make``'s keyword arguments with ``dataclasses.asdict``: a
``PAMParams`` or a ``Sine`` becomes a dict of its fields, tuples become lists, nested dataclasses (a ``Tuning``
with its ``Weights``) nested dicts. :func:`rebuild` turns such a dict back into the dataclass, so that
``gym.make(EnvSpec.from_json(env.spec.to_json()))`` makes the same env.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable, Mapping
from typing import Any

__all__ = ["matching", "rebuild"]


def _tuples(value: Any) -> Any:
    if isinstance(value, (list, tuple)):
        return tuple(_tuples(v) for v in value)
    return value


def rebuild(cls: type, mapping: Mapping[str, Any], nested: Iterable[type] = ()) -> Any:
    """``cls(**mapping)`` with lists as tuples and the dicts of the ``nested`` dataclasses as those dataclasses.

    Parameters
    ----------
    cls : type
        A dataclass.
    mapping : mapping
        Its fields, as ``dataclasses.asdict`` wrote them (fields that are not ``__init__`` arguments are dropped).
    nested : iterable of type
        Dataclasses a field may hold (a field annotated with the class's name and given as a dict becomes one).

    Returns
    -------
    object
        An instance of ``cls``.

    Raises
    ------
    TypeError
        For a key that is no field of ``cls``, naming the fields.
    """
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(mapping) - set(fields))
    if unknown:
        raise TypeError(f"{cls.__name__} has no field {unknown[0]!r}; its fields are {sorted(fields)}")
    kinds = {kind.__name__: kind for kind in nested}
    arguments = {}
    for name, value in mapping.items():
        if not fields[name].init:
            continue
        annotation = str(fields[name].type)
        kind = next((k for n, k in kinds.items() if n in annotation), None)
        arguments[name] = rebuild(kind, value, nested) if kind is not None and isinstance(value, Mapping) else _tuples(value)
    return cls(**arguments)


def matching(classes: Iterable[type], mapping: Mapping[str, Any]) -> type | None:
    """The one dataclass among ``classes`` whose fields are exactly the mapping's keys, or None.

    Parameters
    ----------
    classes : iterable of type
    mapping : mapping

    Returns
    -------
    type or None
    """
    found = [cls for cls in classes if {f.name for f in dataclasses.fields(cls)} == set(mapping)]
    return found[0] if len(found) == 1 else None
