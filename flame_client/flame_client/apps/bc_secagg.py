"""The FLAME ClientApp under secure aggregation (SecAgg+): the same behaviour cloning as
`flame_client.apps.bc`, behind Flower's `secaggplus_mod`.

SecAgg+ (Flower's `SecAggPlusWorkflow` on the aggregator, `secaggplus_mod` here) speaks Flower's legacy
client API: its train messages carry the weights as an ordered list and its masked reply is built from
a `FitRes`. So this app is a `NumPyClient`, as Flower's flower-secure-aggregation example is, whose fit
and evaluate are `bc.train_weights` and `bc.evaluate_weights`: the weights come in the policy's state_dict
order, which the aggregator's model shares (its model-args travel in every config). The robot masks its
update before it leaves; the aggregator only ever sees the sum. Node config: as `flame_client.apps.bc`.
"""

from __future__ import annotations

from flwr.client import ClientApp, NumPyClient
from flwr.client.mod import secaggplus_mod
from flwr.common import Context

from flame_client.apps import bc


class BCClient(NumPyClient):
    def __init__(self, context: Context):
        self.context = context

    def fit(self, parameters, config):
        state, metrics = bc.train_weights(parameters, config, self.context)
        return [tensor.numpy() for tensor in state.values()], int(metrics["num-examples"]), metrics

    def evaluate(self, parameters, config):
        metrics = bc.evaluate_weights(parameters, config, self.context)
        return float(metrics["val_rmse"]), int(metrics["num-examples"]), metrics


def client_fn(context: Context):
    return BCClient(context).to_client()


app = ClientApp(client_fn=client_fn, mods=[secaggplus_mod])
