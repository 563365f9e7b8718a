"""Federations under Flower's own simulation engine (Ray), for the equivalence tests.

    python flower_reference.py toy --strategy fedavg --rounds 3 --clients 3 --out ref.npz
    python flower_reference.py apps --server-app quickstart_app:server_app \
        --client-app quickstart_app:client_app --supernodes 3 [--run-config "lr=0.1 batch-size=8"]
"""

import argparse
import json
import tempfile
from pathlib import Path

import numpy as np
from flwr.app import ArrayRecord, Context, RecordDict
from flwr.common.config import get_fused_config_from_dir
from flwr.serverapp import Grid, ServerApp
from flwr.simulation import run_simulation
from flwr.simulation.run_simulation import _run_simulation
from flwr.supercore.telemetry import EventType

from flame_client.apps.toy import app as toy_client_app
from flame_client.apps.toy import make_model
from flame_server.strategies import build_strategy
from flame_transport.flower_compat import parse_config
from flame_transport.loading import load_object

RESOURCES = {"client_resources": {"num_cpus": 1, "num_gpus": 0.0}}


def toy_server_app(strategy_name: str, rounds: int, clients: int, out: str) -> ServerApp:
    server_app = ServerApp()

    @server_app.main()
    def run(grid: Grid, context: Context) -> None:
        strategy = build_strategy(strategy_name, min_clients=clients, fraction_train=1.0, fraction_evaluate=1.0,
                                  extra={})
        result = strategy.start(grid=grid, initial_arrays=ArrayRecord(make_model().state_dict()), num_rounds=rounds)
        np.savez(out, **{k: v.numpy() for k, v in result.arrays.items()})

    return server_app


def run_app(server_app: str, client_app: str, supernodes: int, run_config: dict) -> None:
    """The apps as `flwr run` runs a Flower App: its run config in the app's pyproject.toml
    (`[tool.flwr.app.config]`), fused by Flower for the ServerApp's and every ClientApp's Context.
    `run_simulation()` takes no run config (its ClientApps get none) and `flwr run` needs a SuperLink,
    so this enters the Simulation Runtime one step below, where `flwr-simulation` does."""
    app_dir = Path(tempfile.mkdtemp(prefix="flower-app-"))
    table = "\n".join(f"{key} = {json.dumps(value)}" for key, value in run_config.items())
    (app_dir / "pyproject.toml").write_text(
        '[project]\nname = "reference"\nversion = "1.0.0"\n\n[tool.flwr.app]\npublisher = "flame-tests"\n\n'
        f'[tool.flwr.app.components]\nserverapp = "{server_app}"\nclientapp = "{client_app}"\n\n'
        f"[tool.flwr.app.config]\n{table}\n")
    context = Context(run_id=1, node_id=0, node_config={}, state=RecordDict(),
                      run_config=get_fused_config_from_dir(app_dir, {}))
    _run_simulation(num_supernodes=supernodes, exit_event=EventType.PYTHON_API_RUN_SIMULATION_LEAVE,
                    server_app_attr=server_app, client_app_attr=client_app, app_dir=str(app_dir), is_app=True,
                    server_app_context=context, backend_config=RESOURCES)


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
    apps.add_argument("--run-config", default="", help="the app's config, Flower's key=value syntax")
    args = parser.parse_args()
    if args.kind == "toy":
        run_simulation(server_app=toy_server_app(args.strategy, args.rounds, args.clients, args.out),
                       client_app=toy_client_app, num_supernodes=args.clients, backend_config=RESOURCES)
    else:
        for spec, kind in ((args.server_app, "server_app"), (args.client_app, "client_app")):
            load_object(spec, kind)  # a wrong path fails here, by name
        run_app(args.server_app, args.client_app, args.supernodes, parse_config(args.run_config))


if __name__ == "__main__":
    main()
