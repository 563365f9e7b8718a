"""A ServerApp + ClientApp pair in the structure of Flower's fl-dp-sa example: differential privacy with
client-side fixed clipping, and SecAgg+.

It mirrors `examples/fl-dp-sa` (fl_dp_sa/client_app.py, server_app.py, task.py) with its data replaced by
the synthetic task of tests/secagg_app.py: the ClientApp is a `NumPyClient` (one local epoch) behind
`secaggplus_mod` and `fixedclipping_mod`; the ServerApp wraps FedAvg (fraction_fit 0.2, min_fit_clients
from `num-sampled-clients`) in `DifferentialPrivacyClientSideFixedClipping(noise-multiplier,
clipping-norm, num-sampled-clients)` and runs it through a `DefaultWorkflow` whose fit workflow is
`SecAggPlusWorkflow(num-shares, reconstruction-threshold)`. Additions for the tests: the round count is
`num-server-rounds` (the example fixes 3), the batch size `batch-size`, `num-partitions` falls back to the
run config, and the ServerApp saves the final weights to `out`.
"""

import numpy as np
import secagg_app
from flwr.client import ClientApp
from flwr.client.mod import fixedclipping_mod, secaggplus_mod
from flwr.common import Context, Metrics, ndarrays_to_parameters
from flwr.server import Grid, LegacyContext, ServerApp, ServerConfig
from flwr.server.strategy import DifferentialPrivacyClientSideFixedClipping, FedAvg
from flwr.server.workflow import DefaultWorkflow, SecAggPlusWorkflow
from flwr.server.workflow.constant import MAIN_PARAMS_RECORD
from secagg_app import get_weights, load_data, make_net, test


class FlowerClient(secagg_app.FlowerClient):
    """The example's client: one local epoch at lr 0.1, training figures of its own in the fit metrics."""

    def __init__(self, trainloader, testloader) -> None:
        super().__init__(trainloader, testloader, local_epochs=1, learning_rate=0.1)

    def fit(self, parameters, config):
        weights, examples, results = super().fit(parameters, config)
        results["train_loss"], results["train_accuracy"] = test(self.net, self.trainloader, self.device)
        return weights, examples, results


def client_fn(context: Context):
    partition_id = context.node_config["partition-id"]
    num_partitions = context.node_config.get("num-partitions", context.run_config["num-partitions"])
    trainloader, testloader = load_data(partition_id, num_partitions, context.run_config["batch-size"])
    return FlowerClient(trainloader, testloader).to_client()


client_app = ClientApp(client_fn=client_fn, mods=[secaggplus_mod, fixedclipping_mod])


def weighted_average(metrics: list[tuple[int, Metrics]]) -> Metrics:
    examples = sum(n for n, _ in metrics)
    return {key: sum(n * m[key] for n, m in metrics) / examples
            for key in ("train_loss", "train_accuracy", "val_loss", "val_accuracy")}


server_app = ServerApp()


@server_app.main()
def main(grid: Grid, context: Context) -> None:
    num_sampled_clients = context.run_config["num-sampled-clients"]
    fraction_fit = 0.2
    strategy = FedAvg(fraction_fit=fraction_fit, fraction_evaluate=0.0,
                      min_fit_clients=int(num_sampled_clients * fraction_fit),
                      fit_metrics_aggregation_fn=weighted_average,
                      initial_parameters=ndarrays_to_parameters(get_weights(make_net())))
    strategy = DifferentialPrivacyClientSideFixedClipping(
        strategy, noise_multiplier=context.run_config["noise-multiplier"],
        clipping_norm=context.run_config["clipping-norm"], num_sampled_clients=num_sampled_clients)
    out = str(context.run_config["out"])
    context = LegacyContext(context=context, config=ServerConfig(num_rounds=context.run_config["num-server-rounds"]),
                            strategy=strategy)
    DefaultWorkflow(fit_workflow=SecAggPlusWorkflow(
        num_shares=context.run_config["num-shares"],
        reconstruction_threshold=context.run_config["reconstruction-threshold"]))(grid, context)
    final = context.state.array_records[MAIN_PARAMS_RECORD]
    np.savez(out, *[array.numpy() for array in final.values()])


# The same ClientApp without its mods, for robots given them as a parameter (-p client_mods:=...).
bare_client_app = ClientApp(client_fn=client_fn)
