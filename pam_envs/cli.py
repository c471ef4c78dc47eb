"""Command lines from frozen argument dataclasses (``EvaluateArgs``, ``TrainArgs``): one option per field."""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from dataclasses import fields
from typing import Any, TypeVar

__all__ = ["parse_dataclass"]

T = TypeVar("T")


def parse_dataclass(cls: type[T], argv: Sequence[str] | None, prog: str, description: str | None) -> T:
    """Parse ``argv`` into an instance of the dataclass ``cls``.

    Each field ``some_name`` becomes ``--some-name`` with the help text in its
    ``metadata["help"]``: a bool that defaults to False is a switch, one that
    defaults to True is switched off by ``--no-some-name``; a tuple takes one
    or more values; ``int`` and ``float`` annotations convert.
    """
    parser = argparse.ArgumentParser(prog=prog, description=description, formatter_class=argparse.RawDescriptionHelpFormatter)
    for item in fields(cls):  # type: ignore[arg-type]
        flag = "--" + item.name.replace("_", "-")
        help_text = f"{item.metadata.get('help', '')} (default: {item.default})"
        annotation = str(item.type)
        options: dict[str, Any] = {"dest": item.name, "help": help_text}
        if annotation == "bool":
            if item.default:
                options["help"] = f"turn off: {item.metadata.get('help', item.name)}"
                parser.add_argument("--no-" + item.name.replace("_", "-"), action="store_false", **options)
            else:
                parser.add_argument(flag, action="store_true", **options)
            continue
        if annotation.startswith("tuple"):
            options["nargs"] = "+"
        elif annotation.startswith("int"):
            options["type"] = int
        elif annotation.startswith("float"):
            options["type"] = float
        parser.add_argument(flag, default=item.default, **options)
    values = vars(parser.parse_args(argv))
    for item in fields(cls):  # type: ignore[arg-type]
        if str(item.type).startswith("tuple"):
            values[item.name] = tuple(values[item.name])
    return cls(**values)
