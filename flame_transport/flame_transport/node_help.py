"""What `EXE -h` / `EXE --help` prints for a FLAME node: its summary and its parameters, each with its
description, default and range, taken from the same ParameterSpecs the node declares.

The help is read from the command line's own part (before `--ros-args`, or after its `--`), as
ROS tools do: inside `--ros-args` only ROS's arguments are known, and `--help` there is refused.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence

HELP_FLAGS = ("-h", "--help")
ROS_ARGS, ROS_ARGS_END = "--ros-args", "--"


def user_arguments(argv: Sequence[str]) -> list[str]:
    """The arguments outside every `--ros-args … [--]` part (argv[0] excluded)."""
    out, in_ros = [], False
    for arg in argv[1:]:
        if arg == ROS_ARGS:
            in_ros = True
        elif in_ros and arg == ROS_ARGS_END:
            in_ros = False
        elif not in_ros:
            out.append(arg)
    return out


def wants_help(argv: Sequence[str]) -> bool:
    return any(arg in HELP_FLAGS for arg in user_arguments(argv))


def sections_of(parameters) -> dict[str, Sequence]:
    """A node's parameters as titled sections: a list of specs is one section, 'parameters'."""
    return dict(parameters) if isinstance(parameters, Mapping) else {"parameters": list(parameters)}


def help_text(executable: str, summary: str, parameters) -> str:
    lines = [f"usage: {executable} [-h] [--ros-args -p NAME:=VALUE ... [--params-file FILE] ...]", ""]
    if summary:  # a module docstring: its first paragraph
        lines += [summary.strip().split("\n\n")[0], ""]
    for title, specs in sections_of(parameters).items():
        lines.append(f"{title}:")
        for spec in specs:
            lines.append(f"  {spec.name} ({_type_of(spec)}, default {_shown(spec)}{_range(spec)})")
            lines.append(f"      {spec.description}")
        lines.append("")
    lines.append("A JSON object is given key by key (-p strategy_args.beta:=0.9; a mapping in a params file) "
                 "or as a YAML string holding JSON (-p strategy_args:=\"'{\\\"beta\\\": 0.9}'\").")
    return "\n".join(lines)


def _type_of(spec) -> str:
    if getattr(spec, "json_object", False):
        return "JSON object"
    if isinstance(spec.default, list):
        return f"list of {type(spec.default[0]).__name__}" if spec.default else "list"
    return type(spec.default).__name__


def _shown(spec) -> str:
    default = spec.default
    if getattr(spec, "json_object", False):
        return default or "none"
    if isinstance(default, bool):
        return str(default).lower()
    if isinstance(default, float):
        return f"{default:g}"
    if isinstance(default, int):
        return str(default)
    return json.dumps(default)  # strings quoted (an empty one shows), lists as written on the command line


def _range(spec) -> str:
    low, high = spec.low, spec.high
    if low is None and high is None:
        return ""
    if high is None:
        return f", at least {low:g}"
    if low is None:
        return f", at most {high:g}"
    return f", in [{low:g}, {high:g}]"
