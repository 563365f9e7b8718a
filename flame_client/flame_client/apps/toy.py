"""A deterministic toy ClientApp for tests and benchmarks.

Training pulls every array a fixed step towards a per-partition target, so the
outcome of a federation is known exactly and depends on which clients took part.
It works on any ArrayRecord (the paper's 8.7 M-parameter policy included), which
makes it the "trivial training" of the transport benchmark.
"""

import time

import numpy as np
from flwr.app import Array, ArrayRecord, Context, Message, MetricRecord, RecordDict
from flwr.clientapp import ClientApp

from flame_client.progress import report

LEARNING_RATE = 0.5

app = ClientApp()


def make_model():
    """A small initial global model for toy federations (a torch.nn.Module). Torch is imported here, for the
    aggregator: the ClientApp itself needs only NumPy, so a robot hosting it stays lean."""
    import torch

    torch.manual_seed(0)
    return torch.nn.Sequential(torch.nn.Linear(4, 3), torch.nn.ReLU(), torch.nn.Linear(3, 2))


def _partition(context: Context) -> int:
    return int(context.node_config.get("partition-id", 0))


def _target(partition: int) -> float:
    return float(partition + 1)


def _num_examples(partition: int) -> int:
    return 10 * (partition + 1)


def _step_towards(a: np.ndarray, target: float) -> float:
    """Move `a` (the toy's own copy) LEARNING_RATE of the way to `target`, in place; the mean squared distance
    before the step. Float arrays in two passes and one scratch array, as the transport benchmark's trivial
    training should be: its 20 robots share 2 cores, and every pass over a 35 MB model shows in the round."""
    if not np.issubdtype(a.dtype, np.floating) or a.size == 0:
        loss = float(np.mean((target - a) ** 2))
        a[...] = (a + LEARNING_RATE * (target - a)).astype(a.dtype, copy=False)
        return loss
    offset = np.subtract(a, a.dtype.type(target)).reshape(-1)
    loss = float(np.dot(offset, offset)) / offset.size
    offset *= LEARNING_RATE
    a -= offset.reshape(a.shape)
    return loss


@app.train()
def train(msg: Message, context: Context) -> Message:
    partition = _partition(context)
    target = _target(partition)
    # A stand-in for real training time, so tests can stop a client mid-round.
    time.sleep(float(context.node_config.get("train-delay", 0.0)))
    report(stage="running", epoch=1, total_epochs=1, fraction=1.0)
    arrays = msg.content["arrays"].to_numpy_ndarrays()
    losses = [_step_towards(a, target) for a in arrays]
    loss = float(np.mean(losses)) if arrays else 0.0
    metrics = MetricRecord({"num-examples": _num_examples(partition), "train_loss": loss})
    content = RecordDict(
        {
            "arrays": ArrayRecord(
                {k: Array(a) for k, a in zip(msg.content["arrays"].keys(), arrays)}
            ),
            "metrics": metrics,
        }
    )
    return Message(content=content, reply_to=msg)


@app.evaluate()
def evaluate(msg: Message, context: Context) -> Message:
    partition = _partition(context)
    target = _target(partition)
    time.sleep(float(context.node_config.get("evaluate-delay", 0.0)))
    arrays = msg.content["arrays"].to_numpy_ndarrays()
    loss = float(np.mean([np.mean((target - a) ** 2) for a in arrays])) if arrays else 0.0
    metrics = MetricRecord({"num-examples": _num_examples(partition), "eval_loss": loss})
    return Message(content=RecordDict({"metrics": metrics}), reply_to=msg)
