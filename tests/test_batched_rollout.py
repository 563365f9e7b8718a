"""Batched rollouts (flame_learning.batched_rollout) are the sequential ones, episode by episode: the
same commands at every step, the same outcomes, in this process or in worker processes."""

from __future__ import annotations

import os
import signal

import numpy as np
import pytest
import torch

from flame_learning.batched_rollout import Episode, LockstepRollouts, RolloutPool
from flame_learning.controller import FORWARD_ROWS, PolicyController, fixed_shape_forward
from flame_learning.policy import make_policy
from flame_learning.rollout import SimRobot, run_episode
from flame_sim.sim import FlameSim
from flame_sim.tasks.close_box import CloseBox

TASK = "close_box"
SIZE = 32  # policy input and camera: the smallest the policy takes, so the test stays quick
STEPS = 30
EPISODES = [Episode(400, 1), Episode(400, 2), Episode(401, 1), Episode(402, 5), Episode(403, 3)]


@pytest.fixture(scope="module")
def moving_policy():
    torch.manual_seed(7)
    model = make_policy(SIZE)
    with torch.no_grad():  # a policy that moves: larger output weights than at initialisation
        model.head[-2].weight.mul_(30.0)
    return model.eval()


@pytest.fixture
def commands(monkeypatch):
    """Every command the sims execute, per sim, in order (the real FlameSim.step runs)."""
    executed: dict[int, list[tuple[np.ndarray, float]]] = {}
    real_step = FlameSim.step

    def step(sim, velocity, gripper):
        executed.setdefault(id(sim), []).append((np.array(velocity), float(gripper)))
        return real_step(sim, velocity, gripper)

    monkeypatch.setattr(FlameSim, "step", step)
    return executed


def _sequential(model, episodes, commands=None):
    """run_episode, one episode at a time, each on a fresh robot; outcomes and each episode's commands."""
    outcomes, per_episode = [], []
    for episode in episodes:
        robot = SimRobot(TASK, camera_size=SIZE)
        success, steps = run_episode(robot, PolicyController(model), episode.env_id, episode.seed, STEPS)
        outcomes.append((success, steps, tuple(robot.sim.arm_positions().tolist())))
        if commands is not None:
            per_episode.append(commands.pop(id(robot.sim)))
        robot.close()
    return outcomes, per_episode


def _assert_same_commands(sequential, batched):
    assert len(sequential) == len(batched)
    for one, many in zip(sequential, batched):
        assert len(one) == len(many)
        assert max(np.abs(a - b).max() for (a, _), (b, _) in zip(one, many)) <= 1e-6
        assert [g for _, g in one] == [g for _, g in many]


def test_lockstep_rollouts_give_the_sequential_episodes(moving_policy, commands, monkeypatch):
    # Episodes that end at different steps leave the batch at different times: the task's success test
    # is made to also fire at a given step for some episodes (the physics stays real).
    ends_at = {(400, 2): 7, (402, 5): 19}
    real_success = CloseBox.success

    def success(task, sim):
        return real_success(task, sim) or sim.steps >= ends_at.get(sim.env_key, STEPS + 1)

    monkeypatch.setattr(CloseBox, "success", success)
    monkeypatch.setattr(FlameSim, "env_key", None, raising=False)
    real_reset = SimRobot.reset

    def reset(robot, env_id, seed):  # tags the sim with its episode (no episode ends at step 0)
        frame = real_reset(robot, env_id, seed)
        robot.sim.env_key = (env_id, seed)
        return frame

    monkeypatch.setattr(SimRobot, "reset", reset)
    sequential, sequential_commands = _sequential(moving_policy, EPISODES, commands)
    rollouts = LockstepRollouts(TASK, camera_size=SIZE)
    try:
        outcomes = rollouts.run(moving_policy, EPISODES, STEPS)
        batched_commands = [commands[id(robot.sim)] for robot in rollouts._robots]
    finally:
        rollouts.close()
    assert [(o.success, o.steps, o.arm_positions) for o in outcomes] == sequential
    assert [o.steps for o in outcomes] == [STEPS, 7, STEPS, 19, STEPS]
    _assert_same_commands(sequential_commands, batched_commands)
    assert rollouts.last_times.steps == sum(o.steps for o in outcomes)
    # The arm went somewhere of its own in each episode: the comparison compared moving episodes.
    assert len({o.arm_positions for o in outcomes}) == len(EPISODES)


@pytest.mark.parametrize("workers", [1, 2])
def test_a_pool_gives_the_sequential_episodes_and_reuses_its_sims(moving_policy, workers):
    sequential, _ = _sequential(moving_policy, EPISODES)
    pool = RolloutPool(TASK, camera_size=SIZE, workers=workers)  # 1: in this process; 2: worker processes
    try:
        for _ in range(2):  # a second round: the kept sims, reset, give the same episodes
            outcomes = pool.run(moving_policy, EPISODES, STEPS)
            assert [(o.success, o.steps, o.arm_positions) for o in outcomes] == sequential
        assert pool.times.steps == 2 * len(EPISODES) * STEPS
    finally:
        pool.close()


def test_a_forward_does_not_depend_on_the_batch_around_it(moving_policy):
    g = torch.Generator().manual_seed(0)
    images = torch.rand(3 * FORWARD_ROWS + 1, 3, SIZE, SIZE, generator=g) * 2 - 1
    states = torch.rand(len(images), 8, generator=g) * 2 - 1
    with torch.inference_mode():
        alone = torch.cat([fixed_shape_forward(moving_policy, images[i:i + 1], states[i:i + 1])
                           for i in range(len(images))])
        for batch in (2, FORWARD_ROWS, len(images)):
            together = fixed_shape_forward(moving_policy, images[:batch], states[:batch])
            assert torch.equal(together, alone[:batch])


def test_a_dead_or_failing_worker_is_named_and_the_next_call_starts_afresh(moving_policy):
    pool = RolloutPool(TASK, camera_size=SIZE, workers=2)
    try:
        pool.run(moving_policy, EPISODES[:2], 2)
        os.kill(pool._pool[0].process.pid, signal.SIGKILL)
        pool._pool[0].process.join()
        with pytest.raises(RuntimeError, match=r"rollout-worker-0 died \(exit code -9\) during rollouts"):
            pool.run(moving_policy, EPISODES[:2], 2)
        with pytest.raises(RuntimeError, match="rollout-worker-1 failed during rollouts:(.|\n)*env id must be "
                                               "non-negative"):
            pool.run(moving_policy, [EPISODES[0], Episode(-1, 0)], 2)
        outcomes = pool.run(moving_policy, EPISODES[:2], 2)
        assert [o.steps for o in outcomes] == [2, 2]
    finally:
        pool.close()
