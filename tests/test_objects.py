"""Object labels for perception training (flame_learning.objects), checked against the real sim and its
renderer: each label is the offset of the object the task names, the object is where the label says in the
front camera's image, and scenes rendered for training are deterministic and show the arm where it is posed."""

import math

import mujoco
import numpy as np
import pytest

from flame_learning.objects import OBJECT_DIM, OBJECT_SCALE, object_offsets, render_scenes
from flame_sim.envs import make_env
from flame_sim.sim import CommandError, FlameSim
from flame_sim.tasks import TASKS, make_task

SIZE = 128
# What each key object is in the model, said independently of the tasks' code: ("body" | "geom", name).
MODEL_OBJECTS = {
    "slide_block_to_target": {"block": ("body", "block"), "target": ("geom", "target")},
    "close_box": {"lid": ("geom", "lid"), "box": ("geom", "box_bottom")},
    "insert_onto_square_peg": {"ring": ("body", "ring"), "target peg": ("geom", "peg_{target}")},
    "scoop_with_spatula": {"handle": ("geom", "handle"), "blade": ("geom", "blade")},
}
RED = (1.0, 0.0, 0.0)


def geoms_of(sim: FlameSim, kind: str, name: str) -> set[int]:
    name = name.format(target=getattr(sim.task, "target_peg", ""))
    if kind == "geom":
        return {sim.model.geom(name).id}
    body = sim.model.body(name).id
    return {g for g in range(sim.model.ngeom) if sim.model.geom_bodyid[g] == body}


def pixel_of(sim: FlameSim, point: np.ndarray) -> tuple[int, int]:
    """Where a world point falls in the front camera's SIZE-pixel image (row, column)."""
    camera = sim.data.cam("front")
    local = camera.xmat.reshape(3, 3).T @ (point - camera.xpos)  # x right, y up, looking along -z
    assert local[2] < 0, "the point is behind the camera"
    focal = SIZE / 2 / math.tan(math.radians(sim.model.cam("front").fovy[0]) / 2)
    return round(SIZE / 2 - focal * local[1] / -local[2]), round(SIZE / 2 + focal * local[0] / -local[2])


@pytest.mark.parametrize("task", list(TASKS))
def test_each_label_is_the_named_objects_offset_from_the_gripper_and_lies_on_it_in_the_image(task):
    spec = make_env(task, 3)
    sim = FlameSim(make_task(task), spec.factors, image_size=SIZE)
    segmenter = mujoco.Renderer(sim.model, SIZE, SIZE)
    segmenter.enable_segmentation_rendering()
    try:
        for seed in range(4):
            sim.reset(seed)
            offsets = object_offsets(sim)
            assert offsets.shape == (OBJECT_DIM,) and offsets.dtype == np.float32
            objects = sim.task.key_objects(sim)
            assert list(objects) == list(MODEL_OBJECTS[task])
            tcp = sim.data.site("panda_tcp").xpos
            segmenter.update_scene(sim.data, "front")
            segments = segmenter.render()
            for i, (name, (kind, model_name)) in enumerate(MODEL_OBJECTS[task].items()):
                geoms = geoms_of(sim, kind, model_name)
                centre = (sim.data.xpos[sim.model.body(model_name).id] if kind == "body"
                          else sim.data.geom_xpos[next(iter(geoms))])
                np.testing.assert_allclose(offsets[3 * i:3 * i + 3], (centre - tcp) / OBJECT_SCALE, atol=1e-6)
                row, column = pixel_of(sim, objects[name])
                window = segments[max(row - 3, 0):row + 4, max(column - 3, 0):column + 4]
                seen = {int(g) for g, kind_id in window.reshape(-1, 2) if kind_id == mujoco.mjtObj.mjOBJ_GEOM}
                assert seen & geoms, f"{task} seed {seed}: no pixel of the {name} where its label puts it"
            if task == "insert_onto_square_peg":  # RLBench's variation 0: the target peg is the red one
                target = sim.model.geom(f"peg_{sim.task.target_peg}")
                assert tuple(np.round(target.rgba[:3], 3)) == RED
    finally:
        segmenter.close()
        sim.close()


def test_posing_the_arm_moves_the_gripper_and_every_offset_with_it_and_nothing_else():
    spec = make_env("close_box", 0)
    sim = FlameSim(make_task("close_box"), spec.factors, image_size=SIZE)
    try:
        sim.reset_scene(7)
        mujoco.mj_forward(sim.model, sim.data)  # the settled scene's kinematics, as posing the arm computes them
        before, objects_before = object_offsets(sim), sim.task.key_objects(sim)
        tcp_before = sim.data.site("panda_tcp").xpos.copy()
        pose = sim.arm_positions() + np.array([0.3, 0.2, -0.1, -0.3, 0.1, 0.2, 0.0])
        sim.pose_arm(pose, 0.0)
        np.testing.assert_allclose(sim.arm_positions(), pose)
        moved = sim.data.site("panda_tcp").xpos - tcp_before
        assert np.linalg.norm(moved) > 0.05
        for name, position in sim.task.key_objects(sim).items():
            np.testing.assert_allclose(position, objects_before[name])  # no physics ran: the objects stayed
        np.testing.assert_allclose(object_offsets(sim), before - np.tile(moved, 2) / OBJECT_SCALE, atol=1e-6)
        with pytest.raises(CommandError, match="7 finite joint angles"):
            sim.pose_arm([0.0] * 6, 1.0)
    finally:
        sim.close()


def test_hand_axis_labels_are_the_same_offsets_turned_into_the_grippers_frame():
    spec = make_env("insert_onto_square_peg", 2)
    sim = FlameSim(make_task("insert_onto_square_peg"), spec.factors, image_size=SIZE)
    try:
        sim.reset_scene(3)
        sim.pose_arm(sim.arm_positions() + np.array([0.4, 0.1, 0.0, -0.2, 0.6, 0.3, 0.9]), 1.0)
        world, hand = object_offsets(sim, "world"), object_offsets(sim, "hand")
        _tcp, rotation = sim.tcp_pose()
        for i in range(0, OBJECT_DIM, 3):
            np.testing.assert_allclose(rotation @ hand[i:i + 3], world[i:i + 3], atol=1e-5)  # the same vector
        assert np.abs(hand - world).max() > 0.1  # in other axes: the hand is turned
        # The hand's own frame moves with the hand: turning the last joint turns the labels, not their lengths.
        sim.pose_arm(sim.arm_positions() + np.array([0, 0, 0, 0, 0, 0, 0.5]), 1.0)
        turned = object_offsets(sim, "hand")
        np.testing.assert_allclose(np.linalg.norm(turned.reshape(2, 3), axis=1),
                                   np.linalg.norm(hand.reshape(2, 3), axis=1), rtol=0.05)
        assert np.abs(turned - hand).max() > 0.05
        with pytest.raises(ValueError, match="axes must be 'world' or 'hand'"):
            object_offsets(sim, "camera")
    finally:
        sim.close()


def test_rendered_scenes_are_deterministic_labelled_and_new_placements():
    spec = make_env("slide_block_to_target", 5)
    home = FlameSim(make_task(spec.task), spec.factors, image_size=SIZE)
    home.reset_scene(0)
    poses = np.array([[*home.arm_positions(), 1.0], [*(home.arm_positions() + 0.25), 0.0]])
    home.close()
    first = render_scenes(spec, 6, poses, seed=1)
    again = render_scenes(spec, 6, poses, seed=1)
    np.testing.assert_array_equal(first.images, again.images)
    np.testing.assert_array_equal(first.offsets, again.offsets)
    assert first.images.shape == (6, SIZE, SIZE, 3) and first.offsets.shape == (6, OBJECT_DIM)
    assert len({o.tobytes() for o in first.offsets}) == 6, "every scene places its objects anew"
    assert len({i.tobytes() for i in first.images}) == 6
    with pytest.raises(ValueError, match="between 1 and"):
        render_scenes(spec, 0, poses)
    with pytest.raises(ValueError, match=r"\(M, 8\)"):
        render_scenes(spec, 2, poses[:, :7])
