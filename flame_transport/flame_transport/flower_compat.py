"""The one place FLAME reaches below Flower's public API (flwr is pinned exactly in requirements.in).

On a Flower upgrade this is the file to check: everything else uses `flwr.app`, `flwr.clientapp`,
`flwr.serverapp` and `flwr.serverapp.strategy` as documented, and what they do not offer is here:

- the process-wide task identity a `Message` needs before it can be built;
- a message id for an instruction (Flower's SuperLink assigns it, and so must a Grid of our own);
- Flower's empty `Run`, which a Grid carries;
- the `key=value` config syntax of `--run-config` / `--node-config`;
- the bytes inside a Flower `Array` (NumPy .npy), read without copying;
- watching a strategy's aggregation (timing and per-round metrics): `Strategy.start` has no hook;
- resuming a run: Flower's round loop from a given round, and a strategy's state between rounds;
- where a legacy workflow (SecAgg+'s) keeps its round and global arrays.
"""

from __future__ import annotations

import io
import math
import pickle
import time
import uuid

import numpy as np
from flwr.app import Array, ArrayRecord, Message, MetricRecord
from flwr.common.config import parse_config_args
from flwr.common.constant import SUPERLINK_NODE_ID, SType
from flwr.server.workflow.constant import MAIN_CONFIGS_RECORD, MAIN_PARAMS_RECORD
from flwr.server.workflow.constant import Key as LegacyKey
from flwr.serverapp.strategy import Strategy
from flwr.supercore.run import Run
from flwr.supercore.task_identity import TaskIdentity

__all__ = ["SUPERLINK_NODE_ID", "Run", "set_task_identity", "assign_message_id", "empty_run", "parse_config",
           "ndarray_view", "ndarray_to_array", "AggregationLog", "observe_aggregation", "continue_rounds",
           "strategy_state", "restore_strategy"]


def set_task_identity(run_id: int, node_id: int) -> None:
    """Flower builds a Message's metadata from the identity of the task running in this process."""
    TaskIdentity.run_id, TaskIdentity.node_id, TaskIdentity.task_id = run_id, node_id, 1


def assign_message_id(message: Message) -> str:
    """Give an outgoing instruction its id, as Flower's SuperLink does on push."""
    message_id = str(uuid.uuid4())
    message.metadata.__dict__["_message_id"] = message_id
    return message_id


def empty_run(run_id: int) -> Run:
    return Run.create_empty(run_id)


def parse_config(text: str) -> dict:
    """`key=value key2='text'` (Flower's --run-config / --node-config syntax) -> a dict."""
    return parse_config_args([text]) if text else {}


# ----------------------------------------------------------------------------- arrays

def ndarray_view(array: Array) -> np.ndarray:
    """A read-only view of a Flower Array's elements, without the copy `Array.numpy()` makes."""
    buffer = io.BytesIO(array.data)
    read_header = {(1, 0): np.lib.format.read_array_header_1_0,
                   (2, 0): np.lib.format.read_array_header_2_0}.get(np.lib.format.read_magic(buffer))
    if read_header is None:
        return array.numpy()
    shape, fortran_order, dtype = read_header(buffer)
    if fortran_order or dtype.hasobject:
        return array.numpy()
    return np.frombuffer(array.data, dtype=dtype, offset=buffer.tell(), count=math.prod(shape)).reshape(shape)


def ndarray_to_array(nd: np.ndarray) -> Array:
    """A Flower Array (NumPy .npy bytes) from an array, in one copy instead of np.save's two."""
    header = io.BytesIO()
    np.lib.format.write_array_header_1_0(header, np.lib.format.header_data_from_array_1_0(nd))
    raw = np.ascontiguousarray(nd).reshape(-1).view(np.uint8)
    return Array(dtype=str(nd.dtype), shape=tuple(nd.shape), stype=SType.NUMPY, data=b"".join([header.getvalue(), raw]))


# ----------------------------------------------------------------------------- strategies

class AggregationLog:
    """What a watched strategy's aggregation did, per round."""

    def __init__(self):
        self.aggregate_s: dict[int, float] = {}
        self.train_metrics: dict[int, dict] = {}
        self.evaluate_metrics: dict[int, dict] = {}
        self.unchanged: set[int] = set()  # rounds whose aggregation produced no new global model


class _Observed(Strategy):
    """Delegates to the wrapped strategy; times its aggregate_train and keeps both metric records."""

    def __init__(self, inner: Strategy, log: AggregationLog):
        self._inner, self._log = inner, log
        self._dtypes: dict[str, str] = {}

    def __getattr__(self, name):  # the strategy's own settings (fraction_train, ...) stay readable
        return getattr(self._inner, name)

    def configure_train(self, server_round, arrays, config, grid):
        self._dtypes = self._dtypes or {name: array.dtype for name, array in arrays.items()}
        return self._inner.configure_train(server_round, arrays, config, grid)

    def aggregate_train(self, server_round: int, replies) -> tuple[ArrayRecord | None, MetricRecord | None]:
        started = time.perf_counter()
        arrays, metrics = self._inner.aggregate_train(server_round, replies)
        # The server optimisers (FedAdam, FedYogi, FedAdagrad) compute in float64: the global model
        # keeps the dtypes it started with, or every robot's float32 update would be refused.
        arrays = None if arrays is None else _with_dtypes(arrays, self._dtypes)
        self._log.aggregate_s[server_round] = time.perf_counter() - started
        self._log.train_metrics[server_round] = dict(metrics) if metrics else {}
        if arrays is None:  # Flower then keeps the old model and says so only in its log
            self._log.unchanged.add(server_round)
        return arrays, metrics

    def configure_evaluate(self, server_round, arrays, config, grid):
        return self._inner.configure_evaluate(server_round, arrays, config, grid)

    def aggregate_evaluate(self, server_round: int, replies) -> MetricRecord | None:
        metrics = self._inner.aggregate_evaluate(server_round, replies)
        self._log.evaluate_metrics[server_round] = dict(metrics) if metrics else {}
        return metrics

    def summary(self) -> None:
        self._inner.summary()


def _with_dtypes(arrays: ArrayRecord, dtypes: dict[str, str]) -> ArrayRecord:
    recast = {name for name, array in arrays.items() if dtypes.get(name, array.dtype) != array.dtype}
    if not recast:
        return arrays
    return ArrayRecord({name: Array(array.numpy().astype(dtypes[name])) if name in recast else array
                        for name, array in arrays.items()})


def observe_aggregation(strategy: Strategy) -> tuple[Strategy, AggregationLog]:
    """The strategy, watched: run `.start(...)` on the first value, read the second as rounds end.

    Flower's `Strategy.start` drives the strategy's own configure/aggregate methods and offers no
    hook around them, so the watched strategy is a delegate that runs the base class's `start`.
    Its class takes the wrapped class's name, so Flower's logs still name the real strategy."""
    if type(strategy).start is not Strategy.start:
        raise TypeError(f"{type(strategy).__name__} overrides Strategy.start; its aggregation cannot be watched")
    log = AggregationLog()
    observed_class = type(type(strategy).__name__, (_Observed,), {"__doc__": _Observed.__doc__})
    return observed_class(strategy, log), log


def continue_rounds(strategy: Strategy, grid, arrays: ArrayRecord, *, first_round: int, num_rounds: int,
                    timeout: float, train_config, evaluate_config, evaluate_fn=None) -> ArrayRecord:
    """Rounds `first_round`..`num_rounds` of a strategy, as `Strategy.start` runs each round (train,
    aggregate, evaluate, aggregate, central evaluation), for a run that resumes: `start` always begins
    at round 1 and evaluates the initial model first. Returns the global arrays after the last round."""
    for server_round in range(first_round, num_rounds + 1):
        replies = grid.send_and_receive(strategy.configure_train(server_round, arrays, train_config, grid),
                                        timeout=timeout)
        aggregated, _metrics = strategy.aggregate_train(server_round, replies)
        if aggregated is not None:
            arrays = aggregated
        replies = grid.send_and_receive(strategy.configure_evaluate(server_round, arrays, evaluate_config, grid),
                                        timeout=timeout)
        strategy.aggregate_evaluate(server_round, replies)
        if evaluate_fn is not None:
            evaluate_fn(server_round, arrays)
    return arrays


def strategy_state(strategy: Strategy) -> bytes:
    """Everything a strategy carries between rounds (server optimiser moments, momentum): Flower keeps
    it in the strategy object's attributes and offers no state API, so the object is pickled whole."""
    return pickle.dumps(strategy._inner if isinstance(strategy, _Observed) else strategy)


def restore_strategy(state: bytes) -> Strategy:
    strategy = pickle.loads(state)
    if not isinstance(strategy, Strategy):
        raise TypeError(f"the saved strategy state holds a {type(strategy).__name__}, not a Flower Strategy")
    return strategy


def legacy_round(context) -> tuple[int, ArrayRecord]:
    """The round a legacy workflow (`flwr.server.workflow.DefaultWorkflow` on a `LegacyContext`) is in, and
    its global arrays: the workflow keeps both in the context's state records, under its own constants."""
    return (int(context.state.config_records[MAIN_CONFIGS_RECORD][LegacyKey.CURRENT_ROUND]),
            context.state.array_records[MAIN_PARAMS_RECORD])
