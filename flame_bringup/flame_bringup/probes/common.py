"""What several probes share: the scoop grasp episode driver, image reliance, id ranges, the training
knobs' flags, the settings of the runs they probe and a finished run's test episodes."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from flame_learning.checkpoints import EVALUATION_FILE
from flame_learning.controller import PolicyController
from flame_learning.evaluation import VALIDATION_START, EvaluationConfig
from flame_learning.policy import SpatialSoftmax
from flame_learning.rollout import run_episode
from flame_server.run_records import RunIdentity
from flame_sim.envs import make_env, rollout_seed
from flame_sim.expert import WaypointExpert
from flame_sim.sim import FlameSim
from flame_sim.tasks import make_task

# The probed runs' local training (docs/results/beyond_paper/): augmentation and demonstrations per robot.
AUGMENT = "random_shift+colour_jitter"
DEMOS = 30
SCOOP = "scoop_with_spatula"
# The probed runs' validation environments, 400-404: the default preset's before it took the paper's protocol
# (ten), kept so the probes measure what those runs saw.
VALIDATION_ENVS = tuple(range(VALIDATION_START, VALIDATION_START + 5))
GRASP_COLUMNS = ("success", "steps", "first close", "attached at", "nearest to handle (cm)", "cube height (cm)")


def finished_run(run_dir: Path, probe: str) -> tuple[dict, EvaluationConfig]:
    """A finished run's evaluation.json and its evaluation protocol, or SystemExit naming what is missing."""
    path = run_dir / EVALUATION_FILE
    identity = RunIdentity.load(run_dir)
    if not path.is_file() or identity is None:
        raise SystemExit(f"flame probe {probe}: {path if identity else run_dir / RunIdentity.FILE} not found "
                         "(a finished run with an evaluation)")
    return json.loads(path.read_text()), EvaluationConfig.from_json(identity.config["evaluation"])


def successes_on_test(robot, controller, config: EvaluationConfig, episodes: int) -> int:
    """How many of a run's own test episodes (the first `episodes` of each test environment) `controller`
    succeeds in."""
    wins = 0
    for env_id in config.test_envs:
        seed = make_env(config.task, env_id, config.index_seed).seed
        for episode in range(episodes):
            wins += run_episode(robot, controller, env_id, rollout_seed(seed, episode, config.run_seed),
                                config.max_steps)[0]
    return wins


def id_range(text: str) -> list[int]:
    """"3" -> [3], "0-7" -> [0, ..., 7] (robots or environments); an argparse type."""
    first, _, last = text.partition("-")
    try:
        ids = list(range(int(first), int(last or first) + 1))
    except ValueError:
        ids = []
    if not ids:
        raise argparse.ArgumentTypeError(f"{text!r} is not an id or a rising range of ids such as 0-7")
    return ids


def in_turn(envs: int, count: int) -> list[tuple[int, int]]:
    """(scene k, environment i) pairs taking `count` scenes from `envs` environments in turn, so the first N
    of them are spread evenly for every N; each environment gives at most ceil(count / envs)."""
    each = -(-count // envs)  # ceiling
    return [(k, i) for k in range(each) for i in range(envs)][:count]


def range_label(ids: list[int]) -> str:
    """What `id_range` read: "3" or "0-7"."""
    return f"{ids[0]}-{ids[-1]}" if len(ids) > 1 else str(ids[0])


def table_row(*cells) -> str:
    return "| " + " | ".join(str(cell) for cell in cells) + " |"


def table_head(*columns: str) -> str:
    return table_row(*columns) + "\n|" + "---|" * len(columns)


def add_training_arguments(parser: argparse.ArgumentParser, learning_rate: float = 1e-3,
                           weight_decay: float = 1e-5, state_dropout: float = 0.0) -> None:
    """The local training's knobs a probe varies (the probed runs' values by default), and how many
    demonstrations of each robot it loads."""
    parser.add_argument("--learning-rate", type=float, default=learning_rate,
                        help="Adam learning rate (default %(default)g: the presets'; the paper's is 1e-4)")
    parser.add_argument("--weight-decay", type=float, default=weight_decay,
                        help="Adam weight decay (default %(default)g)")
    parser.add_argument("--state-dropout", type=float, default=state_dropout,
                        help="the fraction of training frames whose state is blanked (default %(default)g)")
    parser.add_argument("--demos", type=int, default=DEMOS,
                        help="demonstrations of each robot, split into training and held out (default %(default)s)")


def reliance(model, images: torch.Tensor, states: torch.Tensor) -> tuple[float, float, float | None]:
    """The mean change of the actions when each frame's image is swapped for another frame's (the state
    kept), when its state is swapped (the image kept), and for a spatial-softmax encoder the front camera's
    keypoints' spread over the frames (std of each expected image coordinate, mean over them; None otherwise)."""
    swap = torch.randperm(len(images), generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        actions = model(images, states)
        by_image = (actions - model(images[swap], states)).abs().mean().item()
        by_state = (actions - model(images, states[swap])).abs().mean().item()
        pool = next((i for i, layer in enumerate(model.image_encoder) if isinstance(layer, SpatialSoftmax)), None)
        front = images[:, :3]  # the front view's channels: image_encoder's input (a wrist view has its own)
        spread = None if pool is None else model.image_encoder[:pool + 1](front).std(0).mean().item()
    return by_image, by_state, spread


def reliance_cells(model, images: torch.Tensor, states: torch.Tensor) -> tuple[str, str, str]:
    """`reliance` as a table shows it."""
    by_image, by_state, spread = reliance(model, images, states)
    return f"{by_image:.4f}", f"{by_state:.4f}", "—" if spread is None else f"{spread:.1e}"


def grasp_episode(env_id: int, episode: int, controller: PolicyController | None) -> tuple:
    """An evaluation episode of scoop_with_spatula's environment, driven by the policy's controller or,
    with None, by the expert that recorded the demonstrations: GRASP_COLUMNS' values."""
    spec = make_env(SCOOP, env_id)
    sim = FlameSim(make_task(SCOOP), spec.factors)
    sim.reset(rollout_seed(spec.seed, episode))
    if controller is not None:
        controller.reset()
        act = lambda: controller.act(sim.render(), sim.arm_positions())  # noqa: E731
    else:
        expert = WaypointExpert(sim, sim.task.expert_waypoints(sim))
        act = lambda: (None, None) if expert.finished else expert.act()  # noqa: E731
    try:
        return _watch_the_grasp(sim, act)
    finally:
        sim.close()


def _watch_the_grasp(sim: FlameSim, act) -> tuple:
    """Steps the episode to its end: the step the gripper is first commanded closed, the step the
    spatula got attached (both fingers on it while closed), how close the hand's centre came to the
    handle and how high the cube went."""
    handle, attachment = sim.model.geom("handle").id, sim.model.equality("attach_spatula").id
    first_close, attached, nearest, cube_top = None, None, np.inf, 0.0
    while not sim.done:
        velocity, gripper = act()
        if velocity is None:
            break
        sim.step(velocity, gripper)
        if gripper < 0.5 and first_close is None:
            first_close = sim.steps
        if attached is None and sim.data.eq_active[attachment]:
            attached = sim.steps
        nearest = min(nearest, float(np.linalg.norm(sim.tcp_pose()[0] - sim.data.geom_xpos[handle])))
        cube_top = max(cube_top, float(sim.body_pos("cube")[2]))
    return sim.success(), sim.steps, first_close, attached, round(100 * nearest, 1), round(100 * cube_top, 1)
