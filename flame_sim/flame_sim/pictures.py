"""Pictures of the benchmark: a grid of first frames (tasks x environments, like FLAME's
Fig. 2) and an expert episode as an animated GIF."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

from flame_transport.panda_spec import CONTROL_DT

from .envs import make_env
from .expert import WaypointExpert
from .sim import FlameSim
from .tasks import make_task

LABEL_HEIGHT = 14


def _labelled(frame: np.ndarray, text: str) -> Image.Image:
    image = Image.new("RGB", (frame.shape[1], frame.shape[0] + LABEL_HEIGHT), "white")
    image.paste(Image.fromarray(frame), (0, LABEL_HEIGHT))
    ImageDraw.Draw(image).text((2, 1), text, fill="black")
    return image


def render_grid(tasks: list[str], env_ids: list[int], out: Path, image_size: int = 128, seed: int = 0) -> Path:
    tiles = []
    for task in tasks:
        row = []
        for env_id in env_ids:
            env = make_env(task, env_id)
            sim = FlameSim(make_task(task), env.factors, image_size=image_size)
            row.append(_labelled(sim.reset(seed).image, f"{task[:18]} env {env_id}"))
            sim.close()
        tiles.append(row)
    w, h = tiles[0][0].size
    grid = Image.new("RGB", (w * len(env_ids), h * len(tasks)), "white")
    for r, row in enumerate(tiles):
        for c, tile in enumerate(row):
            grid.paste(tile, (c * w, r * h))
    out.parent.mkdir(parents=True, exist_ok=True)
    grid.save(out)
    return out


def render_episode(task: str, env_id: int, seed: int, out: Path, image_size: int = 256,
                   every: int = 2) -> tuple[Path, bool]:
    env = make_env(task, env_id)
    sim = FlameSim(make_task(task), env.factors, image_size=image_size)
    frames = [Image.fromarray(sim.reset(seed).image)]
    expert = WaypointExpert(sim, sim.task.expert_waypoints(sim))
    while not sim.done and not expert.finished:
        sim.step(*expert.act())
        if sim.steps % every == 0:
            frames.append(Image.fromarray(sim.render()))
    success = sim.success()
    sim.close()
    return save_gif(frames, out, every), success


def save_gif(frames: list, out: Path, every: int = 1) -> Path:
    """An animated GIF at the control rate (one frame kept out of `every` steps), holding the last frame."""
    frames = [f if isinstance(f, Image.Image) else Image.fromarray(f) for f in frames]
    frames += [frames[-1]] * 10
    out.parent.mkdir(parents=True, exist_ok=True)
    frames[0].save(out, save_all=True, append_images=frames[1:], duration=int(1000 * CONTROL_DT * every), loop=0)
    return out
