"""Node parameters a ROS user can trust: one place that declares every FLAME node's parameters.

- Each has a description (`ros2 param describe`) and, where it has one, a range.
- They are read once, at start-up, so they are declared read-only: `ros2 param set` is refused
  with a reason instead of reporting a change that never takes effect.
- A float parameter takes an integer (a params file writes `round_timeout: 60`).
- A JSON-object parameter also takes a YAML mapping in a params file, which ROS hands over as one
  parameter per key (`strategy_args.beta`).
- An override that names no parameter (a misspelt key in a params file or on the command line)
  stops the node at start-up, naming it and the closest known name (StartupError: exit code 2).

Nodes built here pass `automatically_declare_parameters_from_overrides=True`, so that every
override is visible to the checks before the node's own parameters are declared.
"""

from __future__ import annotations

import array
import difflib
import json
from collections.abc import Callable
from dataclasses import dataclass

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, SetParametersResult
from rclpy.node import Node

from .node_runner import StartupError

ROS_PARAMETERS = ("use_sim_time", "start_type_description_service")  # every rclpy node has these
ROS_PREFIXES = ("qos_overrides.",)
READ_ONLY_REASON = "read once at start-up: restart the node with the new value"
AUTO_DECLARE = {"automatically_declare_parameters_from_overrides": True}  # Node options the checks need


@dataclass(frozen=True)
class ParameterSpec:
    name: str
    default: object             # bool, int, float, str or a list of them: the parameter's type too
    description: str
    low: float | None = None    # an inclusive range, for ints and floats
    high: float | None = None
    json_object: bool = False   # a JSON object in a string, or a YAML mapping in a params file

    def descriptor(self) -> ParameterDescriptor:
        descriptor = ParameterDescriptor(name=self.name, description=self.description, read_only=True,
                                         additional_constraints=READ_ONLY_REASON)
        if self.low is not None or self.high is not None:
            low, high = self.low if self.low is not None else -1e300, self.high if self.high is not None else 1e300
            if isinstance(self.default, float):
                descriptor.floating_point_range = [FloatingPointRange(from_value=float(low), to_value=float(high))]
            else:
                descriptor.integer_range = [IntegerRange(from_value=int(max(low, -2**63)),
                                                         to_value=int(min(high, 2**63 - 1)), step=1)]
        return descriptor


def declare_parameters(node: Node, specs: list[ParameterSpec],
                       also_accept: Callable[[str], bool] | None = None) -> dict:
    """Declare `specs` on `node` (built with AUTO_DECLARE) and return their values by name. Overrides
    that are neither a spec nor accepted by `also_accept` (a hosted app's own) stop the node."""
    overrides = {name: node.get_parameter(name).value for name in node.list_parameters([], 0).names}
    values = {}
    for spec in specs:
        value = _folded(spec, overrides) if spec.json_object else overrides.get(spec.name, spec.default)
        values[spec.name] = _typed(spec, value)
    known = {spec.name for spec in specs}
    unknown = [name for name in overrides if name not in known and name not in ROS_PARAMETERS
               and not name.startswith(ROS_PREFIXES) and not _folded_into(name, specs)
               and not (also_accept and also_accept(name))]
    if unknown:
        raise StartupError("; ".join(_unknown(name, known) for name in sorted(unknown)))
    for spec in specs:
        if node.has_parameter(spec.name):
            node.undeclare_parameter(spec.name)
        for name in [n for n in overrides if spec.json_object and n.startswith(spec.name + ".")]:
            node.undeclare_parameter(name)
        # The override was taken above (typed, folded): rclpy must not put its raw form back.
        node.declare_parameter(spec.name, values[spec.name], spec.descriptor(), ignore_override=True)
    return values


def refuse_changes(node: Node) -> None:
    """Every later `ros2 param set` on `node` is refused with the reason (for parameters a hosted app
    reads once, which are not declared read-only here). Call after the node's declarations."""
    node.add_on_set_parameters_callback(lambda _params: SetParametersResult(successful=False,
                                                                            reason=READ_ONLY_REASON))


def fold_mappings(parameters: dict, json_objects) -> dict:
    """`{"strategy_args.beta": 0.2}` -> `{"strategy_args": {"beta": 0.2}}` for the JSON-object names
    (how a YAML mapping in a params file arrives); other entries unchanged. A name given both ways
    is refused."""
    out = {k: v for k, v in parameters.items() if not _mapping_key(k, json_objects)}
    for key, value in parameters.items():
        head = _mapping_key(key, json_objects)
        if head is None:
            continue
        if head in out and not isinstance(out[head], dict):
            raise StartupError(f"parameter '{head}' is given both as a value and as a mapping ({key})")
        target = out.setdefault(head, {})
        *path, leaf = key[len(head) + 1:].split(".")
        for part in path:
            target = target.setdefault(part, {})
        target[leaf] = list(value) if isinstance(value, array.array) else value
    return out


def _mapping_key(name: str, json_objects) -> str | None:
    return next((head for head in json_objects if name.startswith(head + ".")), None)


def _folded(spec: ParameterSpec, overrides: dict):
    mapping = fold_mappings({k: v for k, v in overrides.items() if k == spec.name or k.startswith(spec.name + ".")},
                            [spec.name])
    value = mapping.get(spec.name, spec.default)
    return json.dumps(value) if isinstance(value, dict) else value


def _folded_into(name: str, specs: list[ParameterSpec]) -> bool:
    return any(spec.json_object and name.startswith(spec.name + ".") for spec in specs)


def _typed(spec: ParameterSpec, value):
    value = typed_value(spec.name, value, spec.default)
    if spec.json_object:
        parse_json_object(spec.name, value)
    if (spec.low is not None and value < spec.low) or (spec.high is not None and value > spec.high):
        bound = (f"at least {spec.low:g}" if spec.high is None else f"at most {spec.high:g}" if spec.low is None
                 else f"in [{spec.low:g}, {spec.high:g}]")
        raise StartupError(f"parameter '{spec.name}' must be {bound}, got {value!r}")
    return value


def typed_value(name: str, value, default):
    """`value` as the type of `default`: ints pass for floats (YAML writes 60 for 60.0), arrays become
    lists; anything else that differs is refused by name."""
    if isinstance(value, array.array):
        value = list(value)
    if isinstance(default, bool) or isinstance(value, bool):
        ok = isinstance(default, bool) and isinstance(value, bool)
    elif isinstance(default, float):
        ok = isinstance(value, (int, float))
        value = float(value) if ok else value
    elif isinstance(default, list):
        ok = isinstance(value, list) and all(isinstance(v, type(default[0])) for v in value) if default else \
            isinstance(value, list)
    else:
        ok = isinstance(value, type(default))
    if not ok:
        raise StartupError(f"parameter '{name}' must be {_type_name(default)}, got {value!r}")
    return value


def parse_json_object(name: str, text: str) -> dict:
    """A JSON object in a string ("" is {}), or a StartupError naming the parameter."""
    try:
        parsed = json.loads(text or "{}")
    except json.JSONDecodeError as err:
        raise StartupError(f"parameter '{name}' is not valid JSON: {err}") from None
    if not isinstance(parsed, dict):
        raise StartupError(f"parameter '{name}' must be a JSON object, got {type(parsed).__name__}")
    return parsed


def _type_name(default) -> str:
    if isinstance(default, list):
        return f"a list of {type(default[0]).__name__}" if default else "a list"
    return type(default).__name__


def _unknown(name: str, known: set[str]) -> str:
    close = difflib.get_close_matches(name, sorted(known), n=1)
    hint = f" (did you mean '{close[0]}'?)" if close else ""
    return f"unknown parameter '{name}'{hint}; this node takes: {', '.join(sorted(known))}"
