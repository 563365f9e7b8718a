"""Where a run keeps its global policies, and loading one back: for the aggregator that writes
them, and for whoever deploys one (the policy node)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import torch

from .policy import (
    CHANNELS,
    FRONT_AND_WRIST,
    FRONT_VIEW,
    GRIPPER_INPUTS,
    IMAGE_NORMS,
    NO_OBJECTS,
    OBJECT_HEAD_KEY,
    PAPER_GRIPPER_INPUT,
    PAPER_IMAGE_POOL,
    SPATIAL_SOFTMAX,
    STATE_ENCODER_KEY,
    TCP_OFFSET,
    WRIST_ENCODER_PREFIX,
    BCPolicy,
    PolicyConfig,
    dense_weight_key,
    policy_from,
    pool_cells_key,
)

EVALUATION_FILE = "evaluation.json"  # the run's final evaluation; its best_round is the round to deploy
_FIRST_DENSE = {dense_weight_key(image_norm): image_norm for image_norm in IMAGE_NORMS}
_POOL_CELLS = {image_norm: pool_cells_key(image_norm) for image_norm in IMAGE_NORMS}
_GRIPPER_INPUT_OF_STATE_DIM = {PolicyConfig(gripper_input=g).state_dim: g for g in GRIPPER_INPUTS}


class CheckpointError(ValueError):
    """A checkpoint that cannot be used, with the reason."""


POLICY_FACTORY = "flame_learning.policy:make_policy"  # the aggregator's `model` that builds the BC policy
# The key of an instruction's ConfigRecord that carries the model's arguments (a JSON object) to robots.
MODEL_ARGS_KEY = "model-args"


def model_path(run_dir: Path, server_round: int) -> Path:
    return Path(run_dir) / f"round_{server_round:03d}.pt"


def model_spec_path(checkpoint: Path) -> Path:
    """Beside round_NNN.pt, round_NNN.model.json: the factory and arguments that build its network."""
    return Path(checkpoint).with_suffix(".model.json")


def model_spec(model: str, model_args: dict) -> dict:
    return {"model": model, "model_args": model_args}


def read_policy_config(checkpoint: Path) -> PolicyConfig | None:
    """The policy config written beside a checkpoint, or None where there is none (runs before it was
    written, or a model that is not the BC policy)."""
    path = model_spec_path(checkpoint)
    if not path.is_file():
        return None
    try:
        spec = json.loads(path.read_text())
        if spec.get("model") != POLICY_FACTORY:
            return None
        return PolicyConfig.from_json(spec["model_args"])
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as err:
        raise CheckpointError(f"{path}: not a model spec ({type(err).__name__}: {err})") from None


def best_round(run_dir: Path) -> int:
    """The round a finished run found best on validation (its evaluation.json)."""
    path = Path(run_dir) / EVALUATION_FILE
    try:
        return int(json.loads(path.read_text())["best_round"])
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise CheckpointError(f"{path}: no best round ({type(err).__name__}: {err}); is the run finished?") from None


def policy_config_of(state_dict: dict) -> PolicyConfig:
    """The image size, image encoder, state input, object head and cameras a BC policy's weights were built for
    (an object head reads as tcp_offset: hand_offset's arrays are the same shapes, its model.json says which)."""
    # Only the dense layer's weight is a matrix (the grouped encoder's image_encoder.7 is a GroupNorm's).
    found = [(key, norm) for key, norm in _FIRST_DENSE.items() if _matrix(state_dict, key) is not None]
    if len(found) != 1:
        raise CheckpointError(f"not a BC policy's weights: not one of {' or '.join(_FIRST_DENSE)} "
                              "of shape (256, k)")
    key, image_norm = found[0]
    cells = _matrix(state_dict, _POOL_CELLS[image_norm])
    if cells is not None:  # a spatial softmax: its cells are the last feature maps' (side², 2)
        side, image_pool = math.isqrt(cells.shape[0]), SPATIAL_SOFTMAX
        if not side or side * side != cells.shape[0] or cells.shape[1] != 2:
            raise CheckpointError(f"{_POOL_CELLS[image_norm]} is {tuple(cells.shape)}: not (side², 2)")
    else:
        inputs, image_pool = state_dict[key].shape[1], PAPER_IMAGE_POOL
        side = math.isqrt(inputs // CHANNELS[-1])
        if not side or side * side * CHANNELS[-1] != inputs:
            raise CheckpointError(f"{key} has {inputs} inputs: not {CHANNELS[-1]} × a square")
    state_weight = _matrix(state_dict, STATE_ENCODER_KEY)
    state_dim = None if state_weight is None else state_weight.shape[1]
    # A missing or misshapen array is named when the arrays are loaded (load_policy).
    return PolicyConfig(image_size=8 * side, image_norm=image_norm, image_pool=image_pool,
                        gripper_input=_GRIPPER_INPUT_OF_STATE_DIM.get(state_dim, PAPER_GRIPPER_INPUT),
                        aux_objects=TCP_OFFSET if OBJECT_HEAD_KEY in state_dict else NO_OBJECTS,
                        cameras=FRONT_AND_WRIST if any(k.startswith(WRIST_ENCODER_PREFIX) for k in state_dict)
                        else FRONT_VIEW)


def _matrix(state_dict: dict, key: str) -> torch.Tensor | None:
    value = state_dict.get(key)
    return value if isinstance(value, torch.Tensor) and value.dim() == 2 else None


def load_policy(path: Path, image_size: int = 0) -> BCPolicy:
    """The BC policy in a checkpoint (a torch state_dict, as the aggregator writes them); with
    `image_size`, the checkpoint must be for that size."""
    path = Path(path)
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except FileNotFoundError:
        raise CheckpointError(f"no checkpoint {path}") from None
    except Exception as err:  # noqa: BLE001 - torch raises many types for a bad file
        raise CheckpointError(f"cannot read checkpoint {path}: {type(err).__name__}: {err}") from None
    if not isinstance(state, dict):
        raise CheckpointError(f"{path} holds a {type(state).__name__}, not a state_dict")
    # Older runs wrote no spec: their weights' shapes tell the network.
    config = read_policy_config(path) or policy_config_of(state)
    size = config.image_size
    if image_size and size != image_size:
        raise CheckpointError(f"{path} is a policy for {size}x{size} images, not {image_size}x{image_size}")
    model = policy_from(config)
    try:
        model.load_state_dict(state)
    except RuntimeError as err:
        raise CheckpointError(f"{path}: its arrays do not fit the BC policy: {str(err)[:500]}") from None
    return model.eval()
