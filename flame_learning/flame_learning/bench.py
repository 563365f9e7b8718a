"""`./flame bench train`: local training speed against a bare torch loop, same model, same data,
same run (the machines are noisy, so only the ratios travel): each candidate speed-up alone, and what
flame's train() does with the ones kept. (`./flame bench rollout`: bench_rollout.)"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import torch
from flwr.app import ArrayRecord, ConfigRecord, Message, RecordDict
from flwr.app.message_type import MessageType

from flame_transport.flower_compat import SUPERLINK_NODE_ID, set_task_identity

from .dataset import Samples
from .policy import make_policy
from .training import TrainConfig, train

SAMPLES = 512
BATCH = 32
# The robots' (flame_bringup.benchmark starts each with torch-threads=1); torch's default is checked after.
ROBOT_THREADS = 1


def synthetic_samples(image_size: int, count: int = SAMPLES) -> Samples:
    g = torch.Generator().manual_seed(0)
    return Samples(images=torch.randint(0, 256, (count, 3, image_size, image_size), dtype=torch.uint8, generator=g),
                   states=torch.rand(count, 8, generator=g) * 2 - 1, actions=torch.rand(count, 8, generator=g) * 2 - 1)


@dataclass(frozen=True)
class Tweak:
    """One candidate speed-up of the bare loop (all off: bare eager torch)."""

    float_per_batch: bool = False   # keep the frames uint8 and convert each batch (train()'s memory-saving way)
    adam: dict = field(default_factory=dict)  # Adam's implementation: foreach=True, fused=True
    channels_last: bool = False     # NHWC model and batches (oneDNN's preferred layout)
    compile: bool = False           # torch.compile of the model, its compile time counted


def bare_loop(model: torch.nn.Module, data: Samples, epochs: int, tweak: Tweak = Tweak()) -> list[float]:
    """The baseline: images already float, fixed batches, nothing else; returns each epoch's mean loss."""
    images = None if tweak.float_per_batch else data.images.float() / 255.0
    if tweak.channels_last:
        model = model.to(memory_format=torch.channels_last)
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3, **tweak.adam)
    forward = _compiled(model) if tweak.compile else model
    loss_fn = torch.nn.MSELoss()
    model.train()
    losses = []
    for _ in range(epochs):
        total = 0.0
        for start in range(0, len(data), BATCH):
            end = start + BATCH
            batch = data.images[start:end].float() / 255.0 if images is None else images[start:end]
            if tweak.channels_last:
                batch = batch.contiguous(memory_format=torch.channels_last)
            loss = loss_fn(forward(batch, data.states[start:end]), data.actions[start:end])
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            total += loss.item() * len(batch)
        losses.append(total / len(data))
    return losses


def _compiled(model: torch.nn.Module) -> Callable:
    # A robot builds a fresh model every round, so every run compiles anew; dynamo's reset keeps its
    # per-function recompile limit (after which it runs eager, silently) out of the measurement.
    torch._dynamo.reset()
    return torch.compile(model)


def train_losses(data: Samples, image_size: int, epochs: int, fused_adam: bool = True) -> list[float]:
    """flame's train() on a fresh policy: each epoch's mean loss."""
    losses = []
    train(make_policy(image_size), data, TrainConfig(local_epochs=epochs, learning_rate=1e-3),
          on_epoch=lambda _epoch, loss: losses.append(loss), fused_adam=fused_adam)
    return losses


def round_with_records(data: Samples, image_size: int, epochs: int) -> list[float]:
    """What the ClientApp does around training: weights in from a Flower message, training, weights out."""
    model = make_policy(image_size)
    set_task_identity(run_id=1, node_id=SUPERLINK_NODE_ID)
    msg = Message(content=RecordDict({"arrays": ArrayRecord(model.state_dict()),
                                      "config": ConfigRecord({"local-epochs": epochs, "learning-rate": 1e-3})}),
                  dst_node_id=1, message_type=MessageType.TRAIN)
    model.load_state_dict(msg.content["arrays"].to_torch_state_dict())
    losses = []
    train(model, data, TrainConfig.from_flower(msg.content["config"], seed=0),
          on_epoch=lambda _epoch, loss: losses.append(loss))
    ArrayRecord(model.state_dict())
    return losses


@dataclass(frozen=True)
class Variant:
    name: str
    run: Callable[[Samples, int, int], list[float]]  # (data, image size, epochs) -> each epoch's mean loss
    reference: str  # the variant whose loss curve this one's is compared with


BARE = "bare eager torch (baseline)"
TRAIN_BEFORE = "flame train(), torch's per-parameter Adam (before)"


def _bare(tweak: Tweak) -> Callable[[Samples, int, int], list[float]]:
    return lambda data, size, epochs: bare_loop(make_policy(size), data, epochs, tweak)


VARIANTS = (
    Variant(BARE, _bare(Tweak()), BARE),
    Variant("+ uint8 frames, float per batch", _bare(Tweak(float_per_batch=True)), BARE),
    Variant("+ Adam(foreach=True)", _bare(Tweak(adam={"foreach": True})), BARE),
    Variant("+ Adam(fused=True)", _bare(Tweak(adam={"fused": True})), BARE),
    Variant("+ channels_last", _bare(Tweak(channels_last=True)), BARE),
    Variant("+ torch.compile (compile time included)", _bare(Tweak(compile=True)), BARE),
    BEFORE := Variant(TRAIN_BEFORE, lambda data, size, epochs: train_losses(data, size, epochs, fused_adam=False),
                      TRAIN_BEFORE),
    CHOSEN := Variant("flame train(), chosen: Adam(fused=True)", train_losses, TRAIN_BEFORE),
    Variant("chosen, with weights in/out as Flower records", round_with_records, TRAIN_BEFORE),
)
# Checked at torch's default threads as well: the baseline, and train() before and after.
DEFAULT_THREADS_VARIANTS = (VARIANTS[0], BEFORE, CHOSEN)


def _time(fn) -> float:
    started = time.perf_counter()
    fn()
    return time.perf_counter() - started


@dataclass
class Measured:
    seconds: list[float] = field(default_factory=list)
    losses: list[float] | None = None
    failure: str = ""


def _measure(variants, sizes, repeats: int, epochs: int) -> dict[tuple[str, int], Measured]:
    """Each variant at each image size, `repeats` times, interleaved: drifts in the machine's load (other
    processes share its two cores) hit every variant alike, and each keeps its best time."""
    results = {(v.name, size): Measured() for v in variants for size in sizes}
    for size in sizes:
        data = synthetic_samples(size)
        for _ in range(repeats):
            for variant in variants:
                measured = results[variant.name, size]
                if measured.failure:
                    continue
                started = time.perf_counter()
                try:
                    measured.losses = variant.run(data, size, epochs)
                except Exception as err:  # noqa: BLE001 - torch.compile fails in many ways without a toolchain
                    measured.failure = f"failed: {type(err).__name__}: {str(err).splitlines()[0][:80]}"
                    continue
                measured.seconds.append(time.perf_counter() - started)
    return results


def _loss_agreement(measured: Measured, reference: Measured) -> str:
    """The largest relative difference between the two runs' per-epoch mean losses (same seed, same data)."""
    if measured is reference:
        return "reference"
    if reference.losses is None:
        return "-"
    worst = max(abs(a - b) / abs(b) for a, b in zip(measured.losses, reference.losses))
    return f"{worst:.1e}"


def _table(variants, sizes, results, epochs: int) -> list[str]:
    header = "| variant | " + " | ".join(f"{s}×{s} samples/s | vs bare | loss Δ" for s in sizes) + " |"
    lines = [header, "|---|" + "---|---|---|" * len(sizes)]
    for variant in variants:
        cells = []
        for size in sizes:
            measured, bare = results[variant.name, size], results[BARE, size]
            if measured.failure:
                cells += [measured.failure, "", ""]
                continue
            rate = SAMPLES * epochs / min(measured.seconds)
            cells += [f"{rate:,.0f}", f"{min(bare.seconds) / min(measured.seconds):.2f}×",
                      _loss_agreement(measured, results[variant.reference, size])]
        lines.append(f"| {variant.name} | " + " | ".join(cells) + " |")
    return lines


def run_train_benchmark(repeats: int = 3, epochs: int = 2, sizes: tuple[int, ...] = (64, 128)) -> int:
    default_threads = torch.get_num_threads()
    print(f"{SAMPLES} samples × {epochs} epochs, batch {BATCH}, best of {repeats} interleaved repeats; "
          "loss Δ: the largest relative difference of an epoch's mean loss from the reference's (the bare "
          f"loop's, or train()'s before) on the same seed and data\n\n{ROBOT_THREADS} torch thread (as robots run):\n")
    try:
        torch.set_num_threads(ROBOT_THREADS)
        results = _measure(VARIANTS, sizes, repeats, epochs)
        print("\n".join(_table(VARIANTS, sizes, results, epochs)), flush=True)
        torch.set_num_threads(default_threads)
        print(f"\ntorch's default, {default_threads} threads:\n")
        results = _measure(DEFAULT_THREADS_VARIANTS, sizes, repeats, epochs)
        print("\n".join(_table(DEFAULT_THREADS_VARIANTS, sizes, results, epochs)), flush=True)
    finally:
        torch.set_num_threads(default_threads)
    return 0
