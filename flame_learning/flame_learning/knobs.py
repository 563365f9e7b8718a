"""Knobs: the settings of a run, each declared once, as a field of the typed config it sets.

A knob is a dataclass field with its help text, what a valid value is, and whether an experiment may
sweep it (an axis). The configs that hold knobs — `PolicyConfig`, `TrainConfig`, `EvaluationProtocol`,
and the fleet and attack parts of a preset — check their values from these declarations, and
`./flame demo` / `./flame experiment` build their flags from them (flame_bringup.presets), so a new
knob is one field in one place (docs/ARCHITECTURE.md, "Presets and knobs").
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

_KNOB = "flame_knob"


@dataclass(frozen=True)
class Knob:
    name: str = ""                 # the field's name and default; filled in by `knobs`
    default: Any = None
    help: str = ""
    flag: str = ""                 # the command line's --flag and the experiment axis ('' : from the name)
    kind: type = int               # the command line's type for a value
    valid: Callable[[Any], bool] | None = None
    expect: str = ""               # what `valid` accepts, for the message when it does not
    choices: tuple | None = None
    axis: bool = False             # `./flame experiment` may take several values (an ablation axis)
    cli: bool = True               # whether the command line offers it

    @property
    def option(self) -> str:
        return "--" + (self.flag or self.name.replace("_", "-"))

    @property
    def axis_name(self) -> str:
        """The name of the axis in an experiment's cell names and tables (`demos` for demos_per_client)."""
        return (self.flag or self.name).replace("-", "_")

    @property
    def expectation(self) -> str:
        """What a valid value is, in words."""
        return f"one of {', '.join(map(str, self.choices))}" if self.choices is not None else self.expect

    def accepts(self, value) -> bool:
        if self.choices is not None:
            return value in self.choices
        try:
            return value is None or self.valid is None or bool(self.valid(value))
        except TypeError:  # a value of another type (a string for a number, say)
            return False


def knob(default, help: str, *, flag: str = "", kind: type | None = None, valid=None, expect: str = "",
         choices=None, axis: bool = False, cli: bool = True):
    """A dataclass field that is a knob (the arguments are `Knob`'s)."""
    kind = kind or type(default)
    return dataclasses.field(default=default, metadata={_KNOB: Knob(
        help=help, flag=flag, kind=kind, valid=valid, expect=expect,
        choices=tuple(choices) if choices is not None else None, axis=axis, cli=cli)})


def knobs(config_type) -> Iterator[Knob]:
    """The knobs of a config dataclass (a class or an instance), in declaration order."""
    for f in dataclasses.fields(config_type):
        declared = f.metadata.get(_KNOB)
        if declared is not None:
            yield dataclasses.replace(declared, name=f.name, default=f.default)


def knob_values(config) -> dict:
    """The knobs' values of a config instance, by name."""
    return {k.name: getattr(config, k.name) for k in knobs(config)}


def check_knobs(config) -> None:
    """Raise ValueError naming every knob of `config` whose value is not valid."""
    problems = [f"{k.name} must be {k.expectation}, got {value!r}" for k in knobs(config)
                if not k.accepts(value := getattr(config, k.name))]
    if problems:
        raise ValueError("; ".join(problems))


# Common checks, with the words their messages use.
def at_least(low):
    return dict(valid=lambda v: v >= low, expect=f"at least {low}")


def positive_finite():
    return dict(valid=lambda v: v == v and v > 0 and v != float("inf"), expect="a finite number above 0")


def non_negative_finite():
    return dict(valid=lambda v: v == v and v >= 0 and v != float("inf"), expect="a finite number, 0 or above")


def between(low, high):
    return dict(valid=lambda v: low <= v <= high, expect=f"between {low} and {high}")
