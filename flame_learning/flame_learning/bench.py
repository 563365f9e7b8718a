"""`./flame bench train`: local training speed against a bare torch loop, same model, same data,
same run (the machines are noisy, so only the ratios travel). (`./flame bench rollout`: bench_rollout.)"""

from __future__ import annotations

import time

import torch
from flwr.app import ArrayRecord, ConfigRecord, Message, RecordDict
from flwr.app.message_type import MessageType

from flame_transport.flower_compat import SUPERLINK_NODE_ID, set_task_identity

from .dataset import Samples
from .policy import make_policy
from .training import TrainConfig, train

SAMPLES = 512
BATCH = 32


def synthetic_samples(image_size: int, count: int = SAMPLES) -> Samples:
    g = torch.Generator().manual_seed(0)
    return Samples(images=torch.randint(0, 256, (count, 3, image_size, image_size), dtype=torch.uint8, generator=g),
                   states=torch.rand(count, 8, generator=g) * 2 - 1, actions=torch.rand(count, 8, generator=g) * 2 - 1)


def bare_loop(model: torch.nn.Module, data: Samples, epochs: int) -> None:
    """The baseline: images already float, fixed batches, nothing else."""
    images = data.images.float() / 255.0
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3)
    loss_fn = torch.nn.MSELoss()
    model.train()
    for _ in range(epochs):
        for start in range(0, len(data), BATCH):
            end = start + BATCH
            loss = loss_fn(model(images[start:end], data.states[start:end]), data.actions[start:end])
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()


def round_with_records(data: Samples, image_size: int, epochs: int) -> None:
    """What the ClientApp does around training: weights in from a Flower message, training, weights out."""
    model = make_policy(image_size)
    set_task_identity(run_id=1, node_id=SUPERLINK_NODE_ID)
    msg = Message(content=RecordDict({"arrays": ArrayRecord(model.state_dict()),
                                      "config": ConfigRecord({"local-epochs": epochs})}),
                  dst_node_id=1, message_type=MessageType.TRAIN)
    model.load_state_dict(msg.content["arrays"].to_torch_state_dict())
    train(model, data, TrainConfig.from_flower(msg.content["config"], seed=0))
    ArrayRecord(model.state_dict())


def _time(fn) -> float:
    started = time.perf_counter()
    fn()
    return time.perf_counter() - started


def run_train_benchmark(repeats: int = 3, epochs: int = 2) -> int:
    print(f"threads {torch.get_num_threads()}, {SAMPLES} samples × {epochs} epochs, batch {BATCH}, "
          f"best of {repeats}")
    print("| image | bare torch loop samples/s | flame train() | ratio "
          "| with weights in/out as Flower records | ratio |\n|---|---|---|---|---|---|")
    for size in (64, 128):
        data = synthetic_samples(size)
        bare, ours, app = [], [], []
        for _ in range(repeats):  # interleaved, so drifts in machine load hit all three alike
            # Each lambda runs at once, inside this iteration: the loop variables are the ones meant.
            bare.append(_time(lambda: bare_loop(make_policy(size), data, epochs)))  # noqa: B023
            ours.append(_time(lambda: train(make_policy(size), data,  # noqa: B023
                                            TrainConfig(local_epochs=epochs, learning_rate=1e-3))))
            app.append(_time(lambda: round_with_records(data, size, epochs)))  # noqa: B023
        rate = lambda times: SAMPLES * epochs / min(times)  # noqa: E731
        print(f"| {size}×{size} | {rate(bare):,.0f} | {rate(ours):,.0f} | {min(bare) / min(ours):.2f}× | "
              f"{rate(app):,.0f} | {min(bare) / min(app):.2f}× |", flush=True)
    return 0
