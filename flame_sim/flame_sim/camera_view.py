"""What the front camera shows of a task's objects at the start of its episodes.

A policy that learns from the front camera cannot act on what is out of its frame. This measures,
for each geom a task names in `Task.in_view`, the fraction of its volume inside the camera's view
frustum (points on a grid through the geom's bounding box, projected with the camera's field of
view). Occlusion, by the arm or other objects, is not counted: a fraction below 1 is out of the
frame, whatever stands in front of it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .envs import FLAME_ENVS_PER_TASK, demo_seed, make_env, rollout_seed, split_of
from .sim import FlameSim
from .tasks import make_task

CAMERA = "front"
GRID = 6  # points per axis through a geom's bounding box
FULLY = 0.999  # a fraction at least this is "fully in view" (float noise at the frame's edge)


def fraction_in_view(sim: FlameSim, geom: str, camera: str = CAMERA, grid: int = GRID) -> float:
    """The fraction of `geom`'s bounding box (grid³ points through it) inside `camera`'s frame."""
    model, data = sim.model, sim.data
    g = model.geom(geom).id
    centre, half = model.geom_aabb[g, :3], model.geom_aabb[g, 3:]
    axes = np.linspace(-1.0, 1.0, grid)
    local = np.stack(np.meshgrid(axes, axes, axes, indexing="ij"), axis=-1).reshape(-1, 3) * half + centre
    points = data.geom_xpos[g] + local @ data.geom_xmat[g].reshape(3, 3).T
    cam = model.camera(camera).id
    in_camera = (points - data.cam_xpos[cam]) @ data.cam_xmat[cam].reshape(3, 3)  # x right, y up, looking along -z
    depth = -in_camera[:, 2]
    focal = 1.0 / np.tan(np.radians(model.cam_fovy[cam]) / 2.0)
    with np.errstate(divide="ignore", invalid="ignore"):  # square images: the same field of view across
        u = focal * in_camera[:, 0] / depth
        v = focal * in_camera[:, 1] / depth
    inside = (depth > 0) & (np.abs(u) <= 1.0) & (np.abs(v) <= 1.0)
    return float(inside.mean())


@dataclass(frozen=True)
class EpisodeView:
    """How much of each of a task's `in_view` geoms the front camera showed as one episode began."""

    task: str
    env_id: int
    split: str
    seed: int
    fractions: dict[str, float]

    def fully(self, geom: str) -> bool:
        return self.fractions[geom] >= FULLY

    @property
    def all_fully(self) -> bool:
        return all(self.fully(geom) for geom in self.fractions)

    @property
    def any_out(self) -> bool:
        return any(f <= 0.0 for f in self.fractions.values())


def view_coverage(task: str, env_ids: list[int], episodes: int, index_seed: int = 0) -> list[EpisodeView]:
    """The task's `in_view` geoms at the start of `episodes` episodes per environment: the
    demonstrations' scenes for training environments, the rollouts' for validation and test ones."""
    task_obj = make_task(task)
    if not task_obj.in_view:
        raise ValueError(f"task {task} names no geoms in Task.in_view")
    if episodes < 1:
        raise ValueError(f"episodes must be at least 1, got {episodes}")
    views = []
    for env_id in env_ids:
        spec = make_env(task, env_id, index_seed)
        split = split_of(env_id, FLAME_ENVS_PER_TASK)
        seed_of = demo_seed if split == "train" else rollout_seed
        sim = FlameSim(task_obj, spec.factors, image_size=16)  # reset renders a frame; its size does not matter
        try:
            for episode in range(episodes):
                seed = seed_of(spec.seed, episode)
                sim.reset(seed)
                views.append(EpisodeView(task, env_id, split, seed,
                                         {geom: fraction_in_view(sim, geom) for geom in task_obj.in_view}))
        finally:
            sim.close()
    return views


def coverage_table(views: list[EpisodeView]) -> str:
    """Markdown, a row per task and split: the share of episodes that begin with every named geom
    fully in view, with one wholly out of view, and each geom's share fully in view."""
    lines = ["| task | split | episodes | all fully in view | one wholly out | fully in view, by geom |",
             "|---|---|---|---|---|---|"]
    groups: dict[tuple[str, str], list[EpisodeView]] = {}
    for view in views:
        groups.setdefault((view.task, view.split), []).append(view)
    for (task, split), group in groups.items():
        share = lambda hits: f"{np.mean(hits):.0%}"  # noqa: E731
        by_geom = ", ".join(f"{geom} {share([v.fully(geom) for v in group])}" for geom in group[0].fractions)
        lines.append(f"| {task} | {split} | {len(group)} | {share([v.all_fully for v in group])} | "
                     f"{share([v.any_out for v in group])} | {by_geom} |")
    return "\n".join(lines)
