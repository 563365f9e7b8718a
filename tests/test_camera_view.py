"""What the front camera shows: the frustum test agrees with MuJoCo's own rendering, and
`./flame views` reports it per task and split."""

from __future__ import annotations

import subprocess

import mujoco
import numpy as np
import pytest

from flame_sim.camera_view import CAMERA, fraction_in_view, view_coverage
from flame_sim.factors import NEUTRAL
from flame_sim.sim import FlameSim
from flame_sim.tasks import make_task

IMAGE = 64


@pytest.fixture(scope="module")
def sim():
    s = FlameSim(make_task("slide_block_to_target"), NEUTRAL, image_size=IMAGE)
    s.reset(0)
    yield s
    s.close()


def _place_block(sim, u: float, v: float, depth: float) -> None:
    """The block's centre where the camera sees image coordinates (u, v) in [-1, 1], at `depth` metres."""
    cam = sim.model.camera(CAMERA).id
    tan = np.tan(np.radians(sim.model.cam_fovy[cam]) / 2)
    in_camera = np.array([u * tan * depth, v * tan * depth, -depth])
    world = sim.data.cam_xpos[cam] + sim.data.cam_xmat[cam].reshape(3, 3) @ in_camera
    sim.set_free_pose("block_joint", world, 0.0)
    mujoco.mj_forward(sim.model, sim.data)


def _block_pixels(sim) -> np.ndarray:
    renderer = mujoco.Renderer(sim.model, IMAGE, IMAGE)
    try:
        renderer.enable_segmentation_rendering()
        renderer.update_scene(sim.data, CAMERA)
        segmentation = renderer.render()
    finally:
        renderer.close()
    block = sim.model.geom("block").id
    return (segmentation[..., 0] == block) & (segmentation[..., 1] == mujoco.mjtObj.mjOBJ_GEOM)


def test_a_block_in_the_middle_of_the_frame_is_wholly_in_view(sim):
    _place_block(sim, 0.0, 0.0, depth=1.0)
    pixels = _block_pixels(sim)
    assert fraction_in_view(sim, "block") == 1.0
    assert pixels.any() and not (pixels[0].any() or pixels[-1].any() or pixels[:, 0].any() or pixels[:, -1].any())


@pytest.mark.parametrize("u, v, edge", [(1.0, 0.0, "right"), (-1.0, 0.0, "left"), (0.0, 1.0, "top"),
                                        (0.0, -1.0, "bottom")])
def test_a_block_on_the_frames_edge_is_half_in_view_where_the_image_cuts_it(sim, u, v, edge):
    _place_block(sim, u, v, depth=1.0)
    pixels = _block_pixels(sim)
    border = {"right": pixels[:, -1], "left": pixels[:, 0], "top": pixels[0], "bottom": pixels[-1]}[edge]
    assert 0.3 < fraction_in_view(sim, "block") < 0.7
    assert border.any(), f"the rendered block does not touch the image's {edge} edge"


def test_a_block_behind_the_camera_or_beside_the_frame_is_out_of_view(sim):
    _place_block(sim, 0.0, 0.0, depth=-1.0)
    assert fraction_in_view(sim, "block") == 0.0
    _place_block(sim, 1.5, 0.0, depth=1.0)
    assert fraction_in_view(sim, "block") == 0.0 and not _block_pixels(sim).any()


def test_view_coverage_measures_every_named_geom_of_each_episode():
    views = view_coverage("close_box", [0, 410], episodes=2)
    assert [(v.env_id, v.split) for v in views] == [(0, "train"), (0, "train"), (410, "test"), (410, "test")]
    assert all(set(v.fractions) == {"lid", "lid_handle"} for v in views)
    assert len({v.seed for v in views}) == 4
    with pytest.raises(ValueError, match="episodes must be at least 1"):
        view_coverage("close_box", [0], episodes=0)


@pytest.mark.slow
def test_views_command_prints_the_table():
    done = subprocess.run(["./flame", "views", "--tasks", "close_box", "--envs", "0", "410", "--episodes", "1"],
                          capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert "| close_box | train | 1 | 100% | 0% | lid 100%, lid_handle 100% |" in done.stdout
    assert "| close_box | test | 1 |" in done.stdout
    bad = subprocess.run(["./flame", "views", "--tasks", "stack_cups", "--envs", "0"], capture_output=True, text=True)
    assert bad.returncode != 0 and "unknown task 'stack_cups'" in bad.stderr


@pytest.mark.parametrize("task", ["slide_block_to_target", "close_box", "insert_onto_square_peg",
                                  "scoop_with_spatula"])
def test_every_tasks_objects_begin_their_episodes_in_the_frame(task):
    views = view_coverage(task, [0, 1, 2, 400, 410, 411], episodes=2)
    partly = [(v.env_id, v.seed, {g: round(f, 2) for g, f in v.fractions.items()}) for v in views if not v.all_fully]
    assert len(partly) <= 1, (f"{task}: episodes beginning with an object partly "
                              f"out of the front camera's frame: {partly}")
