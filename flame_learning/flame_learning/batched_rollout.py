"""Many rollouts at once: the central evaluation's in-process episodes, stepped in lockstep.

A worker process (one per core) holds a simulated robot per episode of its share and steps them all
together: every control step renders each robot's camera, runs one batched policy forward over the
frames, and applies each robot its command. Episodes end as run_episode's do (success or the step
limit); a finished robot leaves the batch. The episodes and their outcomes are those of run_episode,
one by one (tests/test_batched_rollout.py): the same robots, the same controller code, a batch of one
there and of many here.
"""

from __future__ import annotations

import multiprocessing
import time
import traceback
from dataclasses import dataclass, field

import numpy as np
import torch

from .controller import BatchController
from .devices import resolve_device, usable_cores
from .policy import PolicyConfig, policy_from
from .rollout import FRONT_ONLY, SimRobot


@dataclass(frozen=True)
class Episode:
    env_id: int
    seed: int


@dataclass(frozen=True)
class Outcome:
    success: bool
    steps: int
    arm_positions: tuple[float, ...] = ()  # where the arm ended: what tells two runs of an episode apart


@dataclass
class StepTimes:
    """Where a lockstep run's time went, in seconds (summed over workers)."""

    policy: float = 0.0   # preparing inputs, the forward, reading commands
    physics: float = 0.0  # control steps
    render: float = 0.0   # camera frames
    steps: int = 0        # policy steps (one robot, one control step)

    def add(self, other: StepTimes) -> None:
        self.policy, self.physics = self.policy + other.policy, self.physics + other.physics
        self.render, self.steps = self.render + other.render, self.steps + other.steps


class LockstepRollouts:
    """One process's rollouts: a SimRobot per concurrent episode (kept between calls, so a round's episodes
    reuse the sims the last round built), all stepped together."""

    def __init__(self, task: str, index_seed: int = 0, camera_size: int = 64, views: tuple[str, ...] = FRONT_ONLY):
        self.task, self.index_seed, self.camera_size, self.views = task, index_seed, camera_size, views
        self._robots: list[SimRobot] = []
        self.last_times = StepTimes()  # of the last call

    def run(self, model: torch.nn.Module, episodes: list[Episode], max_steps: int) -> list[Outcome]:
        while len(self._robots) < len(episodes):
            self._robots.append(SimRobot(self.task, self.index_seed, self.camera_size, views=self.views))
        robots = self._robots[:len(episodes)]
        controller = BatchController(model, len(episodes))
        frames = [robot.reset(e.env_id, e.seed) for robot, e in zip(robots, episodes)]
        steps = [0] * len(episodes)
        active = [i for i, frame in enumerate(frames) if not frame.success]
        self.last_times = StepTimes()
        while active := [i for i in active if steps[i] < max_steps]:
            started = time.perf_counter()
            velocities, grippers = controller.act_batch(np.stack([frames[i].image for i in active]),
                                                        np.stack([frames[i].arm_positions for i in active]), active)
            acted = time.perf_counter()
            for i, velocity, gripper in zip(active, velocities, grippers):
                robots[i].sim.step(velocity, gripper)
                steps[i] += 1
            stepped = time.perf_counter()
            for i in active:
                frames[i] = robots[i].frame()
            self.last_times.add(StepTimes(policy=acted - started, physics=stepped - acted,
                                     render=time.perf_counter() - stepped, steps=len(active)))
            active = [i for i in active if not frames[i].success]
        return [Outcome(frame.success, n, tuple(frame.arm_positions.tolist())) for frame, n in zip(frames, steps)]

    def close(self) -> None:
        for robot in self._robots:
            robot.close()
        self._robots.clear()


def default_workers() -> int:
    """One worker per core this process may run on."""
    return usable_cores()


@dataclass
class _Worker:
    process: multiprocessing.Process
    connection: object  # the parent's end of the pipe
    episodes: list[int] = field(default_factory=list)  # indices into the episodes of the call under way


class RolloutPool:
    """Rollouts shared out among `workers` processes, each stepping its episodes in lockstep
    (LockstepRollouts); with one worker, in this process. The workers start at `start` or the first call
    and live until `close`, keeping their sims; each call sends them the policy (its config and weights)."""

    def __init__(self, task: str, index_seed: int = 0, camera_size: int = 64, workers: int = 0,
                 device: str = "cpu", views: tuple[str, ...] = FRONT_ONLY):
        self.task, self.index_seed, self.camera_size, self.views = task, index_seed, camera_size, views
        self.workers = workers or default_workers()
        self.device = device
        self._local = LockstepRollouts(task, index_seed, camera_size, views) if self.workers == 1 else None
        self._pool: list[_Worker] = []
        self.times = StepTimes()

    def run(self, model: torch.nn.Module, episodes: list[Episode], max_steps: int) -> list[Outcome]:
        """Every episode's outcome, in the order given."""
        if self._local is not None:
            outcomes = self._local.run(model.to(resolve_device(self.device)), episodes, max_steps)
            self.times.add(self._local.last_times)
            return outcomes
        self.start()
        policy = (model.config.to_json(), {k: v.detach().cpu().numpy() for k, v in model.state_dict().items()})
        for k, worker in enumerate(self._pool):
            # Round robin: each worker gets a share of every environment's episodes, so shares take alike.
            worker.episodes = list(range(k, len(episodes), len(self._pool)))
            self._send(worker, (policy, [episodes[i] for i in worker.episodes], max_steps))
        outcomes: list[Outcome | None] = [None] * len(episodes)
        for worker in self._pool:
            share, times = self._receive(worker)
            self.times.add(times)
            for i, outcome in zip(worker.episodes, share):
                outcomes[i] = outcome
        return outcomes

    def start(self) -> None:
        """Start the workers now, if not yet: they import torch and MuJoCo while the caller goes on."""
        if self._pool or self._local is not None:
            return
        context = multiprocessing.get_context("spawn")  # never fork a process that runs ROS 2 threads
        for k in range(self.workers):
            parent, child = context.Pipe()
            process = context.Process(target=_serve, name=f"rollout-worker-{k}", daemon=True,
                                      args=(child, self.task, self.index_seed, self.camera_size, self.device,
                                            self.views))
            process.start()
            child.close()
            self._pool.append(_Worker(process, parent))

    def _send(self, worker: _Worker, request) -> None:
        try:
            worker.connection.send(request)
        except (BrokenPipeError, ConnectionResetError, EOFError):
            self._fail(worker, "")

    def _receive(self, worker: _Worker):
        try:
            status, payload = worker.connection.recv()
        except (EOFError, ConnectionResetError):
            self._fail(worker, "")
        if status != "ok":
            self._fail(worker, f":\n{payload}")
        return payload

    def _fail(self, worker: _Worker, detail: str) -> None:
        """A worker that died or raised: every worker is stopped (the next call starts new ones)."""
        worker.process.join(timeout=1.0)
        name, code = worker.process.name, worker.process.exitcode
        self.close()
        ended = f"died (exit code {code})" if code is not None else "failed"
        raise RuntimeError(f"{name} {ended} during rollouts{detail}")

    def close(self) -> None:
        for worker in self._pool:
            try:
                worker.connection.send(None)
            except (BrokenPipeError, ConnectionResetError, OSError):
                pass
        for worker in self._pool:
            worker.process.join(timeout=5.0)
            if worker.process.is_alive():
                worker.process.kill()
                worker.process.join()
            worker.connection.close()
        self._pool.clear()
        if self._local is not None:
            self._local.close()


def _serve(connection, task: str, index_seed: int, camera_size: int, device: str, views: tuple[str, ...]) -> None:
    """A worker's loop: (policy, episodes, max_steps) in, ("ok", (outcomes, times)) or ("error", traceback)
    out, until told to stop (None) or the parent is gone."""
    torch.set_num_threads(1)  # a worker per core
    rollouts = LockstepRollouts(task, index_seed, camera_size, views)
    try:
        while True:
            try:
                request = connection.recv()
            except (EOFError, ConnectionResetError):
                return
            if request is None:
                return
            try:
                (config, state), episodes, max_steps = request
                model = policy_from(PolicyConfig.from_json(config))
                model.load_state_dict({k: torch.from_numpy(v) for k, v in state.items()})
                outcomes = rollouts.run(model.to(resolve_device(device)), episodes, max_steps)
                connection.send(("ok", (outcomes, rollouts.last_times)))
            except Exception:  # the parent raises it, with this traceback
                connection.send(("error", traceback.format_exc()))
    finally:
        rollouts.close()
