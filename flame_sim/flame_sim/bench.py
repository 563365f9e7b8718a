"""`./flame bench sim`: how fast the simulated robot runs, against bare MuJoCo on the same model.

Physics: control steps through FlameSim (25 physics substeps each, no rendering) vs a bare
`mj_step` loop over the same model and state.
Rendering: FlameSim.render() vs a bare `mujoco.Renderer` loop, 128x128, one core.
Lockstep over ROS 2: velocity command -> one control step -> joint_states back, between processes.
"""

from __future__ import annotations

import copy
import os
import sys
import tempfile
import threading
import time
from pathlib import Path

import mujoco
import numpy as np

from .envs import make_env
from .sim import FlameSim
from .tasks import TASKS, make_task

PHYSICS_STEPS = 200   # control steps
RENDER_FRAMES = 300


def _physics(task: str) -> tuple[float, float]:
    env = make_env(task, 0)
    sim = FlameSim(make_task(task), env.factors)
    sim.reset(env.seed)
    zero = np.zeros(7)
    t0 = time.perf_counter()
    for _ in range(PHYSICS_STEPS):
        sim.step(zero, 1.0)
    ours = PHYSICS_STEPS * sim.substeps / (time.perf_counter() - t0)
    model = sim.model
    sim.reset(env.seed)
    data = copy.copy(sim.data)  # the same scene and state, stepped by a bare loop
    data.ctrl[:] = sim.data.ctrl
    t0 = time.perf_counter()
    for _ in range(PHYSICS_STEPS * sim.substeps):
        mujoco.mj_step(model, data)
    bare = PHYSICS_STEPS * sim.substeps / (time.perf_counter() - t0)
    sim.close()
    return ours, bare


def _render(task: str) -> tuple[float, float]:
    env = make_env(task, 0)
    sim = FlameSim(make_task(task), env.factors)
    sim.reset(env.seed)
    sim.render()
    t0 = time.perf_counter()
    for _ in range(RENDER_FRAMES):
        sim.render()
    ours = RENDER_FRAMES / (time.perf_counter() - t0)
    renderer = mujoco.Renderer(sim.model, 128, 128)
    renderer.update_scene(sim.data, "front")
    renderer.render()
    t0 = time.perf_counter()
    for _ in range(RENDER_FRAMES):
        renderer.update_scene(sim.data, "front")
        renderer.render()
    bare = RENDER_FRAMES / (time.perf_counter() - t0)
    renderer.close()
    sim.close()
    return ours, bare


def _lockstep_over_ros(task: str, steps: int = 300) -> float:
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64MultiArray

    from flame_bringup.processes import start_node, stop_all

    domain = 90
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    log = Path(tempfile.mkdtemp(prefix="flame-bench-sim-")) / "sim_node.log"
    proc = start_node("flame_sim", "sim_node", log, env=env, namespace="/bench", task=task, env_id=0, mode="lockstep")
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=domain)
    node = rclpy.create_node("bench_driver", namespace="/bench", context=context)
    got = threading.Event()
    node.create_subscription(JointState, "joint_states", lambda _m: got.set(), 10)
    pub = node.create_publisher(Float64MultiArray, "forward_velocity_controller/commands", 10)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    threading.Thread(target=executor.spin, daemon=True).start()
    try:
        deadline = time.monotonic() + 60
        command = Float64MultiArray(data=[0.0] * 7)
        while not got.is_set():  # until the sim answers a command (discovery takes a moment)
            if time.monotonic() > deadline:
                raise RuntimeError(f"the sim node did not answer; see {log}")
            if pub.get_subscription_count():
                pub.publish(command)
            got.wait(0.2)
        t0 = time.perf_counter()
        for _ in range(steps):
            got.clear()
            pub.publish(command)
            if not got.wait(5):
                raise RuntimeError("no joint_states after a command")
        return steps / (time.perf_counter() - t0)
    finally:
        executor.shutdown()
        node.destroy_node()
        rclpy.shutdown(context=context)
        stop_all([proc])


def run_sim_benchmark(tasks: list[str] | None = None) -> int:
    tasks = tasks or list(TASKS)
    print("| task | physics steps/s (FlameSim) | bare mj_step | ratio | frames/s 128x128 (FlameSim) | bare Renderer | ratio |")
    print("|---|---|---|---|---|---|---|")
    for task in tasks:
        p_ours, p_bare = _physics(task)
        r_ours, r_bare = _render(task)
        print(f"| {task} | {p_ours:,.0f} | {p_bare:,.0f} | {p_ours / p_bare:.2f} | {r_ours:,.0f} | {r_bare:,.0f} | "
              f"{r_ours / r_bare:.2f} |", flush=True)
    rate = _lockstep_over_ros(tasks[0])
    print(f"\nsim node lockstep over ROS 2 ({tasks[0]}, command -> step -> joint_states, image published "
          f"each step): {rate:,.0f} control steps/s")
    return 0


if __name__ == "__main__":
    sys.exit(run_sim_benchmark(sys.argv[1:] or None))
