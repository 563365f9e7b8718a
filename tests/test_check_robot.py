"""The driver check (`./flame check-robot`): a realtime sim node passes it, moving included; a
broken driver fails it, each failure named."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from flame_bringup.processes import resolve_executable, ros_params

# Slow tier: drives a real sim node through the driver check (~27 s).
pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[1]
TESTS = Path(__file__).resolve().parent


def _check(fleet, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([str(ROOT / "flame"), "check-robot", *args], env=fleet.env, capture_output=True,
                          text=True, timeout=180, cwd=ROOT)


def test_a_realtime_sim_node_passes_the_driver_check_and_moves_its_wrist_and_back(fleet):
    sim = fleet.start("sim", [str(resolve_executable("flame_sim", "sim_node")), "--ros-args", "-r", "__ns:=/robot_1",
                              *ros_params(task="close_box", env_id=1, mode="realtime", image_size=64)])
    sim.wait_for_log("commands on", timeout=120)
    done = _check(fleet, "--namespace", "/robot_1", "--move")
    assert done.returncode == 0, done.stdout + done.stderr[-2000:]
    for row in ("PASS  topic joint_states", "PASS  joint names", "PASS  rate camera/front/image_raw",
                "PASS  camera_info", "PASS  zero velocity", "PASS  move joint 7"):
        assert row in done.stdout, done.stdout
    assert "FAIL" not in done.stdout


def test_a_broken_driver_fails_the_check_with_each_failure_named(fleet):
    driver = fleet.start("driver", [sys.executable, str(TESTS / "broken_driver.py"), "--ros-args", "-r",
                                    "__ns:=/robot_2"])
    done = _check(fleet, "--namespace", "/robot_2")
    assert done.returncode == 1, done.stdout + done.stderr[-2000:]
    out = done.stdout
    assert "FAIL  joint names" in out and "panda_joint1 … 7 or fr3_joint1 … 7 wanted" in out
    assert "FAIL  topic camera/front/image_raw" in out and "nobody publishes it" in out
    assert "FAIL  image" in out and "no image received" in out
    assert ("FAIL  topic forward_velocity_controller/commands" in out
            and "types std_msgs/msg/Float64; std_msgs/msg/Float64MultiArray wanted" in out)
    assert "PASS  topic joint_states" in out and "PASS  rate joint_states" in out
    assert driver.popen.poll() is None
