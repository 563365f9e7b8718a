"""`./flame bench schedule`: K robots' local training on one machine, all at once (a process each, as the
default preset's fleet runs them: the baseline), against the same K let through a few at a time, and as
threads of one fleet-host process (`flame_client.fleet`, whose `max_running` bounds the ClientApps running
at once). Aggregate samples per second from the first robot's start to the last one's end, best of the
repeats, interleaved; the ratios against the baseline of the same run are what travels.

Every robot trains `flame_learning.training.train` on one torch thread (as robots do) on its own
synthetic 64×64 samples, a default-preset robot's worth (about 10 demonstrations' training split), after a
warm-up step, so that imports and first-call set-up (paid once per process, not per round) stay out."""

from __future__ import annotations

import multiprocessing
import os
import queue
import threading
import time
from dataclasses import dataclass

SAMPLES_PER_ROBOT = 780
EPOCHS = 2
IMAGE_SIZE = 64


def _trained_robot(ready, gate, spans) -> None:
    """One robot: its data and model built and warmed up, then (once every robot is ready and a slot of
    `gate` is free) its local training, whose start and end go to `spans`."""
    import torch

    from .bench import synthetic_samples
    from .policy import make_policy
    from .training import TrainConfig, train

    try:
        torch.set_num_threads(1)
        data, model = synthetic_samples(IMAGE_SIZE, SAMPLES_PER_ROBOT), make_policy(IMAGE_SIZE)
        train(make_policy(IMAGE_SIZE), synthetic_samples(IMAGE_SIZE, 32), TrainConfig(local_epochs=1))
    except BaseException:
        ready.abort()  # the other robots stop waiting for this one (and end) rather than hang
        raise
    ready.wait()
    with gate:
        started = time.time()
        train(model, data, TrainConfig(local_epochs=EPOCHS, learning_rate=1e-3))
        spans.put((started, time.time()))


def _fleet_host(robots: int, at_once: int, spans) -> None:
    """`robots` robots as threads of this one process, `at_once` training at a time (`spans`, a process queue,
    takes its threads' puts as well)."""
    ready, gate = threading.Barrier(robots), threading.Semaphore(at_once)
    workers = [threading.Thread(target=_trained_robot, args=(ready, gate, spans)) for _ in range(robots)]
    for worker in workers:
        worker.start()
    for worker in workers:
        worker.join()


@dataclass(frozen=True)
class Schedule:
    name: str
    at_once: int | None   # robots training at a time (None: all)
    fleet_host: bool = False


def training_spans(robots: int, schedule: Schedule) -> list[tuple[float, float]]:
    """When each of `robots` robots, trained the way `schedule` says, started and ended its training."""
    ctx = multiprocessing.get_context("spawn")
    at_once = schedule.at_once or robots
    spans = ctx.Queue()
    if schedule.fleet_host:
        processes = [ctx.Process(target=_fleet_host, args=(robots, at_once, spans))]
    else:
        ready, gate = ctx.Barrier(robots), ctx.Semaphore(at_once)
        processes = [ctx.Process(target=_trained_robot, args=(ready, gate, spans)) for _ in range(robots)]
    for process in processes:
        process.start()
    measured = []
    try:
        while len(measured) < robots:
            try:
                measured.append(spans.get(timeout=1.0))
            except queue.Empty:
                if not any(process.is_alive() for process in processes):
                    codes = sorted({process.exitcode for process in processes})
                    raise RuntimeError(f"{schedule.name}: {robots - len(measured)} of {robots} robots never trained "
                                       f"(exit codes {codes}; their errors are above)") from None
    finally:
        for process in processes:
            process.join(timeout=30)
            if process.is_alive():
                process.kill()
    return measured


def _rate(robots: int, schedule: Schedule) -> float:
    """Aggregate samples per second, from the first robot's start to the last one's end."""
    spans = training_spans(robots, schedule)
    return robots * SAMPLES_PER_ROBOT * EPOCHS / (max(end for _, end in spans) - min(start for start, _ in spans))


def schedules(cores: int) -> tuple[Schedule, ...]:
    return (
        Schedule("a process each, all at once (baseline: the default preset)", None),
        Schedule(f"a process each, one per core ({cores} at a time)", cores),
        Schedule("a process each, one at a time", 1),
        Schedule("threads of one fleet host, 2 at a time (its max_running default)", 2, fleet_host=True),
        Schedule("threads of one fleet host, all at once", None, fleet_host=True),
    )


def run_schedule_benchmark(fleets: tuple[int, ...] = (8, 20), repeats: int = 2) -> int:
    cores = len(os.sched_getaffinity(0))
    rows = schedules(cores)
    print(f"{SAMPLES_PER_ROBOT} samples × {EPOCHS} epochs a robot, {IMAGE_SIZE}×{IMAGE_SIZE}, one torch thread "
          f"each, {cores} usable cores; best of {repeats} interleaved repeats\n", flush=True)
    best = {(s.name, k): 0.0 for s in rows for k in fleets}
    for repeat in range(repeats):
        for robots in fleets:
            for schedule in rows:
                rate = _rate(robots, schedule)
                best[schedule.name, robots] = max(best[schedule.name, robots], rate)
                print(f"  repeat {repeat + 1}/{repeats}: {robots} robots, {schedule.name}: {rate:,.0f} samples/s",
                      flush=True)
    print("\n| schedule | " + " | ".join(f"{k} robots: samples/s | × baseline" for k in fleets) + " |")
    print("|---|" + "---:|---:|" * len(fleets))
    for schedule in rows:
        cells = [f"{best[schedule.name, k]:,.0f} | {best[schedule.name, k] / best[rows[0].name, k]:.2f}×"
                 for k in fleets]
        print(f"| {schedule.name} | " + " | ".join(cells) + " |")
    return 0
