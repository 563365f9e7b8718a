"""`./flame bench record`: demonstrations recorded per second, the way `./flame demo` records them now
against the way it did before issue 25 (two pairs at a time, the training environments halved between
them, the held-out ones in a third job after them), both in the same run on the same machine.

Both ways record the same demonstrations (close_box; training environments from 0, held-out ones from
the validation start) into folders of their own, then every bag of the one is compared with the same
bag of the other, message by message and byte by byte: the way of recording must not change what is
recorded. Machines are noisy: the ratio of the same run is the figure to read, not demos/s alone.
"""

from __future__ import annotations

import os
import resource
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

from flame_bringup import recording
from flame_learning.bags import env_dir, list_bags, recorded_messages
from flame_learning.devices import usable_cores
from flame_learning.evaluation import VALIDATION_START

TASK = "close_box"
DOMAIN_ID = "106"  # above the test suites' domains (1-100) and the other benchmarks'
BEFORE_PAIRS = 2  # before issue 25: RECORDERS_AT_ONCE, whatever the cores


def jobs_before(wanted_train: dict[int, int], wanted_held_out: dict[int, int]) -> list[recording.RecorderJob]:
    """How `./flame demo` shared out the environments before issue 25: the training ones halved
    between the two pairs, then the held-out ones in one job of their own."""
    train = list(wanted_train)
    share = max(1, min(recording.ENVS_PER_RECORDER, -(-len(train) // BEFORE_PAIRS)))
    jobs = [recording.RecorderJob(f"/recorder_{k // share}", {e: wanted_train[e] for e in train[k:k + share]})
            for k in range(0, len(train), share)]
    if wanted_held_out:
        jobs.append(recording.RecorderJob("/eval_recorder", dict(wanted_held_out)))
    return jobs


@dataclass(frozen=True)
class Way:
    name: str
    pairs: int
    jobs: list[recording.RecorderJob]


@dataclass(frozen=True)
class Measured:
    way: Way
    demos: int
    wall_s: float
    cpu_s: float  # of the processes started, user and system

    @property
    def demos_per_s(self) -> float:
        return self.demos / self.wall_s


def record(way: Way, bag_root: Path, env: dict) -> Measured:
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    started = time.monotonic()
    recording.run_pairs(TASK, way.jobs, bag_root, bag_root.parent / f"{bag_root.name}_logs", env, way.pairs)
    wall = time.monotonic() - started
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    demos = sum(len(list_bags(env_dir(bag_root, TASK, e)).complete) for job in way.jobs for e in job.demos)
    return Measured(way, demos, wall, cpu)


def differing_bags(first: Path, second: Path, env_ids: list[int]) -> list[str]:
    """The bags (env/episode) whose messages differ between two recordings of the same demonstrations."""
    differ = []
    for env_id in env_ids:
        a, b = (list_bags(env_dir(root, TASK, env_id)).complete for root in (first, second))
        if [p.name for p in a] != [p.name for p in b]:
            differ.append(f"env_{env_id} ({len(a)} against {len(b)} bags)")
            continue
        differ += [f"env_{env_id}/{x.name}" for x, y in zip(a, b) if recorded_messages(x) != recorded_messages(y)]
    return differ


def table(results: list[Measured], cores: int) -> str:
    lines = ["| way | pairs at once | jobs | demos | wall s | demos/s | CPU s per demo | cores busy |",
             "|---|---:|---:|---:|---:|---:|---:|---:|"]
    for r in results:
        lines.append(f"| {r.way.name} | {r.way.pairs} | {len(r.way.jobs)} | {r.demos} | {r.wall_s:.1f} | "
                     f"{r.demos_per_s:.2f} | {r.cpu_s / max(r.demos, 1):.2f} | {r.cpu_s / r.wall_s / cores:.0%} |")
    return "\n".join(lines)


def run_record_benchmark(args) -> int:
    env = dict(os.environ)
    env.setdefault("ROS_DOMAIN_ID", DOMAIN_ID)
    env.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    train = {e: args.demos for e in range(args.train_envs)}
    held_out = {VALIDATION_START + k: args.held_out_demos for k in range(args.held_out_envs)}
    cores, pairs = usable_cores(), args.pairs or recording.default_pairs()
    ways = [Way(f"before (issue 25): {BEFORE_PAIRS} pairs, held-out envs last", BEFORE_PAIRS,
                jobs_before(train, held_out)),
            Way(f"now: {pairs} pairs, all envs shared out", pairs, recording.share_out({**train, **held_out}, pairs))]
    work = Path(tempfile.mkdtemp(prefix="flame-bench-record-"))
    print(f"{TASK}: {len(train)} training envs x {args.demos} demos, {len(held_out)} held-out envs x "
          f"{args.held_out_demos}; {cores} usable cores; bags under {work}", flush=True)
    results = []
    for k, way in enumerate(ways):
        print(f"[{k + 1}/{len(ways)}] {way.name} ...", flush=True)
        results.append(record(way, work / f"way_{k}", env))
    print()
    print(table(results, cores))
    before, now = results
    print(f"\nnow / before: {now.demos_per_s / before.demos_per_s:.2f}x demos/s (same run)")
    differ = differing_bags(work / "way_0", work / "way_1", [*train, *held_out])
    if differ:
        print(f"bags whose messages differ between the two ways: {', '.join(differ)}")
        return 1
    print(f"every bag's messages byte for byte the same both ways ({now.demos} bags)")
    return 0
