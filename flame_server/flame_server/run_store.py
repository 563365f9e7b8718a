"""The run folder: the global model after every round and the round's metrics, atomically."""

from __future__ import annotations

import json
import os
import tempfile
from dataclasses import asdict
from pathlib import Path

import torch
from flwr.app import ArrayRecord


def _atomic_write(path: Path, write) -> None:
    """Write to a temporary file beside `path`, then rename: readers never see half a file."""
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


class RunStore:
    def __init__(self, run_dir: Path):
        self.run_dir = Path(run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)

    def model_path(self, server_round: int) -> Path:
        return self.run_dir / f"round_{server_round:03d}.pt"

    def metrics_path(self, server_round: int) -> Path:
        return self.run_dir / f"round_{server_round:03d}.json"

    def save_model(self, server_round: int, arrays: ArrayRecord) -> Path:
        state_dict = arrays.to_torch_state_dict()
        path = self.model_path(server_round)
        _atomic_write(path, lambda f: torch.save(state_dict, f))
        return path

    def save_json(self, path: Path, payload: dict) -> Path:
        text = json.dumps(payload, indent=2, sort_keys=True, default=_jsonable).encode()
        _atomic_write(path, lambda f: f.write(text))
        return path

    def save_metrics(self, server_round: int, payload: dict) -> Path:
        return self.save_json(self.metrics_path(server_round), payload)


def _jsonable(value):
    if hasattr(value, "__dataclass_fields__"):
        return asdict(value)
    if hasattr(value, "items"):
        return dict(value.items())
    raise TypeError(f"cannot write {type(value).__name__} to JSON")
