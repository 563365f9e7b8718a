"""The FLAME paper's behaviour-cloning policy (docs/ARCHITECTURE.md, "The policy")."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import torch
from torch import nn

from flame_transport.panda_spec import ARM_JOINTS

from .knobs import check_knobs, knob
from .normalization import LABELS
from .objects import OBJECT_DIM

# How the image encoder normalises its activations. "none" is the paper's encoder. "group" puts a
# GroupNorm (8 groups) after each convolution and a LayerNorm on the 256 image features, each before
# its ReLU: in the paper's encoder the image features' spread over frames starts 20-30x smaller than
# the state features', and on scoop_with_spatula trained with shifts and colour jitter every image
# unit's ReLU is dead by round 4 (the policy drives blind). Neither norm keeps running statistics, so
# federated averaging averages every array the same way.
PAPER_IMAGE_NORM = "none"
IMAGE_NORMS = (PAPER_IMAGE_NORM, "group")
GROUPS = 8

# Whether the policy sees the gripper flag, the 8th number of the robot's state (the gripper command in
# force). "flag" is the paper's. With it, every frame but one of a demonstration has an action gripper
# equal to the flag: the one frame that closes on the object. A regression that copies the flag fits all
# the others, so the policy never closes (the copycat problem of behaviour cloning from histories);
# "none" leaves it out, and the gripper is then told from the image and the joint positions.
PAPER_GRIPPER_INPUT = "flag"
GRIPPER_INPUTS = (PAPER_GRIPPER_INPUT, "none")

# How the last convolution's feature maps become the encoder's 256 image features. "flatten" is the
# paper's: every feature map's every cell into one dense layer, which must learn where things are from
# 128 * (size/8)^2 weights per feature. "spatial_softmax" takes a softmax over each map's cells and
# keeps its expected image coordinates (x, y), one keypoint per channel, into the dense layer: the
# image features are then where each feature fires (Levine et al. 2016, robomimic's default for
# image BC), the thing a grasp needs.
PAPER_IMAGE_POOL = "flatten"
SPATIAL_SOFTMAX = "spatial_softmax"
IMAGE_POOLS = (PAPER_IMAGE_POOL, SPATIAL_SOFTMAX)
CHANNELS = (32, 64, 128)

# Whether the policy also says where the task's objects are (flame_learning.objects), beyond the paper.
# "tcp_offset" adds a linear head on the image features alone predicting each key object's offset from
# the gripper, trained on labelled scenes of the robot's own environment (TrainConfig.aux_scenes): the
# encoder is then taught to find the objects directly, not only through the actions. "none" is the
# paper's network, key for key.
NO_OBJECTS = "none"
TCP_OFFSET = "tcp_offset"
# The same head, its offsets in the gripper's own axes: what a wrist camera, turning with the hand, shows.
HAND_OFFSET = "hand_offset"
AUX_OBJECTS = (NO_OBJECTS, TCP_OFFSET, HAND_OFFSET)
LABEL_AXES = {TCP_OFFSET: "world", HAND_OFFSET: "hand"}  # flame_learning.objects' axes of each head's labels
OBJECT_HEAD_KEY = "object_head.weight"

# Which cameras the policy sees, beyond the paper (FLAME's policy sees the front camera only). Each view
# has its own image encoder; their features are concatenated. Images carry the views stacked on the
# channel axis, 3 channels each, in this order.
FRONT_VIEW = "front"
FRONT_AND_WRIST = "front_wrist"
CAMERA_VIEWS = {FRONT_VIEW: ("front",), FRONT_AND_WRIST: ("front", "wrist")}
WRIST_ENCODER_PREFIX = "wrist_encoder."
IMAGE_FEATURES = 256  # what each view's encoder gives


@dataclass(frozen=True)
class PolicyConfig:
    """The policy's shape. It travels with the model: the aggregator sends it to the robots with every
    instruction and writes it beside every checkpoint (checkpoints.py), so both build the same network."""

    image_size: int = knob(128, "the policy's input image size in pixels (the paper's: 128); bags are resampled",
                           valid=lambda v: v >= 8 and v % 8 == 0, expect="a positive multiple of 8", axis=True)
    action_dim: int = 8
    image_norm: str = knob(PAPER_IMAGE_NORM, "norms in the policy's image encoder, beyond the paper: group "
                           "(GroupNorm after each convolution, LayerNorm on the image features) or none (the "
                           "paper's)", choices=IMAGE_NORMS, axis=True)
    gripper_input: str = knob(PAPER_GRIPPER_INPUT, "whether the policy sees the gripper flag, beyond the paper: "
                              "none leaves it out of the state (the gripper is told from the image and joints), "
                              "flag keeps it (the paper's)", choices=GRIPPER_INPUTS, axis=True)
    image_pool: str = knob(PAPER_IMAGE_POOL, "how the image encoder pools its feature maps, beyond the paper: "
                           "spatial_softmax (one keypoint per channel) or flatten (the paper's)",
                           choices=IMAGE_POOLS, axis=True)
    labels: str = knob("commanded", "what the policy learns to output: commanded (the expert's commands scaled by "
                       "the Panda's velocity limits, the gripper ±1) or elsa (ELSA's: the measured joint velocities "
                       "in rad/s and the next gripper state 0/1, unscaled; at rollout the joints clamped to ±1 "
                       "rad/s, the gripper open where (p+1)/2 > 0.5)", choices=LABELS, axis=True)
    aux_objects: str = knob(NO_OBJECTS, "beyond the paper: tcp_offset adds a head predicting the task's key objects' "
                            "offsets from the gripper (world axes) from the image features, trained on rendered "
                            "scenes of the robot's own environment (--aux-scenes); hand_offset the same in the "
                            "gripper's own axes (for the wrist camera); none (the paper's) has no such head",
                            choices=AUX_OBJECTS, axis=True)
    cameras: str = knob(FRONT_VIEW, "beyond the paper: front_wrist adds the wrist camera's view, with its own image "
                        "encoder, to the front one (bags and robots must carry camera/wrist); front is the paper's",
                        choices=tuple(CAMERA_VIEWS), axis=True)

    def __post_init__(self):
        check_knobs(self)

    def to_json(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_json(cls, data) -> PolicyConfig:
        """From `to_json`'s dict (as sent by an aggregator, which may lie): a ValueError names what is wrong."""
        if not isinstance(data, dict):
            raise ValueError(f"a policy config is a JSON object, got {type(data).__name__}")
        known = {f.name: f for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - set(known))
        if unknown:
            raise ValueError(f"policy config: unknown key(s) {', '.join(unknown)}; known: {', '.join(known)}")
        for key, value in data.items():
            if type(value) is not type(known[key].default):
                raise ValueError(f"policy config: {key} must be of type {type(known[key].default).__name__}, "
                                 f"got {value!r}")
        return cls(**data)

    @property
    def views(self) -> tuple[str, ...]:
        """The cameras whose frames the policy reads, in the order their channels are stacked."""
        return CAMERA_VIEWS[self.cameras]

    @property
    def state_dim(self) -> int:
        """How many of the robot's state numbers (normalization.normalize_state) the policy reads."""
        return ARM_JOINTS + (self.gripper_input == PAPER_GRIPPER_INPUT)


class BCPolicy(nn.Module):
    """RGB image -> CNN (32, 64, 128; 3x3, stride 2) -> FC 256; state -> MLP 256 -> 128;
    concatenated (384) -> FC 512 -> action with Tanh (actions are normalised to [-1, 1]).
    About 8.7 M parameters at 128x128. `config.image_norm` adds norms to the image encoder
    (beyond the paper; the paper's encoder keeps its layer indices, so its checkpoints load), and
    `config.gripper_input` "none" leaves the gripper flag out of the state it reads, and
    `config.image_pool` SPATIAL_SOFTMAX feeds keypoints instead of flattened maps to the dense
    layer (both beyond the paper). `config.cameras` front_wrist gives the wrist view an encoder of its
    own (wrist_encoder, the front one's architecture) and the head both views' features."""

    def __init__(self, config: PolicyConfig = PolicyConfig()):
        super().__init__()
        self.config = config
        self.image_encoder = _image_encoder(config)
        if config.cameras == FRONT_AND_WRIST:
            self.wrist_encoder = _image_encoder(config)
        features = IMAGE_FEATURES * len(config.views)
        self.state_encoder = nn.Sequential(
            nn.Linear(config.state_dim, 256), nn.ReLU(), nn.Linear(256, 128), nn.ReLU(),
        )
        self.head = nn.Sequential(nn.Linear(features + 128, 512), nn.ReLU(), nn.Linear(512, config.action_dim),
                                  nn.Tanh())
        if config.aux_objects != NO_OBJECTS:
            self.object_head = nn.Linear(features, OBJECT_DIM)

    def forward(self, image: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        """image: (B, 3 × views, H, W) in [-1, 1] (see normalization.pixels), the views of
        `config.views` stacked on the channel axis; state: (B, 8) normalised, of which the policy reads
        the first `config.state_dim`."""
        return self.act(self.encode(image), state)

    def encode(self, image: torch.Tensor) -> torch.Tensor:
        """(B, IMAGE_FEATURES × views): the image features, each view's from its own encoder."""
        if image.shape[1] != 3 * len(self.config.views):
            raise ValueError(f"images of {image.shape[1]} channels for a policy of the camera(s) "
                             f"{', '.join(self.config.views)} ({3 * len(self.config.views)} channels)")
        if self.config.cameras == FRONT_VIEW:
            return self.image_encoder(image)
        return torch.cat([self.image_encoder(image[:, :3]), self.wrist_encoder(image[:, 3:])], dim=1)

    def act(self, image_features: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        """The action from the image encoder's features and the state (forward, in two steps)."""
        state = state[:, :self.config.state_dim]
        return self.head(torch.cat([image_features, self.state_encoder(state)], dim=1))

    def perception_parameters(self) -> list[nn.Parameter]:
        """The image encoder(s)' and the object head's parameters: what learns from labelled scenes alone
        (the action head and the state encoder are behaviour cloning's)."""
        return [p for name, p in self.named_parameters() if not name.startswith(("head.", "state_encoder."))]

    def locate(self, image_features: torch.Tensor) -> torch.Tensor:
        """(B, OBJECT_DIM): where the key objects are relative to the gripper (flame_learning.objects'
        units), from the image features alone; only with `config.aux_objects`."""
        if self.config.aux_objects == NO_OBJECTS:
            raise ValueError("this policy has no object head (aux_objects 'none')")
        return self.object_head(image_features)


def _image_encoder(config: PolicyConfig) -> nn.Sequential:
    grouped = config.image_norm == "group"
    layers: list[nn.Module] = []
    for channels_in, channels_out in zip((3, *CHANNELS), CHANNELS):
        layers.append(nn.Conv2d(channels_in, channels_out, 3, stride=2, padding=1))
        layers += [nn.GroupNorm(GROUPS, channels_out)] if grouped else []
        layers.append(nn.ReLU())
    side = config.image_size // 8
    if config.image_pool == SPATIAL_SOFTMAX:
        layers += [SpatialSoftmax(side), nn.Linear(2 * CHANNELS[-1], 256)]
    else:  # the pool layer sits at the same index either way, so the dense layer's key is the same
        layers += [nn.Flatten(), nn.Linear(CHANNELS[-1] * side * side, 256)]
    layers += [nn.LayerNorm(256)] if grouped else []
    return nn.Sequential(*layers, nn.ReLU())


class SpatialSoftmax(nn.Module):
    """(B, C, side, side) feature maps -> (B, 2C): each channel's expected (x, y) in [-1, 1] under a
    softmax over its cells, with a learnt temperature. The cells' coordinates are a buffer in the
    state_dict (constant, so any aggregation keeps them), which is how a checkpoint tells its size."""

    def __init__(self, side: int):
        super().__init__()
        ticks = torch.linspace(-1.0, 1.0, side)
        y, x = torch.meshgrid(ticks, ticks, indexing="ij")
        self.register_buffer("cells", torch.stack([x.flatten(), y.flatten()], dim=1))  # (side², 2)
        self.log_temperature = nn.Parameter(torch.zeros(()))

    def forward(self, maps: torch.Tensor) -> torch.Tensor:
        weights = torch.softmax(maps.flatten(2) / self.log_temperature.exp(), dim=2)  # (B, C, side²)
        return (weights @ self.cells).flatten(1)  # (B, C, 2) -> (B, 2C)


def dense_weight_key(image_norm: str) -> str:
    """The state_dict key of the image encoder's dense layer in the encoder with `image_norm` (either
    pool): where it sits tells a checkpoint's encoder; its shape, (256, 128 * (size/8)^2), the image
    size of a flattening one (a spatial softmax's size is in its cells, pool_cells_key)."""
    return _layer_key(PolicyConfig(image_size=8, image_norm=image_norm), nn.Linear, "weight")


def num_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


def weight_bytes(model: nn.Module) -> int:
    """What the model's state_dict takes on the wire: every array a Flower ArrayRecord of it carries."""
    return sum(t.numel() * t.element_size() for t in model.state_dict().values())


STATE_ENCODER_KEY = "state_encoder.0.weight"  # (256, state_dim): its shape tells a checkpoint's gripper_input


def pool_cells_key(image_norm: str) -> str:
    """The state_dict key of the spatial softmax's cell coordinates, (side², 2), in the encoder with
    `image_norm`: only a spatial-softmax policy has it, and its shape tells the image size."""
    return _layer_key(PolicyConfig(image_size=8, image_norm=image_norm, image_pool=SPATIAL_SOFTMAX),
                      SpatialSoftmax, "cells")


def _layer_key(config: PolicyConfig, kind: type, name: str) -> str:
    """The state_dict key of array `name` of the image encoder's first `kind` layer."""
    index = next(i for i, layer in enumerate(_image_encoder(config)) if isinstance(layer, kind))
    return f"image_encoder.{index}.{name}"


def make_policy(image_size: int = 128, image_norm: str = PAPER_IMAGE_NORM,
                gripper_input: str = PAPER_GRIPPER_INPUT, image_pool: str = PAPER_IMAGE_POOL,
                action_dim: int = 8, labels: str = "commanded", aux_objects: str = NO_OBJECTS,
                cameras: str = FRONT_VIEW) -> BCPolicy:
    """The policy at `image_size`, seeded so every process builds the same initial weights; its
    keyword arguments are PolicyConfig's fields (the aggregator's `model_args`)."""
    return policy_from(PolicyConfig(image_size=image_size, image_norm=image_norm, gripper_input=gripper_input,
                                    image_pool=image_pool, action_dim=action_dim, labels=labels,
                                    aux_objects=aux_objects, cameras=cameras))


def policy_from(config: PolicyConfig) -> BCPolicy:
    """The policy of `config`, seeded as make_policy's."""
    torch.manual_seed(0)
    return BCPolicy(config)
