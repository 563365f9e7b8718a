"""Recording expert demonstrations with robot pairs: a sim node and a demo recorder each, over ROS 2.

A pair drives its robot in lockstep, a ping-pong: the sim node steps and renders while the recorder
waits, then the recorder writes the step and commands the next while the sim node waits, with a DDS
hop between each. So one pair keeps about one core only partly busy, and the recording runs more
pairs than there are cores (`PAIRS_PER_CORE`). The environments are shared out by the demonstrations
they still need, so that the pairs end together (`share_out`); an environment is never split, as its
episodes must be recorded in order (episode k is the k-th successful attempt of its seeds).
"""

from __future__ import annotations

import subprocess
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from flame_bringup.processes import start_node, stop_all
from flame_learning.devices import usable_cores
from flame_transport.dds_shared_memory import segment_env

# Measured on 2 cores (docs/ARCHITECTURE.md, "From robot to report"): 2 pairs left the cores ~40 % idle,
# 4 pairs kept them busy.
PAIRS_PER_CORE = 2
ENVS_PER_RECORDER = 25  # at most, so that a failed recorder costs little


def default_pairs() -> int:
    return PAIRS_PER_CORE * usable_cores()


@dataclass(frozen=True)
class RecorderJob:
    """One pair's work: the demonstrations wanted of each environment (those already recorded
    included), recorded in this order."""

    namespace: str
    demos: dict[int, int]

    @property
    def name(self) -> str:
        return self.namespace.strip("/")


def share_out(wanted: dict[int, int], pairs: int, recorded: dict[int, int] | None = None,
              envs_per_recorder: int = ENVS_PER_RECORDER) -> list[RecorderJob]:
    """The environments that still need demonstrations (`wanted` in all, `recorded` of them there
    already) shared out into jobs of about equal work: the environment with the most to record goes
    to the lightest job, and so on. At least one job per pair where there are environments enough,
    at most `envs_per_recorder` environments a job; the jobs come heaviest first, the order a queue
    of pairs should take them in. A job asks its recorder for `wanted` (it counts what is there)."""
    recorded = recorded or {}
    todo = {e: n - recorded.get(e, 0) for e, n in wanted.items() if n > recorded.get(e, 0)}
    if not todo:
        return []
    count = min(len(todo), max(pairs, -(-len(todo) // envs_per_recorder)))
    shares: list[dict[int, int]] = [{} for _ in range(count)]
    for env_id, work in sorted(todo.items(), key=lambda item: (-item[1], item[0])):
        open_shares = [s for s in shares if len(s) < envs_per_recorder]
        min(open_shares, key=lambda s: sum(s.values()))[env_id] = work
    shares.sort(key=lambda s: -sum(s.values()))
    return [RecorderJob(f"/recorder_{k}", {e: wanted[e] for e in sorted(share)}) for k, share in enumerate(shares)]


class RecordingFailed(RuntimeError):
    """A demo recorder exited with an error; its log says why."""


@dataclass
class _Pair:
    job: RecorderJob
    sim: subprocess.Popen
    recorder: subprocess.Popen


def run_pairs(task: str, jobs: list[RecorderJob], bag_root: Path, logs: Path, env: dict, pairs: int,
              on_progress: Callable[[list[str]], None] = lambda running: None, poll_s: float = 0.2,
              wrist_camera: bool = False) -> None:
    """Record `jobs`, at most `pairs` pairs of processes at a time, each pair through one job;
    `on_progress` gets the names of the running jobs between polls; `wrist_camera` records the wrist
    camera too. Every process started is stopped on the way out, a signal between two starts included."""
    queue, running, processes = list(jobs), [], []
    env = {**env, **segment_env(0)}  # camera images and actions: small messages only
    try:
        while queue or running:
            while queue and len(running) < pairs:
                job = queue.pop(0)
                env_ids = list(job.demos)
                sim = start_node("flame_sim", "sim_node", logs / f"{job.name}_sim.log", env=env,
                                 namespace=job.namespace, task=task, env_id=env_ids[0], wrist_camera=wrist_camera)
                processes.append(sim)
                recorder = start_node("flame_client", "demo_recorder", logs / f"{job.name}_recorder.log", env=env,
                                      namespace=job.namespace, task=task, env_ids=env_ids,
                                      env_demos=list(job.demos.values()), bag_root=str(bag_root),
                                      wrist_camera=wrist_camera)
                processes.append(recorder)
                running.append(_Pair(job, sim, recorder))
            for pair in list(running):
                if pair.recorder.poll() is None:
                    continue
                stop_all([pair.sim])
                running.remove(pair)
                if pair.recorder.returncode != 0:
                    log = logs / f"{pair.job.name}_recorder.log"
                    raise RecordingFailed(f"the demo recorder of {pair.job.name} failed "
                                          f"(exit {pair.recorder.returncode}); see {log}")
            on_progress([p.job.name for p in running])
            time.sleep(poll_s)
    finally:
        stop_all(processes)
