"""Fleet scaling benchmark: how the aggregator and the fleet hosts cope as the fleet grows.

    ./flame bench fleet --robots 20 100 400 [--per-host 100] [--rounds 2] [--image-size 64]

For each fleet size N: N robots in fleet hosts of `--per-host` each (flame_client fleet, toy
training: the global model nudged, so costs are the federation's own), the real aggregator node
and ROS grid in this process, authenticated, driving FedAvg rounds that sample 20 robots (the
paper's 20 of 400). Measured: registration time, idle CPU and RSS per robot (fleet hosts) and of
the aggregator, round wall time and its overhead beyond the slowest robot's training, and the
payload bytes a round puts on the wire. The smallest fleet is the baseline of the ratios. Last, what
one executor wake-up costs with as many idle action clients as each fleet has robots, under rclpy's
Python executor and under the EventsExecutor the aggregator's instruction clients spin on.
"""

from __future__ import annotations

import math
import os
import statistics
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import rclpy
from flwr.app import ArrayRecord
from flwr.serverapp.strategy import FedAvg
from rclpy.action import ActionClient
from rclpy.executors import SingleThreadedExecutor
from rclpy.experimental import EventsExecutor

from flame_bringup.bench_transport import BenchAggregator, ProcessUsage
from flame_bringup.processes import start_node, stop_all
from flame_learning.policy import make_policy
from flame_msgs.action import Instruction
from flame_transport.trust import generate_keys, robot_parameters

SAMPLED = 20          # robots per round, as in the paper
IDLE_WINDOW_S = 10.0  # how long idle CPU is measured
WAKEUP_WINDOW_S = 2.0  # how long each executor's wake-ups are counted
WAKEUP_TIMER_S = 0.0005  # a timer asking for more wake-ups than any executor here manages


def wakeup_ms(action_clients: int, event_driven: bool) -> float:
    """Milliseconds one executor wake-up takes on a node holding `action_clients` idle instruction action
    clients (the aggregator's, one per robot instructed): a fast timer's callbacks are counted."""
    node = rclpy.create_node(f"wakeup_{action_clients}_{int(event_driven)}")
    clients = [ActionClient(node, Instruction, f"/bench_wakeup/robot_{i}/instruction") for i in range(action_clients)]
    calls = [0]
    node.create_timer(WAKEUP_TIMER_S, lambda: calls.__setitem__(0, calls[0] + 1))
    executor = EventsExecutor() if event_driven else SingleThreadedExecutor()
    executor.add_node(node)
    try:
        started = time.monotonic()
        while time.monotonic() - started < WAKEUP_WINDOW_S:
            executor.spin_once(timeout_sec=0.1)
        return 1e3 * (time.monotonic() - started) / max(calls[0], 1)
    finally:
        executor.shutdown()
        for client in clients:
            client.destroy()
        node.destroy_node()


def wakeup_table(sizes: list[int]) -> str:
    """Python executor against EventsExecutor (the aggregator's instruction clients' own), per fleet size."""
    rows = [(n, wakeup_ms(n, False), wakeup_ms(n, True)) for n in [0, *sizes]]
    lines = ["  idle action clients  SingleThreadedExecutor (ms/wake-up)  EventsExecutor (ms/wake-up)  ratio"]
    lines += [f"  {n:>19}  {py:>35.2f}  {ev:>27.2f}  {py / ev:>5.1f}x" for n, py, ev in rows]
    return "\n".join(lines)
@dataclass
class FleetFigures:
    robots: int
    hosts: int
    register_s: float
    idle_cpu_per_robot: float     # share of one core
    idle_cpu_aggregator: float
    rss_per_robot_mb: float
    rss_aggregator_mb: float
    round_s: float                # median over the rounds
    overhead_s: float             # round wall time beyond the slowest robot's ClientApp
    wire_mb: float                # payload bytes of one round: the model once, the sampled robots' updates


def measure(robots: int, per_host: int, rounds: int, arrays: ArrayRecord, model_mb: float, work: Path,
            env: dict) -> FleetFigures:
    keys = work / f"keys_{robots}"
    generate_keys(keys, [f"robot_{i}" for i in range(robots)])
    aggregator = BenchAggregator(work / f"run_{robots}", keys)
    hosts = []
    try:
        started = time.monotonic()
        for h in range(math.ceil(robots / per_host)):
            first, count = h * per_host, min(per_host, robots - h * per_host)
            hosts.append(start_node(
                "flame_client", "fleet", work / f"logs_{robots}" / f"fleet_{h}.log", env=env, node_name=f"fleet_{h}",
                client_id="robot_{i}", first=first, count=count, client_app="flame_client.apps.toy:app",
                node_config="partition-id={i}", **robot_parameters(keys, "{client_id}")))
        aggregator.wait_for_clients(robots, timeout=120 + robots)
        register_s = time.monotonic() - started
        print(f"  {robots} robots in {len(hosts)} fleet host(s) registered in {register_s:.1f} s; "
              f"idle for {IDLE_WINDOW_S:g} s ...", flush=True)
        time.sleep(2.0)  # registration's tail: the answers' logs, the first heartbeats
        pids = [p.pid for p in hosts]
        hosts0, own0, t0 = ProcessUsage.of(pids), ProcessUsage.of([os.getpid()]), time.monotonic()
        time.sleep(IDLE_WINDOW_S)
        elapsed = time.monotonic() - t0
        idle = ProcessUsage.of(pids) - hosts0
        idle_hosts = idle.cpu_s / elapsed
        idle_aggregator = (ProcessUsage.of([os.getpid()]) - own0).cpu_s / elapsed
        walls, overheads, wire = [], [], []
        for r in range(rounds):
            strategy = FedAvg(fraction_train=SAMPLED / robots, fraction_evaluate=0.0, min_train_nodes=SAMPLED,
                              min_available_nodes=robots)
            aggregator.grid.ledger.drain()
            t = time.perf_counter()
            strategy.start(grid=aggregator.grid, initial_arrays=arrays, num_rounds=1, timeout=600)
            wall = time.perf_counter() - t
            replies, pushes = aggregator.grid.ledger.drain()
            train = [x for x in replies if x.is_train]
            accepted = sum(x.accepted for x in train)
            if accepted < SAMPLED:
                reasons = sorted({x.reason for x in train if not x.accepted})
                raise RuntimeError(f"{robots} robots, round {r + 1}: {accepted}/{SAMPLED} updates accepted: {reasons}")
            walls.append(wall)
            overheads.append(wall - max(x.client_compute_s for x in train))
            wire.append(sum(p.bytes_published for p in pushes) / 1e6 + accepted * model_mb)
            print(f"  round {r + 1}: {wall:.2f} s ({accepted}/{SAMPLED} updates)", flush=True)
        return FleetFigures(robots=robots, hosts=len(hosts), register_s=register_s,
                            idle_cpu_per_robot=idle_hosts / robots, idle_cpu_aggregator=idle_aggregator,
                            rss_per_robot_mb=idle.rss_mb / robots,
                            rss_aggregator_mb=ProcessUsage.of([os.getpid()]).rss_mb,
                            round_s=statistics.median(walls), overhead_s=statistics.median(overheads),
                            wire_mb=statistics.median(wire))
    finally:
        stop_all(hosts, timeout=15)
        aggregator.close()


ROWS = [  # (label, attribute, format)
    ("fleet hosts", "hosts", "{:.0f}"),
    ("registration time (s)", "register_s", "{:.1f}"),
    ("idle CPU per robot (% of a core)", "idle_cpu_per_robot", "{:.3%}"),
    ("idle CPU, aggregator (% of a core)", "idle_cpu_aggregator", "{:.1%}"),
    ("RSS per robot (MB)", "rss_per_robot_mb", "{:.1f}"),
    ("RSS, aggregator (the benchmark's process, MB)", "rss_aggregator_mb", "{:.0f}"),
    (f"round wall time, {SAMPLED} sampled (s)", "round_s", "{:.2f}"),
    ("  overhead beyond training (s)", "overhead_s", "{:.2f}"),
    ("payload on the wire per round (MB)", "wire_mb", "{:.0f}"),
]


def table(figures: list[FleetFigures]) -> str:
    base = figures[0]
    head = ["robots"] + [str(f.robots) for f in figures] + [f"{f.robots}/{base.robots}" for f in figures[1:]]
    lines = [head]
    for label, attr, fmt in ROWS:
        values = [getattr(f, attr) for f in figures]
        ratios = [f"{v / getattr(base, attr):.2f}x" if getattr(base, attr) else "-" for v in values[1:]]
        lines.append([label] + [fmt.format(v) for v in values] + ratios)
    widths = [max(len(row[i]) for row in lines) for i in range(len(head))]
    return "\n".join("  " + "  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(row, widths)))
                     for row in lines)


def run_fleet_benchmark(args) -> int:
    sizes = sorted(set(args.robots))
    if sizes[0] < SAMPLED:
        raise SystemExit(f"flame bench fleet: every fleet needs at least the {SAMPLED} robots sampled per round")
    env = dict(os.environ)
    env.setdefault("ROS_DOMAIN_ID", "105")  # above the test suites' domains (1-100)
    env.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    os.environ.update({k: env[k] for k in ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE")})
    arrays = ArrayRecord(make_policy(args.image_size).state_dict())
    model_mb = sum(a.numpy().nbytes for a in arrays.values()) / 1e6
    print(f"fleet benchmark: robots {', '.join(map(str, sizes))}, {args.per_host} per fleet host, {SAMPLED} sampled "
          f"per round, {args.rounds} round(s) each; model: BC policy at {args.image_size}x{args.image_size}, "
          f"{model_mb:.1f} MB; toy training", flush=True)
    work = Path(tempfile.mkdtemp(prefix="flame-bench-fleet-"))
    rclpy.init()
    figures = []
    try:
        for robots in sizes:
            print(f"[{len(figures) + 1}/{len(sizes)}] {robots} robots ...", flush=True)
            figures.append(measure(robots, args.per_host, args.rounds, arrays, model_mb, work, env))
        # Last: making and dropping hundreds of action clients keeps DDS discovery busy for a while after,
        # which slowed the next fleet's rounds three-fold.
        print("executor wake-up cost with the action clients of a fleet of each size ...", flush=True)
        wakeups = wakeup_table(sizes)
    finally:
        rclpy.try_shutdown()
    print(wakeups)
    print(table(figures))
    print(f"(logs in {work})")
    return 0
