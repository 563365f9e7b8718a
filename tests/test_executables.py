"""Every declared executable resolves through the ament index (as `ros2 run` does) and starts;
bad parameters stop it at start-up with a message naming the parameter; `--help` prints its
parameters and an unknown ROS argument is one line and exit 2; a JSON-object parameter takes its
keys one by one (`-p strategy_args.beta:=0.9`)."""

import functools
import importlib.metadata
import json
import os
import re
import subprocess
from pathlib import Path

import pytest
from fleet import Fleet

from flame_bringup.processes import resolve_executable

ROOT = Path(os.environ.get("FLAME_ROOT", Path(__file__).resolve().parents[1]))


def declared_entry_points() -> dict[tuple[str, str], str]:
    """(package, executable) -> 'module:function', as each setup.py declares its console scripts."""
    return {(setup.parent.name, name): target for setup in sorted(ROOT.glob("flame_*/setup.py"))
            for name, target in re.findall(r'"(\w+)\s*=\s*([\w.]+:\w+)"', setup.read_text())}


def declared_executables():
    return list(declared_entry_points())


# How each executable is started so that it must stop at once, and what it must say.
STARTUP_CHECKS = {
    ("flame_server", "aggregator"): (["-p", "num_rounds:=-1"], "num_rounds must be at least 1, got -1"),
    ("flame_client", "robot_client"): ([], "parameter 'client_id' is required"),
    ("flame_sim", "sim_node"): (["-p", "task:=fly_to_moon"], "unknown task 'fly_to_moon'"),
    ("flame_client", "demo_recorder"): (["-p", "demos:=0"], "parameter 'demos' must be at least 1, got 0"),
    ("flame_client", "bag_player"): ([], "parameter 'bag' is required"),
    ("flame_client", "policy_node"): ([], "give checkpoint:=FILE, or run_dir:=RUN with round:=N|best"),
    ("flame_client", "fleet"): (["-p", "count:=3"],
                                "no robots: give robots_file:=FILE, or client_id:='robot_{i}' with count:=N"),
}


def test_the_workspace_declares_the_nodes_of_the_design():
    assert {("flame_server", "aggregator"), ("flame_client", "robot_client"),
            ("flame_sim", "sim_node")} <= set(declared_executables())


@pytest.mark.parametrize("package, executable", declared_executables())
def test_every_executable_resolves_and_starts(package, executable, tmp_path):
    path = resolve_executable(package, executable)
    # This workspace's build, not another prefix earlier on AMENT_PREFIX_PATH, and it runs what
    # setup.py declares (a stale install would run an older entry point, or none).
    assert path == ROOT / "install" / package / "lib" / package / executable
    installed = {e.name: e.value for e in importlib.metadata.distribution(package.replace("_", "-")).entry_points
                 if e.group == "console_scripts"}
    assert installed.get(executable) == declared_entry_points()[(package, executable)]
    assert (package, executable) in STARTUP_CHECKS, f"add a start-up check for {package}/{executable}"
    args, message = STARTUP_CHECKS[(package, executable)]
    env = Fleet(tmp_path).env
    done = subprocess.run([str(path), "--ros-args", *args], env=env, capture_output=True, text=True, timeout=60)
    assert done.returncode == 2, done.stdout + done.stderr
    assert message in done.stderr


def flame_run(tmp_path, *args, timeout=60):
    env = Fleet(tmp_path).env
    return subprocess.run([str(ROOT / "flame"), "run", *args], env=env, capture_output=True, text=True,
                          timeout=timeout, cwd=ROOT)


@pytest.mark.parametrize("params, message", [
    (["strategy:=fedsgdx"], "unknown strategy 'fedsgdx'; use one of fedavg"),
    (["num_rounds:=-2"], "num_rounds must be at least 1, got -2"),
    (["num_rounds:=many"], "num_rounds"),
    (["min_clients:=0"], "min_clients must be at least 1"),
    (["round_timeout:=0.0"], "round_timeout must be positive"),
    (["fraction_train:=1.5"], "fraction_train must lie in [0, 1]"),
    (["strategy_args:='{bad json'"], "parameter 'strategy_args' is not valid JSON"),
    (["strategy_args:='[1, 2]'"], "parameter 'strategy_args' must be a JSON object, got list"),
    (["strategy:=krum", """strategy_args:='{"momentum": 1}'"""], "strategy 'krum' takes no argument(s) momentum"),
    (["strategy_args:={unclosed"], "bad --ros-args"),
    (["model:=flame_learning.policy:NoSuchModel"], "has no attribute 'NoSuchModel'"),
    (["""model_args:='{"image_size": 60}'"""], "image_size must be a positive multiple of 8, got 60"),
    (["""evaluation:='{"task": "close_box", "test_envs": [410]}'"""], "evaluation: missing key(s) validation_envs"),
    (["""evaluation:='{"task": "close_box", "validation_envs": [400], "test_envs": [], "mode": "ros"}'"""],
     "evaluation: test_envs must be a non-empty list of environment ids, got []"),
    (["""evaluation:='{"task": "close_box", "validation_envs": [400], "test_envs": [410], "mode": "gpu"}'"""],
     "evaluation: mode must be 'inprocess' or 'ros', got 'gpu'"),
    (["""evaluation:='{"task": "close_box", "validation_envs": [400], "test_envs": [410], "episode": 3}'"""],
     "evaluation: unknown key(s) episode"),
    (["num_round:=3"], "unknown parameter(s) num_round (did you mean num_rounds?); the FLAME ServerApp takes: "
                       "strategy"),
    (["server_app:=json:loads"], "server_app 'json:loads' is a function, not a flwr ServerApp"),
    (["server_app:=no_such_app:app"], "cannot import module 'no_such_app'"),
    (["num_rounds:=2", "run_config:='num_rounds=3'"], "num_rounds given both as parameters and in run_config"),
    (["heartbeat_timeout:=-1.0"], "parameter 'heartbeat_timeout' must be at least 0.001, got -1.0"),
    (["strategy:=bulyan", "min_clients:=4", """strategy_args:='{"num_malicious_nodes": 1}'"""],
     "needs at least 7 (4f + 3) replies per round, but rounds may sample only 4"),
    (["max_num_examples:=0"], "parameter 'max_num_examples' must be at least 1, got 0"),
    (["start_with_robots:=-1"], "parameter 'start_with_robots' must be at least 0, got -1"),
])
@pytest.mark.slow
def test_bad_aggregator_parameters_fail_at_start_up(tmp_path, params, message):
    args = [a for p in params for a in ("-p", p)]
    done = flame_run(tmp_path, "flame_server", "aggregator", "--ros-args", *args)
    assert done.returncode == 2, done.stderr
    assert message in done.stderr


@pytest.mark.parametrize("params, message", [
    (["client_id:=robot_1"], "parameter 'client_app' is required"),
    (["client_id:=robot_1", "client_app:=no_such_app:app"], "cannot import module 'no_such_app'"),
    (["client_id:=robot_1", "client_app:=json:loads"], "is a function, not a flwr ClientApp"),
    (["client_id:=robot_1", "client_app:=flame_client.apps.toy:app", "client_mods:='flwr.client.mod:no_such_mod'"],
     "has no attribute 'no_such_mod'"),
    (["client_id:=robot_1", "client_app:=flame_client.apps.toy:app", "client_mods:='math:pi'"],
     "client mod 'math:pi' is a float, not a Flower Mod"),
    (["client_id:=robot_1", "client_app:=flame_client.apps.toy:app", "client_mods:='fit=math:sqrt'"],
     "client mod 'fit=math:sqrt': 'fit=' names no message type (one of train, evaluate, query)"),
])
@pytest.mark.slow
def test_bad_client_parameters_fail_at_start_up(tmp_path, params, message):
    args = [a for p in params for a in ("-p", p)]
    done = flame_run(tmp_path, "flame_client", "robot_client", "--ros-args", *args)
    assert done.returncode == 2, done.stderr
    assert message in done.stderr


@pytest.mark.parametrize("params, message", [
    (["task:=fly_to_moon"], "unknown task 'fly_to_moon'"),
    (["env_ids:=[-1]"], "env_ids must list non-negative environment ids, got [-1]"),
    (["env_index:=/no/such/index.json"], "environment index /no/such/index.json does not exist"),
])
def test_bad_recorder_parameters_fail_at_start_up(tmp_path, params, message):
    args = [a for p in params for a in ("-p", p)]
    done = flame_run(tmp_path, "flame_client", "demo_recorder", "--ros-args", *args)
    assert done.returncode == 2, done.stderr
    assert message in done.stderr


def test_unknown_packages_and_executables_are_named(tmp_path):
    done = flame_run(tmp_path, "flame_server", "no_such_node")
    assert done.returncode != 0
    assert "no executable 'no_such_node' in package 'flame_server' (available: aggregator)" in done.stderr
    done = flame_run(tmp_path, "no_such_pkg", "x")
    assert done.returncode != 0 and "package 'no_such_pkg' not found" in done.stderr


@functools.cache
def help_of(package: str, executable: str, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([str(resolve_executable(package, executable)), *args], capture_output=True, text=True,
                          timeout=120)


HELP_LINE = re.compile(r"^  (\w+) \((.+?), default (.*)\)$", re.M)  # "  name (type, default x[, range])"


@pytest.mark.parametrize("package, executable", declared_executables())
def test_help_prints_the_parameters_and_starts_nothing(package, executable):
    for args in (["--help"], ["-h", "--ros-args", "-p", "no_such:=1"]):
        done = help_of(package, executable, *args)
        assert done.returncode == 0, done.stdout + done.stderr
        assert done.stdout.startswith(f"usage: {executable} "), done.stdout
        assert done.stderr == "", done.stderr  # no node was built: nothing of ROS logged
        described = HELP_LINE.findall(done.stdout)
        assert described, done.stdout
        for name, _type, _default in described:  # each with its description on the next line
            assert re.search(rf"^  {name} \(.*\n      \S", done.stdout, re.M), name


@pytest.mark.parametrize("package, executable", declared_executables())
def test_an_unknown_ros_argument_is_one_line_and_exit_2(package, executable):
    done = help_of(package, executable, "--ros-args", "--help")
    assert done.returncode == 2, done.stdout + done.stderr
    assert done.stderr.strip().splitlines() == [
        f"{executable}: unknown --ros-args ['--help'] (ROS arguments only there; for this node's parameters: "
        f"{executable} --help)"], done.stderr


def json_object_parameters() -> set[tuple[str, str, str]]:
    """(package, executable, parameter) of every JSON-object parameter, as the nodes declare them."""
    return {(package, executable, name) for package, executable in declared_executables()
            for name, type_, _ in HELP_LINE.findall(help_of(package, executable, "--help").stdout)
            if type_ == "JSON object"}


# For each JSON-object parameter: its keys given one by one, and what the run folder then records.
NESTED_EXAMPLES = {
    ("flame_server", "aggregator", "strategy_args"): (["strategy:=fedavgm", "strategy_args.server_momentum:=0.5"],
                                                      {"server_momentum": 0.5}),
    ("flame_server", "aggregator", "model_args"): (["model:=flame_learning.policy:make_policy",
                                                    "model_args.image_size:=64"], {"image_size": 64}),
    ("flame_server", "aggregator", "train_config"): (["train_config.lr:=0.01", "train_config.epochs:=2"],
                                                     {"lr": 0.01, "epochs": 2}),
    ("flame_server", "aggregator", "evaluate_config"): (["evaluate_config.batch_size:=8"], {"batch_size": 8}),
    ("flame_server", "aggregator", "evaluation"): (
        ["evaluation.task:=close_box", "evaluation.validation_envs:=[400]", "evaluation.test_envs:=[410]"],
        {"task": "close_box", "validation_envs": [400], "test_envs": [410]}),
}


@pytest.mark.slow
@pytest.mark.timeout(240)
def test_every_json_object_parameter_takes_its_keys_as_parameters(fleet, tmp_path):
    declared = json_object_parameters()
    assert declared == set(NESTED_EXAMPLES), f"give each JSON-object parameter an example: {sorted(declared)}"
    run_dir = tmp_path / "run"
    params = [p for args, _ in NESTED_EXAMPLES.values() for p in args]
    aggregator = fleet.start("aggregator", [str(resolve_executable("flame_server", "aggregator")), "--ros-args",
                                            *[a for p in params + [f"run_dir:={run_dir}", "min_clients:=9"]
                                              for a in ("-p", p)]])
    aggregator.wait_for_log("waiting for 9 client(s)", timeout=180)
    config = json.loads((run_dir / "run.json").read_text())["config"]
    for (_, _, name), (_, expected) in NESTED_EXAMPLES.items():
        assert {k: config[name][k] for k in expected} == expected, (name, config[name])
