"""The FLAME ClientApp: behaviour cloning of the robot's own demonstrations.

Node config (`-p node_config:="bag-dir='bags/close_box/env_3' image-size=64"`):
  bag-dir         the robot's demonstration bags (required): a folder of rosbag2 bags (ours, or
                  stock ones of a real-time robot, MCAP or sqlite3), or one bag
  topic-image, topic-joint-states, topic-velocity, topic-gripper, topic-wrist-image
                  where a stock bag holds the robot contract's streams (default: the contract's
                  names under any namespace)
  demos           how many of them to use, the first ones (default: all)
  image-size, image-norm, gripper-input, image-pool, aux-objects, cameras
                  the policy's shape (flame_learning.policy.PolicyConfig), only for instructions that do
                  not carry it: the FLAME ServerApp sends its model's arguments with every instruction
                  (config key `model-args`, a JSON object), and those win; bags are resampled to the
                  policy's image size
  train-fraction  share of episodes trained on, the rest is the local validation split (0.9)
  seed            split and shuffling seed (0)
  torch-threads   threads torch may use in this process (0: torch's default)
  device          where the robot trains: auto (CUDA where torch sees it, else the CPU), cpu or cuda
                  (flame_learning.devices; default auto)
Train config from the strategy: local-epochs, batch-size, learning-rate, weight-decay, augment,
state-dropout, aux-scenes, aux-weight, aux-pretrain-epochs (flame_learning.training.TrainConfig). With
aux-scenes and a policy with an object head, the robot renders that many labelled scenes of its own
environment once (its bags say which environment; the arm in poses from its training frames) and trains
the head on them: nothing of them leaves the robot but the weights. With aux-pretrain-epochs it first
trains the image encoder and the head on the scenes alone, in round 1, before that round's BC.

`flame_client.apps.byzantine` wraps `train_reply` and `robot_setup` for its attacks, and
`flame_client.apps.bc_secagg` serves `train_weights` and `evaluate_weights` through Flower's legacy client
API (which SecAgg+ speaks); the training itself lives only here.
"""

from __future__ import annotations

import functools
import json
from collections.abc import Callable, Mapping, Sequence

import numpy as np
import torch
from flwr.app import ArrayRecord, Context, Message, MetricRecord, RecordDict
from flwr.clientapp import ClientApp

from flame_client.progress import report
from flame_learning.checkpoints import MODEL_ARGS_KEY
from flame_learning.dataset import BagTopics, ClientData, Samples, load_client_data
from flame_learning.devices import resolve_device
from flame_learning.objects import ObjectSamples, render_scenes
from flame_learning.policy import (
    FRONT_VIEW,
    LABEL_AXES,
    NO_OBJECTS,
    PAPER_GRIPPER_INPUT,
    PAPER_IMAGE_NORM,
    PAPER_IMAGE_POOL,
    BCPolicy,
    PolicyConfig,
    policy_from,
)
from flame_learning.training import TrainConfig, action_rmse, pretrain_objects, train
from flame_transport.errors import short

app = ClientApp()
MAX_IMAGE_SIZE = 512  # 4x the paper's; its policy has ~135 M parameters


@functools.lru_cache(maxsize=8)
def _client_data(bag_dir: str, image_size: int, train_fraction: float, seed: int, demos: int | None,
                 topics: BagTopics, labels: str, views: tuple[str, ...]) -> ClientData:
    return load_client_data(bag_dir, image_size, train_fraction, seed, demos, topics, labels, views)


@functools.lru_cache(maxsize=2)
def _scenes(bag_dir: str, environment: str, count: int, seed: int, frame_size: int, image_size: int,
            poses: bytes, views: tuple[str, ...], axes: str) -> ObjectSamples:
    """Labelled scenes of the robot's own environment, rendered once per process (about 10 ms each)."""
    from flame_sim.envs import EnvSpec

    report(stage=f"rendering {count} labelled scenes")
    spec = EnvSpec.from_json(json.loads(environment))
    scenes = render_scenes(spec, count, np.frombuffer(poses).reshape(-1, 8), seed, image_size=frame_size,
                           cameras=views, axes=axes)
    return ObjectSamples.of(scenes, image_size)


def scenes_for(data: ClientData, config: TrainConfig, policy: PolicyConfig, bag_dir: str,
               seed: int) -> ObjectSamples | None:
    """The scenes the train config asks for (None where it asks for none)."""
    if not config.aux_scenes:
        return None
    if policy.aux_objects == NO_OBJECTS:
        raise ValueError(f"the train config asks for {config.aux_scenes} aux-scenes, but the policy has no "
                         "object head (aux_objects 'none')")
    if not data.environment:
        raise ValueError(f"aux-scenes need FLAME bags, which say their environment; {bag_dir} holds stock bags")
    return _scenes(bag_dir, json.dumps(data.environment, sort_keys=True), config.aux_scenes, seed,
                   data.frame_size, policy.image_size, np.ascontiguousarray(data.poses, dtype=float).tobytes(),
                   policy.views, LABEL_AXES[policy.aux_objects])


def _flower_config(msg: Message) -> Mapping:
    return msg.content["config"] if "config" in msg.content else {}


def robot_setup(msg: Message, context: Context) -> tuple[BCPolicy, ClientData, int]:
    """The global model of `msg` as a policy, the robot's demonstrations and its seed."""
    return setup_policy(msg.content["arrays"], _flower_config(msg), context)


def setup_policy(weights: ArrayRecord | Sequence[np.ndarray], flower_config: Mapping,
                 context: Context) -> tuple[BCPolicy, ClientData, int]:
    """The global model as a policy (`weights` by name, or in the policy's state_dict order as Flower's
    legacy API sends them), the robot's demonstrations and its seed."""
    config = context.node_config
    if "bag-dir" not in config:
        raise ValueError("node_config has no 'bag-dir' (the robot's demonstration folder)")
    threads = int(config.get("torch-threads", 0))
    if threads:
        torch.set_num_threads(threads)
    policy = _policy_config(flower_config, config)
    seed = int(config.get("seed", 0))
    demos = int(config["demos"]) if "demos" in config else None
    data = _client_data(str(config["bag-dir"]), policy.image_size, float(config.get("train-fraction", 0.9)), seed,
                        demos, BagTopics.from_node_config(config), policy.labels, policy.views)
    model = policy_from(policy)
    model.load_state_dict(weights.to_torch_state_dict() if isinstance(weights, ArrayRecord)
                          else _in_order(model, weights))
    return model.to(resolve_device(str(config.get("device", "auto")))), data, seed


def _in_order(model: BCPolicy, weights: Sequence[np.ndarray]) -> dict[str, torch.Tensor]:
    names = list(model.state_dict())
    if len(weights) != len(names):
        raise ValueError(f"{len(weights)} arrays for a policy of {len(names)} ({', '.join(names[:3])}, …)")
    return {name: torch.from_numpy(np.asarray(w)) for name, w in zip(names, weights)}


def _policy_config(flower_config: Mapping, node_config) -> PolicyConfig:
    """The policy the instruction's weights are for: its `model-args`, else the node config's keys."""
    if MODEL_ARGS_KEY in flower_config:
        try:
            policy = PolicyConfig.from_json(json.loads(str(flower_config[MODEL_ARGS_KEY])))
        except ValueError as err:  # json's errors are ValueErrors too
            raise ValueError(f"the instruction's {MODEL_ARGS_KEY} is not a BC policy's config: "
                             f"{short(str(err), 200)}") from None
        # The network is built before the weights are checked against it: a lying aggregator must not
        # make a robot allocate gigabytes (the dense layer grows with the square of the image size).
        if policy.image_size > MAX_IMAGE_SIZE:
            raise ValueError(f"the instruction's {MODEL_ARGS_KEY} asks for {policy.image_size} px images; "
                             f"a robot trains at most {MAX_IMAGE_SIZE} px")
        return policy
    return PolicyConfig(image_size=int(node_config.get("image-size", 128)),
                        image_norm=str(node_config.get("image-norm", PAPER_IMAGE_NORM)),
                        gripper_input=str(node_config.get("gripper-input", PAPER_GRIPPER_INPUT)),
                        image_pool=str(node_config.get("image-pool", PAPER_IMAGE_POOL)),
                        aux_objects=str(node_config.get("aux-objects", NO_OBJECTS)),
                        cameras=str(node_config.get("cameras", FRONT_VIEW)))


def train_reply(msg: Message, context: Context,
                poison: Callable[[Samples, int], Samples] | None = None) -> Message:
    """Train the global model on the robot's demonstrations and reply with the result; `poison`
    (a data-poisoning attack) may first replace the training samples, given them and a seed."""
    state, metrics = train_weights(msg.content["arrays"], _flower_config(msg), context, poison)
    return Message(content=RecordDict({"arrays": ArrayRecord(state), "metrics": MetricRecord(metrics)}),
                   reply_to=msg)


def train_weights(weights: ArrayRecord | Sequence[np.ndarray], flower_config: Mapping, context: Context,
                  poison: Callable[[Samples, int], Samples] | None = None) -> tuple[dict[str, torch.Tensor], dict]:
    """The global model trained on the robot's demonstrations (its state_dict) and the train metrics."""
    model, data, seed = setup_policy(weights, flower_config, context)
    server_round = int(flower_config.get("server-round", 0))
    config = TrainConfig.from_flower(flower_config, seed=seed * 100_003 + server_round)
    samples = data.train if poison is None else poison(data.train, config.seed)
    scenes = scenes_for(data, config, model.config, str(context.node_config["bag-dir"]), seed)
    metrics = {}
    if config.aux_pretrain_epochs and server_round == 1:
        metrics["pretrain_loss"] = pretrain_objects(model, scenes, config, on_epoch=lambda epoch, loss: report(
            stage="pretraining on scenes", epoch=epoch, total_epochs=config.aux_pretrain_epochs, loss=loss,
            fraction=epoch / config.aux_pretrain_epochs))
    losses = train(model, samples, config, scenes=scenes, on_epoch=lambda epoch, loss: report(
        stage="training", epoch=epoch, total_epochs=config.local_epochs, loss=loss,
        fraction=epoch / config.local_epochs))
    metrics.update({"num-examples": len(samples), "train_loss": losses.behaviour})
    if losses.objects is not None:
        metrics["aux_loss"] = losses.objects
    return model.cpu().state_dict(), metrics


@app.train()
def train_policy(msg: Message, context: Context) -> Message:
    return train_reply(msg, context)


@app.evaluate()
def evaluate_policy(msg: Message, context: Context) -> Message:
    metrics = evaluate_weights(msg.content["arrays"], _flower_config(msg), context)
    return Message(content=RecordDict({"metrics": MetricRecord(metrics)}), reply_to=msg)


def evaluate_weights(weights: ArrayRecord | Sequence[np.ndarray], flower_config: Mapping, context: Context) -> dict:
    """The global model's action RMSE on the robot's validation split."""
    model, data, _seed = setup_policy(weights, flower_config, context)
    if not len(data.validation):
        raise ValueError(f"{context.node_config['bag-dir']} has too few demonstrations for a validation split "
                         "(at least 2 are needed)")
    return {"num-examples": len(data.validation), "val_rmse": action_rmse(model, data.validation)}
