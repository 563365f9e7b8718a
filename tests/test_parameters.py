"""Parameters a ROS user can trust (flame_transport.parameters): the shipped params files start every
node, every parameter is described, `ros2 param set` is refused rather than ignored, and a misspelt
or mistyped override stops the node naming it."""

from __future__ import annotations

import subprocess
from pathlib import Path

import pytest
import rclpy
from fleet import Fleet
from rcl_interfaces.srv import DescribeParameters, GetParameters, SetParameters
from rclpy.parameter import Parameter

from flame_bringup.processes import resolve_executable
from flame_transport.parameters import READ_ONLY_REASON

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "flame_bringup" / "config"


def _call(node, service_type, name: str, request, timeout: float = 30.0):
    client = node.create_client(service_type, name)
    assert client.wait_for_service(timeout_sec=timeout), f"no service {name}"
    future = client.call_async(request)
    rclpy.spin_until_future_complete(node, future, timeout_sec=timeout)
    assert future.done(), f"{name} did not answer"
    node.destroy_client(client)
    return future.result()


def _start(fleet: Fleet, name: str, package: str, executable: str, *args: str):
    return fleet.start(name, [str(resolve_executable(package, executable)), "--ros-args", *args])


@pytest.mark.slow
@pytest.mark.timeout(420)
def test_the_shipped_params_files_start_every_node_and_parameters_are_read_only(fleet, tmp_path, monkeypatch):
    installed = ROOT / "install" / "flame_bringup" / "share" / "flame_bringup" / "config"
    assert sorted(p.name for p in installed.glob("*.yaml")) == sorted(p.name for p in CONFIG.glob("*.yaml")) == \
        ["aggregator.yaml", "demo_recorder.yaml", "fleet_default.yaml", "robot_client.yaml", "sim_node.yaml"]
    bags = tmp_path / "bags"
    # Command-line overrides after a params file win, as in ROS.
    sim = _start(fleet, "sim", "flame_sim", "sim_node", "-r", "__ns:=/robot_3", "--params-file",
                 str(CONFIG / "sim_node.yaml"), "-p", "mode:=lockstep")
    sim.wait_for_log("close_box env 3 (lockstep)", timeout=120)
    recorder = _start(fleet, "recorder", "flame_client", "demo_recorder", "-r", "__ns:=/robot_3", "--params-file",
                      str(CONFIG / "demo_recorder.yaml"), "-p", "demos:=1", "-p", f"bag_root:={bags}")
    assert recorder.wait(timeout=240) == 0, recorder.log[-3000:]
    assert (bags / "close_box" / "env_3" / "episode_000" / "metadata.yaml").is_file()
    aggregator = _start(fleet, "aggregator", "flame_server", "aggregator", "--params-file",
                        str(CONFIG / "aggregator.yaml"), "-p", f"run_dir:={tmp_path / 'run'}",
                        "-p", f"evaluation.bag_root:={bags}", "-p", "evaluation.validation_envs:=[3]",
                        "-p", "evaluation.test_envs:=[3]", "-p", "evaluation.demos_per_env:=1")  # recorded here
    # evaluation came as a YAML mapping and key by key from the command line, round_timeout as an integer.
    aggregator.wait_for_log("FedAvg {}, 8 round(s), waiting for 8 client(s)", timeout=120)
    aggregator.wait_for_log("central evaluation, round 0", timeout=120)
    robot = _start(fleet, "robot_3", "flame_client", "robot_client", "-r", "__ns:=/robot_3", "--params-file",
                   str(CONFIG / "robot_client.yaml"), "-p",
                   f"node_config:=bag-dir='{bags / 'close_box' / 'env_3'}' image-size=64")
    robot.wait_for_log("'robot_3' hosting flame_client.apps.bc:app", timeout=120)
    host = _start(fleet, "fleet_0", "flame_client", "fleet", "-r", "__node:=fleet_0", "--params-file",
                  str(CONFIG / "fleet_default.yaml"), "-p", "aggregator:=/elsewhere")  # bags not recorded
    host.wait_for_log("hosting 8 robot(s) (robot_0 … robot_7) with flame_client.apps.bc:app", timeout=120)

    monkeypatch.setenv("ROS_DOMAIN_ID", fleet.env["ROS_DOMAIN_ID"])
    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    rclpy.init()
    try:
        node = rclpy.create_node("param_user")
        described = _call(node, DescribeParameters, "/robot_3/sim_node/describe_parameters",
                          DescribeParameters.Request(names=["env_id", "mode", "image_size"])).descriptors
        assert all(d.description and d.read_only for d in described), described
        assert described[2].integer_range[0].from_value == 8
        for service, name, value in (("/robot_3/sim_node", "env_id", 5), ("/robot_3/sim_node", "mode", "realtime"),
                                     ("/aggregator", "num_rounds", 2), ("/fleet_0", "count", 2)):
            result = _call(node, SetParameters, f"{service}/set_parameters",
                           SetParameters.Request(parameters=[Parameter(name, value=value).to_parameter_msg()]))
            assert not result.results[0].successful, (service, name)
            assert "read-only" in result.results[0].reason or READ_ONLY_REASON in result.results[0].reason
        values = _call(node, GetParameters, "/aggregator/get_parameters",
                       GetParameters.Request(names=["num_rounds", "round_timeout"])).values
        assert (values[0].integer_value, values[1].integer_value) == (8, 3600)  # unchanged
        got = _call(node, GetParameters, "/robot_3/sim_node/get_parameters",
                    GetParameters.Request(names=["env_id", "mode"])).values
        assert (got[0].integer_value, got[1].string_value) == (3, "lockstep")
        node.destroy_node()
    finally:
        rclpy.shutdown()
    for process in (sim, aggregator, robot, host):
        assert process.popen.poll() is None, f"{process.name} stopped:\n{process.log[-3000:]}"


@pytest.mark.parametrize("package, executable, params, message", [
    ("flame_sim", "sim_node", ["env_idd:=3"], "unknown parameter 'env_idd' (did you mean 'env_id'?); this node takes:"),
    ("flame_sim", "sim_node", ["image_size:=64.0"], "parameter 'image_size' must be int, got 64.0"),
    ("flame_sim", "sim_node", ["image_size:=4"], "parameter 'image_size' must be in [8, 1024], got 4"),
    ("flame_client", "demo_recorder", ["demo:=3"], "unknown parameter 'demo' (did you mean 'demos'?)"),
    ("flame_client", "robot_client", ["client_id:=r", "client_app:=flame_client.apps.toy:app", "heartbeat_perod:=1"],
     "unknown parameter 'heartbeat_perod' (did you mean 'heartbeat_period'?)"),
    ("flame_client", "fleet", ["robot_file:=x.yaml"], "unknown parameter 'robot_file' (did you mean 'robots_file'?)"),
    ("flame_server", "aggregator", ["round_timout:=3"], "unknown parameter(s) round_timout (did you mean "
                                                         "round_timeout?)"),
    ("flame_server", "aggregator", ["heartbeat_timeout:=3.0.1"], "parameter 'heartbeat_timeout' must be float"),
])
@pytest.mark.slow
def test_a_misspelt_or_mistyped_override_stops_the_node_naming_it(tmp_path, package, executable, params, message):
    args = [a for p in params for a in ("-p", p)]
    done = subprocess.run([str(resolve_executable(package, executable)), "--ros-args", *args],
                          env=Fleet(tmp_path).env, capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert done.returncode == 2, done.stdout + done.stderr
    assert message in done.stderr, done.stderr[-2000:]


def test_an_integer_is_a_valid_float_on_every_node(fleet):
    robot = fleet.client("robot_1", heartbeat_period=1, reference_timeout=30)
    robot.wait_for_log("'robot_1' hosting flame_client.apps.toy:app", timeout=120)
    assert robot.popen.poll() is None
