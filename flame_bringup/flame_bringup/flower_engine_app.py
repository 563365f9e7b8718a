"""The transport benchmark's ServerApp, for Flower's own deployment engine (SuperLink + SuperNodes).

The same federation `./flame bench transport` times over ROS 2: FedAvg over every client, each round
sending the paper's policy (BCPolicy at 128 px) to clients hosting the toy ClientApp
(`flame_client.apps.toy:app`), no evaluation. Each round is one `strategy.start()` timed by itself,
as the ROS side's round is, and the times go to the run config's `out` file (JSON), which the benchmark
reads back: what is timed is a round, not the engine's start-up.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

from flwr.app import ArrayRecord, Context
from flwr.serverapp import Grid, ServerApp
from flwr.serverapp.strategy import FedAvg

from flame_learning.policy import BCPolicy

ROUND_TIMEOUT_S = 1800.0

app = ServerApp()


@app.main()
def main(grid: Grid, context: Context) -> None:
    clients, rounds, out = int(context.run_config["clients"]), int(context.run_config["rounds"]), \
        Path(str(context.run_config["out"]))
    arrays = ArrayRecord(BCPolicy().state_dict())
    times = []
    for _ in range(rounds):
        strategy = FedAvg(fraction_evaluate=0.0, min_available_nodes=clients, min_train_nodes=clients)
        started = time.perf_counter()
        result = strategy.start(grid=grid, initial_arrays=arrays, num_rounds=1, timeout=ROUND_TIMEOUT_S)
        times.append(time.perf_counter() - started)
        arrays = result.arrays
    out.write_text(json.dumps({"round_s": times}))
