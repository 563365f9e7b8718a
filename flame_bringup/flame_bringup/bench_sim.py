"""`./flame bench sim`: flame_sim's own speed (physics, rendering; flame_sim.bench), then the sim node
driven in lockstep over ROS 2 from another process, through the robot contract."""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path

import numpy as np
import rclpy

from flame_bringup.processes import start_node, stop_all
from flame_sim.bench import run_sim_benchmark
from flame_sim.envs import make_env
from flame_sim.tasks import TASKS
from flame_transport.node_runner import BackgroundSpinner
from flame_transport.robot_contract import LockstepDriver

DOMAIN_ID = 90


def lockstep_over_ros(task: str, steps: int = 300) -> float:
    """Control steps per second: command -> one physics step -> every state topic back (image included)."""
    env = dict(os.environ, ROS_DOMAIN_ID=str(DOMAIN_ID), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    log = Path(tempfile.mkdtemp(prefix="flame-bench-sim-")) / "sim_node.log"
    proc = start_node("flame_sim", "sim_node", log, env=env, namespace="/bench", task=task, env_id=0, mode="lockstep")
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=DOMAIN_ID)
    node = rclpy.create_node("bench_driver", namespace="/bench", context=context)
    driver = LockstepDriver(node)
    spinner = BackgroundSpinner(node)
    try:
        driver.reset(0, make_env(task, 0).seed)
        zero = np.zeros(7)
        started = time.perf_counter()
        for _ in range(steps):
            driver.command(zero, 1.0)
            driver.state()
        return steps / (time.perf_counter() - started)
    finally:
        spinner.close()
        rclpy.shutdown(context=context)
        stop_all([proc])


def run_sim_node_benchmark(tasks: list[str] | None = None) -> int:
    tasks = tasks or list(TASKS)
    run_sim_benchmark(tasks)
    rate = lockstep_over_ros(tasks[0])
    print(f"\nsim node lockstep over ROS 2 ({tasks[0]}, command -> step -> joint_states, image, camera_info and "
          f"task_success back): {rate:,.0f} control steps/s")
    return 0
