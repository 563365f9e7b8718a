"""Federations under Flower's own simulation engine (Ray), for the equivalence tests.

    python flower_reference.py toy --strategy fedavg --rounds 3 --clients 3 --out ref.npz
    python flower_reference.py apps --server-app quickstart_app:server_app \
        --client-app quickstart_app:client_app --supernodes 3
"""

import argparse

import numpy as np
from flwr.app import ArrayRecord, Context
from flwr.serverapp import Grid, ServerApp
from flwr.simulation import run_simulation

from flame_client.apps.toy import app as toy_client_app
from flame_client.apps.toy import make_model
from flame_server.strategies import build_strategy
from flame_transport.loading import load_object


def toy_server_app(strategy_name: str, rounds: int, clients: int, out: str) -> ServerApp:
    server_app = ServerApp()

    @server_app.main()
    def run(grid: Grid, context: Context) -> None:
        strategy = build_strategy(strategy_name, min_clients=clients, fraction_train=1.0, fraction_evaluate=1.0,
                                  extra={})
        result = strategy.start(grid=grid, initial_arrays=ArrayRecord(make_model().state_dict()), num_rounds=rounds)
        np.savez(out, **{k: v.numpy() for k, v in result.arrays.items()})

    return server_app


def main() -> None:
    parser = argparse.ArgumentParser()
    sub = parser.add_subparsers(dest="kind", required=True)
    toy = sub.add_parser("toy", help="the toy ClientApp under a strategy by name")
    toy.add_argument("--strategy", required=True)
    toy.add_argument("--rounds", type=int, default=3)
    toy.add_argument("--clients", type=int, default=3)
    toy.add_argument("--out", required=True)
    apps = sub.add_parser("apps", help="any ServerApp + ClientApp pair, by import path")
    apps.add_argument("--server-app", required=True)
    apps.add_argument("--client-app", required=True)
    apps.add_argument("--supernodes", type=int, default=3)
    args = parser.parse_args()
    if args.kind == "toy":
        server_app, client_app, supernodes = (toy_server_app(args.strategy, args.rounds, args.clients, args.out),
                                              toy_client_app, args.clients)
    else:
        server_app, client_app, supernodes = (load_object(args.server_app, "server_app"),
                                              load_object(args.client_app, "client_app"), args.supernodes)
    run_simulation(server_app=server_app, client_app=client_app, num_supernodes=supernodes,
                   backend_config={"client_resources": {"num_cpus": 1, "num_gpus": 0.0}})


if __name__ == "__main__":
    main()
