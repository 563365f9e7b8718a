"""`./flame bench sim`: how fast the simulated robot runs, against bare MuJoCo on the same model.

Physics: control steps through FlameSim (25 physics substeps each, no rendering) vs a bare
`mj_step` loop over the same model and state.
Rendering: FlameSim.render() vs a bare `mujoco.Renderer` loop, 128x128, one core.
(The sim node in lockstep over ROS 2 is timed by flame_bringup.bench_sim, which runs this first.)
"""

from __future__ import annotations

import copy
import sys
import time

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


def run_sim_benchmark(tasks: list[str] | None = None) -> int:
    tasks = tasks or list(TASKS)
    print("| task | physics steps/s (FlameSim) | bare mj_step | ratio "
          "| frames/s 128x128 (FlameSim) | bare Renderer | ratio |")
    print("|---|---|---|---|---|---|---|")
    for task in tasks:
        p_ours, p_bare = _physics(task)
        r_ours, r_bare = _render(task)
        print(f"| {task} | {p_ours:,.0f} | {p_bare:,.0f} | {p_ours / p_bare:.2f} | {r_ours:,.0f} | {r_bare:,.0f} | "
              f"{r_ours / r_bare:.2f} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(run_sim_benchmark(sys.argv[1:] or None))
