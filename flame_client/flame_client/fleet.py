"""The fleet host: many robot clients in one process, each still its own robot to the aggregator.

    ./flame run flame_client fleet --ros-args -r __node:=fleet_0 \
        -p client_id:='robot_{i}' -p first:=0 -p count:=100 -p client_app:=flame_client.apps.toy:app \
        -p node_config:='partition-id={i}'
    ./flame run flame_client fleet --ros-args -p robots_file:=fleet.yaml

Robots come from a template (`client_id`, `node_config`, `private_key`, `namespace`, `task` with
{i}, {env_id} and {client_id} filled in, for i in first..first+count-1; env_id = i) or from a
YAML file (`robots_file`):

    defaults: {client_app: flame_client.apps.bc:app, task: close_box}   # any robot field
    robots:
      - {client_id: robot_0, env_id: 0, num_samples: 180, node_config: "bag-dir='bags/close_box/env_0'",
         private_key: keys/robot_0.key}

Robot fields: client_id (required), namespace (default /<client_id>), client_app, task, env_id,
num_samples, node_config, private_key; the same given as parameters are defaults under the file's
`defaults`. Each robot has its own id, namespace, registration, signed
heartbeats and Instruction action server; the host shares one node and executor, one decoded copy
of each global model, torch's threads and at most `max_running` ClientApps running at once.
"""

from __future__ import annotations

import sys
from dataclasses import replace
from pathlib import Path

import yaml
from rclpy.node import Node

from flame_transport.flower_compat import parse_config
from flame_transport.node_runner import StartupError, run_node
from flame_transport.parameters import AUTO_DECLARE, ParameterSpec, declare_parameters
from flame_transport.trust import RobotKeys, TrustError, load_public_key

from .hosted_robot import RobotSpec
from .robot_client import load_client_app
from .robot_host import ROBOT_PARAMETERS, RobotHost, host_parameters

ROBOT_FIELDS = {"client_id": str, "namespace": str, "client_app": str, "client_mods": str, "task": str, "env_id": int,
                "num_samples": int, "node_config": str, "private_key": str}
EXECUTOR_THREADS_SPARE = 4  # beyond one per robot: an instruction holds a thread while its robot serves it


def _filled(template: str, fields: dict, what: str) -> str:
    try:
        return template.format(**fields)
    except (KeyError, IndexError, ValueError) as err:
        raise StartupError(f"{what} '{template}': cannot fill in {err} (placeholders: {{i}}, {{env_id}}, "
                           "{{client_id}}; write {{{{ and }}}} for braces)") from None


def fleet_parameters() -> list[ParameterSpec]:
    return host_parameters(heartbeat_period=2.0, reference_timeout=60.0) + [
        ParameterSpec("max_running", 2, "ClientApps running at once in this process (0: no bound)", low=0),
        ParameterSpec("torch_threads", 1, "torch threads the hosted ClientApps share (0: torch's default)", low=0),
        ParameterSpec("robots_file", "", "a YAML file listing the robots (and their defaults); or use the "
                      "template parameters client_id, first and count"),
        ParameterSpec("first", 0, "template: the first robot's index i (and env_id)", low=0),
        ParameterSpec("count", 0, "template: how many robots, i = first .. first + count - 1", low=0),
        ParameterSpec("namespace", "/{client_id}", "each robot's namespace, a template"),
    ] + [replace(spec, description=f"every robot's {spec.name} unless its row gives one (templates: {{i}}, "
                 f"{{env_id}}, {{client_id}}): {spec.description}") for spec in ROBOT_PARAMETERS
         if spec.name != "env_id"]


class FleetHostNode(Node):
    def __init__(self):
        super().__init__("fleet", **AUTO_DECLARE)
        p = declare_parameters(self, fleet_parameters())
        if p["torch_threads"] > 0:
            import torch  # the robots' ClientApps share the process's torch threads

            torch.set_num_threads(p["torch_threads"])
        rows = self._robot_rows(p)
        try:
            aggregator_key = load_public_key(p["aggregator_key"]) if p["aggregator_key"] else None
        except TrustError as err:
            raise StartupError(str(err)) from None
        self.host = RobotHost(self, aggregator=p["aggregator"], aggregator_key=aggregator_key,
                              heartbeat_period=p["heartbeat_period"], reference_timeout=p["reference_timeout"],
                              max_running=p["max_running"], robots=len(rows))
        specs = [self._spec(row, p["aggregator_key"]) for row in rows]
        for spec in specs:
            try:
                self.host.add(spec)
            except Exception as err:  # noqa: BLE001 - rclpy refuses a bad name with its own types
                raise StartupError(f"robot '{spec.client_id}': {type(err).__name__}: {err}") from None
        apps = sorted({s.client_app_spec for s in specs})
        self.get_logger().info(f"hosting {len(specs)} robot(s) ({specs[0].client_id} … {specs[-1].client_id}) "
                               f"with {', '.join(apps)}; at most {p['max_running'] or 'any number of'} ClientApp(s) "
                               f"at once; joining {p['aggregator']}")

    def prepare_shutdown(self) -> None:
        """Called by run_node before the node is destroyed."""
        self.host.close()

    @property
    def executor_threads(self) -> int:
        return len(self.host.robots) + EXECUTOR_THREADS_SPARE

    def _robot_rows(self, p: dict) -> list[dict]:
        """Every robot's fields, templates filled in."""
        if p["robots_file"] and p["count"]:
            raise StartupError("give robots_file or a template (client_id, count), not both")
        # The robot fields given as parameters are every robot's defaults (under a robots file's own).
        defaults = {k: p[k] for k in ROBOT_FIELDS if k not in ("client_id", "env_id") and p[k] != ""}
        if p["robots_file"]:
            file_defaults, listed = self._read_robots_file(Path(p["robots_file"]))
            defaults.update(file_defaults)
        else:
            if p["count"] < 1 or not p["client_id"]:
                raise StartupError("no robots: give robots_file:=FILE, or client_id:='robot_{i}' with count:=N "
                                   "(and first:=K)")
            listed = [{"client_id": p["client_id"], "env_id": i} for i in range(p["first"], p["first"] + p["count"])]
        rows, seen = [], set()
        for i, given in enumerate(listed):
            row = {"namespace": "/{client_id}", "env_id": -1, **defaults, **given}
            fields = {"i": given.get("env_id", i), "env_id": row["env_id"]}
            fields["client_id"] = _filled(row["client_id"], fields, "client_id")
            row = {k: _filled(v, fields, k) if isinstance(v, str) else v for k, v in row.items()}
            if row["client_id"] in seen:
                raise StartupError(f"robot '{row['client_id']}' is listed twice")
            seen.add(row["client_id"])
            if not row.get("client_app"):
                raise StartupError(f"robot '{row['client_id']}' has no client_app (e.g. flame_client.apps.toy:app)")
            rows.append(row)
        return rows

    @staticmethod
    def _read_robots_file(path: Path) -> tuple[dict, list[dict]]:
        try:
            data = yaml.safe_load(path.read_text())
        except (OSError, yaml.YAMLError) as err:
            raise StartupError(f"robots_file {path}: {err}") from None
        if not isinstance(data, dict) or not isinstance(data.get("robots"), list) or not data["robots"]:
            raise StartupError(f"robots_file {path}: expected a mapping with a non-empty list 'robots' "
                               "(and optionally a mapping 'defaults')")
        defaults = data.get("defaults") or {}
        if not isinstance(defaults, dict):
            raise StartupError(f"robots_file {path}: 'defaults' must be a mapping of robot fields")
        for where, row in [("defaults", defaults), *((f"robot {i}", r) for i, r in enumerate(data["robots"]))]:
            if not isinstance(row, dict):
                raise StartupError(f"robots_file {path}: {where} is not a mapping of robot fields")
            unknown = sorted(set(row) - set(ROBOT_FIELDS))
            if unknown:
                raise StartupError(f"robots_file {path}: {where} has unknown field(s) {', '.join(unknown)} "
                                   f"(known: {', '.join(ROBOT_FIELDS)})")
            for name, value in row.items():
                if not isinstance(value, ROBOT_FIELDS[name]) or isinstance(value, bool):
                    raise StartupError(f"robots_file {path}: {where}: {name} must be "
                                       f"{ROBOT_FIELDS[name].__name__}, got {value!r}")
            if where != "defaults" and "client_id" not in row:
                raise StartupError(f"robots_file {path}: {where} has no client_id")
        return defaults, data["robots"]

    @staticmethod
    def _spec(row: dict, aggregator_key: str) -> RobotSpec:
        where = f"robot '{row['client_id']}'"
        try:
            config = parse_config(row.get("node_config", ""))
            keys = RobotKeys.load(row.get("private_key", ""), aggregator_key)
        except (ValueError, TrustError) as err:
            raise StartupError(f"{where}: {err}") from None
        return RobotSpec(client_id=row["client_id"], namespace=row["namespace"],
                         client_app=load_client_app(row["client_app"], row.get("client_mods", "")),
                         client_app_spec=row["client_app"],
                         task=row.get("task", ""), env_id=row["env_id"], num_samples=row.get("num_samples", 0),
                         node_config=config, keys=keys)


def main() -> int:
    return run_node("fleet", FleetHostNode, threads=lambda node: node.executor_threads,
                    parameters=fleet_parameters(), summary=__doc__)


if __name__ == "__main__":
    sys.exit(main())
