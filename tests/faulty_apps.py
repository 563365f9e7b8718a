"""ClientApps that send back updates the aggregator must reject, or never answer."""

import time

import numpy as np
from flwr.app import Array, ArrayRecord, Context, Message, MetricRecord, RecordDict
from flwr.clientapp import ClientApp

from flame_client.apps import toy


def _faulty(corrupt, lie=lambda metrics: metrics) -> ClientApp:
    """The toy ClientApp, its arrays passed through `corrupt` and its train metrics through `lie`."""
    app = ClientApp()

    @app.train()
    def train(msg: Message, context: Context) -> Message:
        reply = toy.train(msg, context)
        arrays = reply.content["arrays"]
        names = list(arrays.keys())
        corrupted = {n: Array(corrupt(i, arrays[n].numpy())) for i, n in enumerate(names)}
        metrics = MetricRecord(lie(dict(reply.content["metrics"])))
        return Message(content=RecordDict({"arrays": ArrayRecord(corrupted), "metrics": metrics}), reply_to=msg)

    app.evaluate()(toy.evaluate)
    return app


def _honest(_i, a):
    return a


def _nan(i, a):
    a = a.copy()
    if i == 0:
        a.flat[0] = np.nan
    return a


nan_app = _faulty(_nan)
inf_app = _faulty(lambda i, a: np.full_like(a, np.inf) if i == 1 else a)
wrong_shape_app = _faulty(lambda i, a: a.reshape(-1)[:-1] if i == 0 else a)
wrong_dtype_app = _faulty(lambda i, a: a.astype(np.float64) if i == 0 else a)

# Lies in the metrics: the weight FedAvg trusts, a poisoned loss, a key nobody else sends.
huge_weight_app = _faulty(_honest, lambda m: {**m, "num-examples": 10**9})
inflated_weight_app = _faulty(_honest, lambda m: {**m, "num-examples": 10**6})  # an insider within every cap
negative_weight_app = _faulty(_honest, lambda m: {**m, "num-examples": -30})
nan_loss_app = _faulty(_honest, lambda m: {**m, "train_loss": float("nan")})
extra_metric_app = _faulty(_honest, lambda m: {**m, "bonus": 1.0})


# A ClientApp whose every update holds no arrays at all.
empty_arrays_app = ClientApp()


@empty_arrays_app.train()
def _no_arrays(msg: Message, context: Context) -> Message:
    reply = toy.train(msg, context)
    return Message(content=RecordDict({"arrays": ArrayRecord({}), "metrics": reply.content["metrics"]}), reply_to=msg)


empty_arrays_app.evaluate()(toy.evaluate)


# A ClientApp that hangs in round 1 (it would never answer), and trains like the toy app after.
hang_once_app = ClientApp()


@hang_once_app.train()
def _hang_in_round_one(msg: Message, context: Context) -> Message:
    if msg.content["config"]["server-round"] == 1:
        time.sleep(3600)
    return toy.train(msg, context)


hang_once_app.evaluate()(toy.evaluate)
