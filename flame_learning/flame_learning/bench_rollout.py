"""`./flame bench rollout`: policy steps per second of the central evaluation's rollouts, sequential against
batched, measured in the same run (the machines are noisy, so the ratios are what travels), and where the
batched steps' time goes.

Rows: the sequential rollouts as they were before batching (a 128 px camera resampled to the policy's 64 px,
one one-row forward per step, torch's default threads), run_episode as it is now (camera at the policy's
size, the fixed-shape forward), and the lockstep rollouts in this process and in one worker per core.
Every row rolls out the same episodes of an untrained 64 px policy, which never succeeds, so every episode
runs its full length.
"""

from __future__ import annotations

import time

import numpy as np
import torch

from flame_sim.tasks import TASKS

from .batched_rollout import Episode, RolloutPool, StepTimes, default_workers
from .controller import PolicyController
from .normalization import action_to_command, normalize_state, pixels, prepare_images
from .policy import make_policy
from .rollout import CAMERA_SIZE, SimRobot, run_episode

IMAGE_SIZE = 64
STEPS = 100


def _episodes(envs: int, per_env: int) -> list[Episode]:
    return [Episode(400 + e, k) for e in range(envs) for k in range(per_env)]


def _before_batching(task: str, model: torch.nn.Module, episodes: list[Episode]) -> float:
    """The sequential rollouts this issue started from: a 128 px camera, a one-row forward per step."""
    robot = SimRobot(task, camera_size=CAMERA_SIZE)
    try:
        started = time.perf_counter()
        for episode in episodes:
            frame, gripper = robot.reset(episode.env_id, episode.seed), 1.0
            for _ in range(STEPS):
                with torch.no_grad():
                    state = torch.from_numpy(normalize_state(frame.arm_positions[None], np.array([gripper])))
                    action = model(pixels(prepare_images(frame.image[None], IMAGE_SIZE)), state)[0].numpy()
                velocity, gripper = action_to_command(action)
                frame = robot.step(velocity, gripper)
        return len(episodes) * STEPS / (time.perf_counter() - started)
    finally:
        robot.close()


def _run_episode_now(task: str, model: torch.nn.Module, episodes: list[Episode]) -> float:
    robot, controller = SimRobot(task, camera_size=IMAGE_SIZE), PolicyController(model)
    try:
        started = time.perf_counter()
        for episode in episodes:
            run_episode(robot, controller, episode.env_id, episode.seed, STEPS)
        return len(episodes) * STEPS / (time.perf_counter() - started)
    finally:
        robot.close()


def _lockstep(pool: RolloutPool, model: torch.nn.Module, episodes: list[Episode]) -> tuple[float, StepTimes]:
    pool.run(model, episodes, 2)  # workers up, sims built: a round's evaluation reuses them
    pool.times = StepTimes()
    started = time.perf_counter()
    pool.run(model, episodes, STEPS)
    return len(episodes) * STEPS / (time.perf_counter() - started), pool.times


def run_rollout_benchmark(task: str = "close_box", envs: int = 10, per_env: int = 5, repeats: int = 1) -> int:
    if task not in TASKS:
        print(f"unknown task '{task}'; known: {', '.join(TASKS)}")
        return 2
    workers = default_workers()
    episodes = _episodes(envs, per_env)
    model = make_policy(IMAGE_SIZE).eval()
    default_threads = torch.get_num_threads()
    print(f"{task}: {len(episodes)} episodes ({envs} environments × {per_env}) of {STEPS} steps, an untrained "
          f"{IMAGE_SIZE} px policy; {workers} core(s); best of {repeats}", flush=True)
    rows = []
    baseline = max(_before_batching(task, model, episodes[:per_env]) for _ in range(repeats))
    rows.append(("sequential, before batching (128 px camera, one-row forward)", baseline, None))
    now = max(_run_episode_now(task, model, episodes[:per_env]) for _ in range(repeats))
    rows.append((f"sequential, run_episode now ({IMAGE_SIZE} px camera, fixed-shape forward)", now, None))
    torch.set_num_threads(1)
    for count in sorted({1, workers}):
        pool = RolloutPool(task, camera_size=IMAGE_SIZE, workers=count)
        try:
            rate, times = max((_lockstep(pool, model, episodes) for _ in range(repeats)), key=lambda r: r[0])
        finally:
            pool.close()
        where = "in this process" if count == 1 else f"{count} worker processes"
        rows.append((f"batched, lockstep {where}", rate, times))
    torch.set_num_threads(default_threads)
    print("| rollouts | policy steps/s | × before | policy | physics | render |\n|---|---|---|---|---|---|")
    for label, rate, times in rows:
        shares = ["", "", ""]
        if times is not None:
            total = times.policy + times.physics + times.render
            shares = [f"{part / total:.0%}" for part in (times.policy, times.physics, times.render)]
        print(f"| {label} | {rate:,.0f} | {rate / baseline:.2f}× | {' | '.join(shares)} |", flush=True)
    return 0
