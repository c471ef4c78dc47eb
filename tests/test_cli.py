from __future__ import annotations

from dataclasses import dataclass, field

import pytest

from pam_envs.cli import parse_dataclass


@dataclass(frozen=True)
class Example:
    names: tuple[str, ...] = field(default=("a",), metadata={"help": "names"})
    count: int = field(default=1, metadata={"help": "a count"})
    rate: float = field(default=0.5, metadata={"help": "a rate"})
    limit: int | None = field(default=None, metadata={"help": "optional"})
    label: str | None = field(default=None, metadata={"help": "text"})
    switch: bool = field(default=False, metadata={"help": "a switch"})
    progress: bool = field(default=True, metadata={"help": "a bar"})


def test_defaults_and_conversions():
    assert parse_dataclass(Example, [], "x", None) == Example()
    parsed = parse_dataclass(Example, ["--names", "b", "c", "--count", "3", "--rate", "2", "--limit", "7", "--label", "z", "--switch", "--no-progress"], "x", None)
    assert parsed == Example(names=("b", "c"), count=3, rate=2.0, limit=7, label="z", switch=True, progress=False)


def test_a_bad_value_is_refused_by_argparse(capsys):
    with pytest.raises(SystemExit) as stop:
        parse_dataclass(Example, ["--count", "many"], "x", None)
    assert stop.value.code == 2 and "invalid int value: 'many'" in capsys.readouterr().err
