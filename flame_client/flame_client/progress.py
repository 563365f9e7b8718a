"""Progress reporting from inside a ClientApp.

A stock Flower ClientApp has no progress channel. Code running inside one may call
`report(...)`; hosted by a robot-client node the call becomes Instruction action feedback,
elsewhere (Flower's simulation engine, unit tests) it does nothing.
"""

from __future__ import annotations

import contextlib
import contextvars
from collections.abc import Callable, Iterator
from dataclasses import dataclass


@dataclass(frozen=True)
class Progress:
    stage: str = "running"
    epoch: int = 0
    total_epochs: int = 0
    loss: float = float("nan")
    fraction: float = 0.0


_sink: contextvars.ContextVar[Callable[[Progress], None] | None] = contextvars.ContextVar("flame_progress",
                                                                                         default=None)


def report(**fields) -> None:
    sink = _sink.get()
    if sink is not None:
        sink(Progress(**fields))


@contextlib.contextmanager
def reporting_to(sink: Callable[[Progress], None]) -> Iterator[None]:
    token = _sink.set(sink)
    try:
        yield
    finally:
        _sink.reset(token)
