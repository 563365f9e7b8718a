"""Where torch runs: the `--device auto|cpu|cuda` of robots' training and the central evaluation."""

from __future__ import annotations

import torch

DEVICES = ("auto", "cpu", "cuda")


def resolve_device(name: str) -> torch.device:
    """`auto` is CUDA where torch sees a CUDA device, else the CPU; `cuda` without one is an error that says
    why (a CPU-only torch, or no GPU visible), not a silent fall-back to the CPU."""
    if name not in DEVICES:
        raise ValueError(f"device must be one of {', '.join(DEVICES)}, got {name!r}")
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        build = f"built with CUDA {torch.version.cuda}" if torch.version.cuda else "a CPU-only build"
        raise ValueError(f"device 'cuda' asked for, but torch {torch.__version__} ({build}) sees no CUDA device")
    return torch.device(name)
