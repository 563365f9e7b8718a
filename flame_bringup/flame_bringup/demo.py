"""`./flame demo`: a live federation on this machine — one aggregator process and a few
robot-client processes talking over ROS 2, with a per-round table as the rounds finish.

Until the FLAME tasks land, the clients host the deterministic toy ClientApp
(flame_client.apps.toy), so the run shows the federation machinery itself.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

from flame_bringup.processes import start_node, start_robot_client, stop_all


def _row(cells, widths) -> str:
    return "  ".join(str(c).rjust(w) for c, w in zip(cells, widths))


HEADER = ("round", "updates", "rejected", "train loss", "eval loss", "round s")
WIDTHS = (5, 7, 8, 10, 10, 7)


def _round_line(metrics: dict) -> str:
    train = [r for r in metrics["replies"] if r["message_type"].startswith("train")]
    accepted = sum(r["accepted"] for r in train)
    fmt = lambda v: f"{v:.4f}" if isinstance(v, float) else "—"  # noqa: E731
    return _row((metrics["round"], accepted, len(train) - accepted,
                 fmt(metrics["train_metrics"].get("train_loss")), fmt(metrics["evaluate_metrics"].get("eval_loss")),
                 f"{metrics['wall_s']:.2f}"), WIDTHS)


def run_demo(args) -> int:
    out = Path(args.out or f"runs/{time.strftime('%Y%m%d-%H%M%S')}").resolve()
    logs = out / "logs"
    env = dict(os.environ)
    env.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    print(f"FLAME demo: {args.strategy}, {args.rounds} rounds, {args.clients} robot clients; run folder {out}")
    aggregator = start_node("flame_server", "aggregator", logs / "aggregator.log", env=env,
                            strategy=args.strategy, num_rounds=args.rounds, min_clients=args.clients,
                            run_dir=str(out), model="flame_client.apps.toy:make_model")
    clients = [start_robot_client(f"robot_{i}", "flame_client.apps.toy:app", logs, env=env,
                                  node_config=f"partition-id={i}") for i in range(args.clients)]
    print(f"started aggregator (pid {aggregator.pid}) and {len(clients)} clients; logs in {logs}")
    print(_row(HEADER, WIDTHS))
    shown = 1
    try:
        while True:
            path = out / f"round_{shown:03d}.json"
            if path.exists():
                print(_round_line(json.loads(path.read_text())), flush=True)
                shown += 1
                continue
            if aggregator.poll() is not None:
                break
            time.sleep(0.2)
    finally:
        stop_all(clients)
        stop_all([aggregator])
    if aggregator.returncode != 0:
        print(f"the aggregator exited with {aggregator.returncode}; see {logs / 'aggregator.log'}")
        return 1
    print(f"done: global model of every round in {out}/round_*.pt, metrics in round_*.json and summary.json")
    return 0
