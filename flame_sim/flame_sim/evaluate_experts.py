"""`./flame experts`: how well each task's scripted expert does on varied environments."""

from __future__ import annotations

import sys
import time

from .envs import make_env
from .expert import WaypointExpert
from .sim import FlameSim
from .tasks import TASKS, make_task


def run_expert_episode(sim: FlameSim, seed: int) -> tuple[bool, int]:
    """Reset to `seed`, let the expert act until success, the plan ends or the step limit."""
    sim.reset(seed)
    expert = WaypointExpert(sim, sim.task.expert_waypoints(sim))
    while not sim.done and not expert.finished:
        sim.step(*expert.act())
    return sim.success(), sim.steps


def print_expert_table(tasks: list[str] | None, episodes: int, seed: int) -> int:
    tasks = tasks or list(TASKS)
    unknown = [t for t in tasks if t not in TASKS]
    if unknown:
        print(f"unknown task(s) {', '.join(unknown)}; known: {', '.join(TASKS)}", file=sys.stderr)
        return 2
    rows = []
    for task in tasks:
        started, successes, lengths = time.perf_counter(), 0, []
        for episode in range(episodes):
            # Every episode in its own environment, as the expert will meet them in the benchmark.
            env = make_env(task, episode, seed)
            sim = FlameSim(make_task(task), env.factors)
            ok, steps = run_expert_episode(sim, seed=env.seed)
            sim.close()
            successes += ok
            lengths.append(steps)
            print(f"\r{task}: {episode + 1}/{episodes} episodes, {successes} successes", end="", file=sys.stderr)
        print(file=sys.stderr)
        rows.append((task, successes / episodes, sum(lengths) / len(lengths), time.perf_counter() - started))
    print("| task | success | mean steps | wall s |\n|---|---|---|---|")
    for task, rate, steps, wall in rows:
        print(f"| {task} | {rate:.0%} | {steps:.1f} | {wall:.1f} |")
    return 0
