"""The same toy federation under Flower's own simulation engine (Ray), for equivalence tests.

    python flower_reference.py --strategy fedavg --rounds 3 --clients 3 --out ref.npz
"""

import argparse

import numpy as np
from flwr.app import ArrayRecord, Context
from flwr.serverapp import Grid, ServerApp
from flwr.simulation import run_simulation

from flame_client.apps.toy import app as client_app
from flame_client.apps.toy import make_model
from flame_server.strategies import build_strategy


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--strategy", required=True)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--clients", type=int, default=3)
    parser.add_argument("--out", required=True)
    args = parser.parse_args()
    server_app = ServerApp()

    @server_app.main()
    def run(grid: Grid, context: Context) -> None:
        strategy = build_strategy(args.strategy, min_clients=args.clients, fraction_train=1.0,
                                  fraction_evaluate=1.0, extra={})
        result = strategy.start(grid=grid, initial_arrays=ArrayRecord(make_model().state_dict()),
                                num_rounds=args.rounds)
        np.savez(args.out, **{k: v.numpy() for k, v in result.arrays.items()})

    run_simulation(server_app=server_app, client_app=client_app, num_supernodes=args.clients,
                   backend_config={"client_resources": {"num_cpus": 1, "num_gpus": 0.0}})


if __name__ == "__main__":
    main()
