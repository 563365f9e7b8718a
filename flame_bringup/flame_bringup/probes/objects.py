"""Does the policy's image encoder find the task's key objects relative to the gripper in environments it never
saw, and from how many labelled scenes? The object head's probe (flame_learning.objects; issue: beyond the paper).

Labelled scenes are rendered as a robot renders them for its object head (`objects.render_scenes`: a fresh
placement, the arm in a pose of the training environments' demonstrations — those with bags lend theirs to those
without — the front camera, and with `--cameras front_wrist` the wrist one beside it); a label is each
key object's offset from the gripper. A policy with an object head (the architecture of `--image-size` and
`--image-norm`/`--image-pool`, freshly initialised) learns the offsets from N scenes spread evenly over the
training environments, for each N asked, with the probe's augmentation; its error is measured in 3-D, in cm,
on scenes of unseen environments (default the 10 validation environments: looks, lights and camera pose no
training scene shows), median and 90th percentile per object. Each `--runs` folder adds a row for its trained
policy's own head (a run with `--aux-objects tcp_offset`), measured on the same scenes without any fitting.
Writes objects_<task>[_<tag>].md (the table) and .png (error against scenes) into --out.

    ./flame probe objects [--task T] [--bags bags] [--train-envs 0-7] [--test-envs 400-409]
        [--scenes 240 2000 8000] [--test-scenes 20] [--epochs 30] [--image-size 64] [--cameras front_wrist]
        [--runs RUN_DIR …]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import matplotlib
import numpy as np
import torch
from torch import nn

from flame_learning import bags
from flame_learning.augmentation import augment
from flame_learning.checkpoints import load_policy
from flame_learning.dataset import load_episodes
from flame_learning.normalization import pixels
from flame_learning.objects import OBJECT_SCALE, OBJECTS_PER_TASK, ObjectSamples, render_scenes
from flame_learning.policy import (
    CAMERA_VIEWS,
    FRONT_VIEW,
    HAND_OFFSET,
    IMAGE_NORMS,
    IMAGE_POOLS,
    LABEL_AXES,
    NO_OBJECTS,
    TCP_OFFSET,
    BCPolicy,
    PolicyConfig,
)
from flame_sim.envs import make_env
from flame_sim.tasks import TASKS

from .common import AUGMENT, SCOOP, id_range, in_turn, range_label, table_head, table_row
from .localisation import key_object_names

matplotlib.use("Agg")  # files only, no display
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.ticker import NullFormatter  # noqa: E402

BATCH = 32
TEST_SEED = 1_000_003  # which pose goes with which test scene: apart from every training environment's


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--task", choices=sorted(TASKS), default=SCOOP, help="default %(default)s")
    parser.add_argument("--bags", type=Path, default=Path("bags"),
                        help="demonstration bags of the training environments, for the arm's poses (default bags)")
    parser.add_argument("--train-envs", type=id_range, default=list(range(8)),
                        help="training environments, e.g. 0-7 (default 0-7: the default preset's robots)")
    parser.add_argument("--test-envs", type=id_range, default=list(range(400, 410)),
                        help="unseen environments of the held-out scenes (default 400-409, the validation ones)")
    parser.add_argument("--scenes", type=int, nargs="+", default=[240, 2000, 8000], dest="scene_counts",
                        help="training scenes, one head fitted for each count (default %(default)s)")
    parser.add_argument("--test-scenes", type=int, default=20, help="scenes per test environment (default 20)")
    parser.add_argument("--epochs", type=int, default=30,
                        help="updates per training scene, in epochs' worth (default %(default)s)")
    parser.add_argument("--image-size", type=int, default=64, help="the encoder's image size (default 64)")
    parser.add_argument("--image-norm", choices=IMAGE_NORMS, default="none")
    parser.add_argument("--image-pool", choices=IMAGE_POOLS, default="flatten")
    parser.add_argument("--aux-objects", choices=(TCP_OFFSET, HAND_OFFSET), default=TCP_OFFSET,
                        help="the head's labels: offsets in world axes (tcp_offset) or the gripper's (hand_offset); "
                             "the errors in cm are the same distance either way (default %(default)s)")
    parser.add_argument("--cameras", choices=tuple(CAMERA_VIEWS), default=FRONT_VIEW,
                        help="the views the encoder sees: front (the paper's) or front_wrist (default %(default)s)")
    parser.add_argument("--runs", type=Path, nargs="*", default=[],
                        help="run folders whose last round's policy has an object head: rows for their heads")
    parser.add_argument("--out", type=Path, default=Path("docs/results/beyond_paper/objects"))
    parser.add_argument("--tag", default="", help="added to the output files' names: objects_<task>_<tag>.md")


def training_poses(root: Path, task: str, envs: list[int]) -> dict[int, np.ndarray]:
    """(M, 8) arm poses of each training environment's demonstrations (every frame); an environment without
    bags takes those of the ones with them (a pose is the task's, whatever the looks)."""
    found = {env: np.concatenate([e.poses() for e in load_episodes(bags.env_dir(root, task, env))])
             for env in envs if bags.list_bags(bags.env_dir(root, task, env)).complete}
    if not found:
        raise SystemExit(f"flame probe objects: no demonstration bags of {task} envs {range_label(envs)} under "
                         f"{root}; the arm's poses come from them (./flame demo records them)")
    pooled = np.concatenate(list(found.values()))
    return {env: found.get(env, pooled) for env in envs}


def training_scenes(args, poses: dict[int, np.ndarray], count: int, config: PolicyConfig) -> ObjectSamples:
    """`count` scenes spread evenly over the training environments, in turn (the first N of them are spread
    evenly for every N)."""
    envs = args.train_envs
    order = in_turn(len(envs), count)
    each = max(k for k, _ in order) + 1
    per_env = [ObjectSamples.of(render_scenes(make_env(args.task, env), each, poses[env], seed=env,
                                              cameras=config.views, axes=LABEL_AXES[config.aux_objects]),
                                config.image_size) for env in envs]
    return ObjectSamples(torch.stack([per_env[i].images[k] for k, i in order]),
                         torch.stack([per_env[i].offsets[k] for k, i in order]))


def held_out_scenes(args, poses: np.ndarray, config: PolicyConfig) -> ObjectSamples:
    rendered = [ObjectSamples.of(render_scenes(make_env(args.task, env), args.test_scenes, poses,
                                               seed=TEST_SEED + env, cameras=config.views,
                                               axes=LABEL_AXES[config.aux_objects]), config.image_size)
                for env in args.test_envs]
    return ObjectSamples(torch.cat([r.images for r in rendered]), torch.cat([r.offsets for r in rendered]))


def fit(config: PolicyConfig, scenes: ObjectSamples, epochs: int, seed: int) -> BCPolicy:
    """A fresh policy's image encoder(s) and object head fitted to the scenes alone."""
    torch.manual_seed(seed)
    model = BCPolicy(config)
    optimiser = torch.optim.AdamW(model.perception_parameters(), lr=1e-3, weight_decay=1e-5)
    generator = torch.Generator().manual_seed(seed)
    model.train()
    for _ in range(max(1, epochs * len(scenes) // BATCH)):  # as many updates per scene for every N
        batch = torch.randint(len(scenes), (min(BATCH, len(scenes)),), generator=generator)
        shown = augment(pixels(scenes.images[batch]), AUGMENT, generator)
        loss = nn.functional.mse_loss(model.locate(model.encode(shown)), scenes.offsets[batch])
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
    return model.eval()


def errors_cm(predicted: torch.Tensor, scenes: ObjectSamples) -> np.ndarray:
    """(N, objects): each object's 3-D distance from where it is, in cm."""
    miss = (predicted - scenes.offsets).reshape(len(scenes), OBJECTS_PER_TASK, 3).norm(dim=2)
    return 100 * OBJECT_SCALE * miss.numpy()


@torch.no_grad()
def head_errors_cm(model: BCPolicy, scenes: ObjectSamples) -> np.ndarray:
    model.eval()
    predicted = torch.cat([model.locate(model.encode(pixels(scenes.images[i:i + 256])))
                           for i in range(0, len(scenes), 256)])
    return errors_cm(predicted, scenes)


def statistics_cells(miss: np.ndarray) -> list[str]:
    return [f"{statistic(miss[:, k]):.1f}" for k in range(miss.shape[1])
            for statistic in (np.median, lambda e: np.percentile(e, 90))]


def last_policy(run_dir: Path, config: PolicyConfig) -> tuple[str, BCPolicy]:
    rounds = sorted(run_dir.glob("round_[0-9][0-9][0-9].pt"))
    if not rounds:
        raise SystemExit(f"flame probe objects: {run_dir} holds no round_NNN.pt")
    model = load_policy(rounds[-1], config.image_size)
    if model.config.aux_objects == NO_OBJECTS:
        raise SystemExit(f"flame probe objects: {rounds[-1]} is a policy without an object head "
                         f"(run it with --aux-objects {config.aux_objects} --aux-scenes N)")
    if model.config.aux_objects != config.aux_objects:
        raise SystemExit(f"flame probe objects: {rounds[-1]}'s object head is {model.config.aux_objects}, the "
                         f"probe's {config.aux_objects} (give the probe --aux-objects {model.config.aux_objects})")
    if model.config.cameras != config.cameras:
        raise SystemExit(f"flame probe objects: {rounds[-1]} is a policy of the camera(s) {model.config.cameras}, "
                         f"the probe's are {config.cameras} (--cameras)")
    return f"{run_dir.name} ({rounds[-1].stem}, federated)", model


def plot(path: Path, task: str, names: list[str], fitted: list[tuple[int, np.ndarray]], guess: np.ndarray,
         runs: list[tuple[str, np.ndarray]], setting: str) -> None:
    figure, axes = plt.subplots(1, len(names), figsize=(5.5 * len(names), 4.2), sharey=True)
    counts = [count for count, _ in fitted]
    for k, (ax, name) in enumerate(zip(axes, names)):
        medians = [np.median(miss[:, k]) for _, miss in fitted]
        p90 = [np.percentile(miss[:, k], 90) for _, miss in fitted]
        ax.plot(counts, medians, "o-", label="fitted to N scenes: median")
        ax.fill_between(counts, medians, p90, alpha=0.2, label="… up to the 90th percentile")
        ax.axhline(np.median(guess[:, k]), color="grey", linestyle=":", label="the mean offset, no image: median")
        for i, (label, miss) in enumerate(runs):
            ax.axhline(np.median(miss[:, k]), color=f"C{i + 2}", linestyle="--", linewidth=1, label=f"{label}: median")
        ax.set_xscale("log")
        ax.set_xticks(counts, [str(c) for c in counts])
        ax.xaxis.set_minor_formatter(NullFormatter())
        ax.set_xlabel("training scenes")
        ax.set_title(f"{task}: {name}, offset from the gripper", fontsize=10)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("3-D error on unseen environments (cm)")
    axes[-1].legend(fontsize=7, loc="upper right")
    figure.suptitle(setting, fontsize=9)
    figure.tight_layout()
    figure.savefig(path, dpi=120)
    plt.close(figure)


def run(args: argparse.Namespace) -> int:
    config = PolicyConfig(image_size=args.image_size, image_norm=args.image_norm, image_pool=args.image_pool,
                          aux_objects=args.aux_objects, cameras=args.cameras)
    started = time.monotonic()
    trained_runs = [last_policy(run_dir, config) for run_dir in args.runs]  # refused before rendering
    poses = training_poses(args.bags, args.task, args.train_envs)
    train = training_scenes(args, poses, max(args.scene_counts), config)
    test = held_out_scenes(args, np.concatenate(list(poses.values())), config)
    setting = (f"{args.task}: fitted on envs {range_label(args.train_envs)}, measured on {len(test)} scenes of unseen "
               f"envs {range_label(args.test_envs)}, {config.image_size} px, camera(s) {' + '.join(config.views)}, "
               f"labels in {LABEL_AXES[config.aux_objects]} axes, "
               f"{args.epochs} epochs' worth of updates")
    print(f"{setting}: rendered {len(train)} + {len(test)} scenes in {time.monotonic() - started:.0f} s", flush=True)
    names = key_object_names(args.task)
    lines = [setting, "", table_head("scenes fitted", *(f"{n}: {s} (cm)" for n in names
                                                         for s in ("median", "90th percentile")))]
    print("\n" + lines[-1], flush=True)

    def row(label, miss):
        lines.append(table_row(label, *statistics_cells(miss)))
        print(lines[-1], flush=True)

    guess = errors_cm(train.offsets.mean(0).expand(len(test), -1), test)
    row("0 (the mean offset, no image)", guess)
    fitted = []
    for count in sorted(args.scene_counts):
        fitted.append((count, head_errors_cm(fit(config, ObjectSamples(train.images[:count], train.offsets[:count]),
                                                 args.epochs, seed=count), test)))
        row(count, fitted[-1][1])
    runs = []
    for label, model in trained_runs:
        runs.append((label, head_errors_cm(model, test)))
        row(label, runs[-1][1])
    args.out.mkdir(parents=True, exist_ok=True)
    stem = args.out / "_".join(filter(None, ["objects", args.task, args.tag]))
    Path(f"{stem}.md").write_text("\n".join(lines) + f"\n\n({time.monotonic() - started:.0f} s)\n")
    plot(Path(f"{stem}.png"), args.task, names, fitted, guess, runs, setting)
    print(f"\nwrote {stem}.md and .png ({time.monotonic() - started:.0f} s)")
    return 0
