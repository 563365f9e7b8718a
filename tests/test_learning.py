"""Local behaviour cloning in the ClientApp, and central evaluation (offline and online)."""

import itertools
import re

import numpy as np
import pytest
import torch
from flwr.app import ArrayRecord, ConfigRecord, Context, Message, RecordDict
from flwr.app.message_type import MessageType

from flame_bringup.processes import resolve_executable, ros_params
from flame_client.apps.bc import app as bc_app
from flame_learning import bags
from flame_learning.augmentation import augment, colour_jitter, random_shift
from flame_learning.checkpoints import load_policy
from flame_learning.controller import PolicyController
from flame_learning.dataset import load_client_data, load_episodes, samples_from
from flame_learning.evaluation import CentralEvaluator, EvaluationConfig, EvaluationReport, SplitResult, best_round
from flame_learning.policy import (
    FRONT_AND_WRIST,
    FRONT_VIEW,
    GRIPPER_INPUTS,
    IMAGE_NORMS,
    IMAGE_POOLS,
    SpatialSoftmax,
    make_policy,
)
from flame_learning.rollout import SimRobot, run_episode
from flame_learning.training import TrainConfig, action_rmse, train
from flame_transport.flower_compat import SUPERLINK_NODE_ID, set_task_identity
from flame_transport.panda_spec import VELOCITY_LIMITS

TASK = "slide_block_to_target"
ENV = 4


@pytest.fixture(scope="module")
def bag_root(demo_bags):
    """Three demonstrations of env 4 and one of a held-out env, recorded over ROS 2."""
    demo_bags.root_with(TASK, [ENV], demos=3)
    return demo_bags.root_with(TASK, [410], demos=1)


def test_local_training_fits_the_demonstrations(bag_root):
    data = load_client_data(bags.env_dir(bag_root, TASK, ENV), image_size=32)
    model = make_policy(32)
    before = action_rmse(model, data.train)
    losses = []
    train(model, data.train, TrainConfig(local_epochs=15, learning_rate=1e-3, seed=1),
          on_epoch=lambda epoch, loss: losses.append((epoch, loss)))
    assert [e for e, _ in losses] == list(range(1, 16))
    assert action_rmse(model, data.train) < 0.5 * before
    assert losses[-1][1] < losses[0][1]


def test_training_is_deterministic_for_a_seed(bag_root):
    data = load_client_data(bags.env_dir(bag_root, TASK, ENV), image_size=32)
    a, b = make_policy(32), make_policy(32)
    train(a, data.train, TrainConfig(local_epochs=2, seed=5))
    train(b, data.train, TrainConfig(local_epochs=2, seed=5))
    for (name, pa), pb in zip(a.state_dict().items(), b.state_dict().values()):
        assert torch.equal(pa, pb), name


def test_the_fused_adam_follows_the_per_parameter_adams_loss_curve(bag_root):
    """The fused kernel train() uses is torch's Adam rounded differently: over five epochs its losses stay
    within 1e-3 (relative) of the reference implementation's, and the weights within 1e-3."""
    data = load_client_data(bags.env_dir(bag_root, TASK, ENV), image_size=32)
    curves, models = {}, {}
    for fused in (False, True):
        torch.manual_seed(3)
        models[fused], curves[fused] = make_policy(32), []
        train(models[fused], data.train, TrainConfig(local_epochs=5, learning_rate=1e-3, seed=3),
              on_epoch=lambda _epoch, loss, curve=curves[fused]: curve.append(loss), fused_adam=fused)
    assert curves[True][-1] < curves[True][0]
    np.testing.assert_allclose(curves[True], curves[False], rtol=1e-3)
    for (name, fused), reference in zip(models[True].state_dict().items(), models[False].state_dict().values()):
        torch.testing.assert_close(fused, reference, rtol=1e-3, atol=1e-3, msg=name)


def _message(kind: str, model, config: dict) -> Message:
    set_task_identity(run_id=1, node_id=SUPERLINK_NODE_ID)
    content = RecordDict({"arrays": ArrayRecord(model.state_dict()), "config": ConfigRecord(config)})
    return Message(content=content, dst_node_id=1, message_type=kind)


def _context(node_config: dict) -> Context:
    return Context(run_id=1, node_id=1, node_config=node_config, state=RecordDict(), run_config={})


def test_the_client_app_trains_and_evaluates_on_the_robots_bags(bag_root):
    node_config = {"bag-dir": str(bags.env_dir(bag_root, TASK, ENV)), "image-size": 32}
    model = make_policy(32)
    reply = bc_app(_message(MessageType.TRAIN, model, {"server-round": 1, "local-epochs": 2, "learning-rate": 1e-3}),
                   _context(node_config))
    assert not reply.has_error(), reply.error
    metrics = reply.content["metrics"]
    data = load_client_data(node_config["bag-dir"], 32)
    assert metrics["num-examples"] == len(data.train) and metrics["train_loss"] > 0
    trained = reply.content["arrays"].to_torch_state_dict()
    assert trained.keys() == model.state_dict().keys()
    assert any(not torch.equal(trained[k], v) for k, v in model.state_dict().items())
    model.load_state_dict(trained)
    reply = bc_app(_message(MessageType.EVALUATE, model, {"server-round": 1}), _context(node_config))
    assert reply.content["metrics"]["num-examples"] == len(data.validation)
    assert reply.content["metrics"]["val_rmse"] == pytest.approx(action_rmse(model, data.validation), rel=1e-5)


def test_the_client_app_trains_the_policy_its_node_config_names(bag_root):
    node_config = {"bag-dir": str(bags.env_dir(bag_root, TASK, ENV)), "image-size": 32, "image-norm": "group",
                   "gripper-input": "none", "image-pool": "spatial_softmax"}
    model = make_policy(32, "group", "none", "spatial_softmax")
    reply = bc_app(_message(MessageType.TRAIN, model, {"server-round": 1, "local-epochs": 1}), _context(node_config))
    assert not reply.has_error(), reply.error
    assert reply.content["arrays"].to_torch_state_dict().keys() == model.state_dict().keys()
    # The paper's encoder sent to a robot configured for the other one: refused, not half-loaded.
    with pytest.raises(RuntimeError, match="image_encoder.10.weight"):
        bc_app(_message(MessageType.TRAIN, make_policy(32), {"server-round": 1}), _context(node_config))


def test_a_checkpoint_says_which_image_encoder_and_state_input_it_holds(tmp_path):
    image, state = torch.rand(1, 3, 32, 32) * 2 - 1, torch.zeros(1, 8)
    for image_norm, gripper_input, image_pool in itertools.product(IMAGE_NORMS, GRIPPER_INPUTS, IMAGE_POOLS):
        model = make_policy(32, image_norm, gripper_input, image_pool)
        path = tmp_path / f"{image_norm}-{gripper_input}-{image_pool}.pt"
        torch.save(model.state_dict(), path)
        loaded = load_policy(path)
        assert loaded.config == model.config
        assert torch.equal(loaded(image, state), model.eval()(image, state))
    with pytest.raises(ValueError, match="image_norm must be one of none, group, got 'batch'"):
        make_policy(32, "batch")
    with pytest.raises(ValueError, match="gripper_input must be one of flag, none, got 'copy'"):
        make_policy(32, gripper_input="copy")
    with pytest.raises(ValueError, match="image_pool must be one of flatten, spatial_softmax, got 'max'"):
        make_policy(32, image_pool="max")
    misshapen = make_policy(32).state_dict()
    misshapen["state_encoder.0.weight"] = torch.zeros(256, 5)
    torch.save(misshapen, tmp_path / "misshapen.pt")
    with pytest.raises(ValueError, match="(?s)its arrays do not fit the BC policy: .*state_encoder.0.weight"):
        load_policy(tmp_path / "misshapen.pt")


def test_the_spatial_softmax_gives_where_each_feature_map_fires():
    pool = SpatialSoftmax(side=5)
    maps = torch.zeros(2, 3, 5, 5)
    maps[0, 0, 0, 4] = maps[0, 1, 4, 0] = maps[1, 2, 2, 2] = 50.0  # one sharp peak per map; the rest flat
    keypoints = pool(maps).view(2, 3, 2)
    assert torch.allclose(keypoints[0, 0], torch.tensor([1.0, -1.0]), atol=1e-3)  # (x, y): right, top row
    assert torch.allclose(keypoints[0, 1], torch.tensor([-1.0, 1.0]), atol=1e-3)
    assert torch.allclose(keypoints[1, 2], torch.tensor([0.0, 0.0]), atol=1e-3)
    assert torch.allclose(keypoints[0, 2], torch.tensor([0.0, 0.0]), atol=1e-6)  # a flat map: its centre
    # The policy's image features follow the object: the same blob shifted gives different actions.
    policy = make_policy(32, image_pool="spatial_softmax").eval()
    left, right = torch.full((1, 3, 32, 32), -1.0), torch.full((1, 3, 32, 32), -1.0)
    left[..., 12:20, 2:10], right[..., 12:20, 22:30] = 1.0, 1.0
    state = torch.zeros(1, 8)
    assert not torch.allclose(policy(left, state), policy(right, state))


def test_a_policy_without_the_gripper_input_ignores_the_gripper_flag():
    image = torch.rand(4, 3, 32, 32) * 2 - 1
    state = torch.rand(4, 8) * 2 - 1
    flipped = state.clone()
    flipped[:, 7] = -flipped[:, 7]
    blind, sighted = make_policy(32, gripper_input="none").eval(), make_policy(32).eval()
    assert blind.state_encoder[0].in_features == 7
    assert torch.equal(blind(image, state), blind(image, flipped))
    assert not torch.equal(sighted(image, state), sighted(image, flipped))


def test_the_client_app_names_what_is_missing(tmp_path):
    """The robot client turns these into error replies naming the cause (see test_federation)."""
    model = make_policy(32)
    with pytest.raises(ValueError, match="node_config has no 'bag-dir'"):
        bc_app(_message(MessageType.TRAIN, model, {}), _context({"image-size": 32}))
    with pytest.raises(bags.BagError, match="holds no complete demonstration bag"):
        bc_app(_message(MessageType.TRAIN, model, {}), _context({"bag-dir": str(tmp_path), "image-size": 32}))
    with pytest.raises(ValueError, match="learning_rate must be a finite number above 0"):
        TrainConfig.from_flower({"learning-rate": 0.0}, seed=0)
    for lie, reason in (('{"image_size": 8192}', "asks for 8192 px images; a robot trains at most 512 px"),
                        ('{"image_pool": "max"}', "not a BC policy's config: image_pool must be one of"),
                        ("[1", "not a BC policy's config")):
        with pytest.raises(ValueError, match=re.escape(reason)):
            bc_app(_message(MessageType.TRAIN, model, {"model-args": lie}), _context({"bag-dir": str(tmp_path)}))


def test_central_offline_evaluation_reads_the_held_out_bags(bag_root):
    config = EvaluationConfig.from_json({"task": TASK, "validation_envs": [ENV], "test_envs": [410],
                                         "bag_root": str(bag_root)})
    evaluator = CentralEvaluator(config, lambda: make_policy(32))
    model = make_policy(32)
    report = evaluator.evaluate_round(ArrayRecord(model.state_dict()), server_round=0)
    held_out = samples_from(load_episodes(bags.env_dir(bag_root, TASK, 410)), 32)
    assert report.test.rmse[410] == pytest.approx(action_rmse(model, held_out), rel=1e-5)
    assert report.validation.success is None  # no rollouts of the untrained round-0 model
    assert set(report.summary()) == {"val_rmse", "test_rmse", "val_mse_raw", "test_mse_raw"}
    # ELSA's figure, computed here from its definition: raw actions (rad/s, gripper 0/1), a mean of
    # the MSE of each batch of 32.
    with torch.no_grad():
        predicted = model(held_out.images.float() / 127.5 - 1.0, held_out.states).numpy()
    limits = np.append(VELOCITY_LIMITS, 0.5)
    offset = np.append(np.zeros(7), 0.5)
    raw_predicted, raw_expert = predicted * limits + offset, held_out.actions.numpy() * limits + offset
    batches = [((raw_predicted[i:i + 32] - raw_expert[i:i + 32]) ** 2).mean() for i in range(0, len(held_out), 32)]
    assert report.test.mse_raw[410] == pytest.approx(np.mean(batches), rel=1e-4)
    assert set(np.unique(raw_expert[:, 7])) <= {0.0, 1.0}
    evaluator.close()


def test_rollouts_are_deterministic_and_end_at_the_step_limit():
    controller = PolicyController(make_policy(32))
    robot = SimRobot(TASK)
    trajectories = []
    for _ in range(2):
        frames = []
        success, steps = run_episode(robot, controller, 410, seed=3, max_steps=12, frames=frames)
        trajectories.append((success, steps, robot.sim.arm_positions(), frames[-1]))
    robot.close()
    (s1, n1, q1, f1), (s2, n2, q2, f2) = trajectories
    assert (s1, n1) == (s2, n2) == (False, 12)
    np.testing.assert_array_equal(q1, q2)
    np.testing.assert_array_equal(f1, f2)


@pytest.mark.parametrize("cameras", [FRONT_VIEW, FRONT_AND_WRIST])
def test_online_evaluation_over_ros_matches_the_in_process_one(fleet, monkeypatch, cameras):
    """The same policy, environment and seed: the same episode through a sim node over ROS 2 (for a policy
    seeing the wrist camera too, the sim node publishing it)."""
    import rclpy

    from flame_learning.rollout import RosRobot

    fleet.start("evaluator_sim", [str(resolve_executable("flame_sim", "sim_node")), "--ros-args", "-r",
                                  "__ns:=/evaluator", *ros_params(task=TASK, env_id=410,
                                                                  wrist_camera=cameras == FRONT_AND_WRIST)])
    torch.manual_seed(7)
    model = make_policy(32, cameras=cameras)
    views = model.config.views
    with torch.no_grad():  # a policy that moves: larger output weights than at initialisation
        model.head[-2].weight.mul_(30.0)
    monkeypatch.setenv("ROS_DOMAIN_ID", fleet.env["ROS_DOMAIN_ID"])
    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    rclpy.init()
    try:
        results = {}
        for name, robot in (("ros", RosRobot("/evaluator", views=views)), ("inprocess", SimRobot(TASK, views=views))):
            frames = []
            success, steps = run_episode(robot, PolicyController(model), 410, seed=11, max_steps=40, frames=frames)
            results[name] = (success, steps, np.stack(frames))
            robot.close()
    finally:
        rclpy.shutdown()
    ros, local = results["ros"], results["inprocess"]
    assert ros[:2] == local[:2] and ros[2].shape[-1] == 3  # the frames kept to look at: the front camera's
    assert np.abs(ros[2][-1].astype(int) - ros[2][0].astype(int)).mean() > 0.5  # the arm moved
    np.testing.assert_array_equal(ros[2], local[2])


def test_evaluation_config_and_best_round():
    with pytest.raises(ValueError, match="unknown task 'fly'"):
        EvaluationConfig.from_json({"task": "fly", "validation_envs": [1], "test_envs": [2]})
    with pytest.raises(ValueError, match="episodes must be a positive integer"):
        EvaluationConfig.from_json({"task": TASK, "validation_envs": [1], "test_envs": [2], "episodes": 0})
    with pytest.raises(ValueError, match="demos_per_env must be a non-negative integer"):
        EvaluationConfig.from_json({"task": TASK, "validation_envs": [1], "test_envs": [2], "demos_per_env": -1})
    def report(rmse, success=None):
        return EvaluationReport(SplitResult({400: rmse}, None if success is None else {400: success}),
                                SplitResult({410: 0.5}))

    rounds = {0: report(0.1), 1: report(0.3, [True, False]), 2: report(0.2, [True, False]),
              3: report(0.1, [False, False])}
    assert best_round(rounds) == 2  # best success, then the lower RMSE; never the untrained round 0
    assert best_round(rounds, tie_break="first") == 1  # ELSA's: the first round with the best success
    assert best_round({0: rounds[0]}) == 0
    with pytest.raises(ValueError, match="tie_break must be one of lowest_rmse, first"):
        EvaluationConfig.from_json({"task": TASK, "validation_envs": [1], "test_envs": [2], "tie_break": "last"})
    with pytest.raises(ValueError, match="max_steps must be a positive integer"):
        EvaluationConfig.from_json({"task": TASK, "validation_envs": [1], "test_envs": [2], "max_steps": 0})
    assert EvaluationConfig.from_json({"task": TASK, "validation_envs": [1], "test_envs": [2]}).max_steps == 300


def test_random_shift_moves_whole_frames_and_only_in_training():
    images = torch.rand(6, 3, 64, 64)
    shifted = random_shift(images, torch.Generator().manual_seed(1))
    again = random_shift(images, torch.Generator().manual_seed(1))
    assert shifted.shape == images.shape and torch.equal(shifted, again)  # seeded
    pad = 3  # 4/84 of 64 pixels
    padded = torch.nn.functional.pad(images, (pad,) * 4, mode="replicate")
    for k in range(len(images)):  # every frame is a window of its padded self, at most `pad` off
        windows = [(dy, dx) for dy in range(2 * pad + 1) for dx in range(2 * pad + 1)
                   if torch.equal(padded[k, :, dy:dy + 64, dx:dx + 64], shifted[k])]
        assert windows, f"frame {k} is not a shifted copy of itself"
    assert not torch.equal(shifted, images)
    assert augment(images, "none", torch.Generator()) is images
    with pytest.raises(ValueError, match="augment must be one of none, random_shift, colour_jitter, or several of "
                                         "random_shift, colour_jitter joined by '\\+' \\(each once\\), got 'flip'"):
        TrainConfig(augment="flip")


class _StatesSeen(torch.nn.Module):
    """A linear policy that keeps every state batch it is given."""

    def __init__(self):
        super().__init__()
        self.linear = torch.nn.Linear(8, 8)
        self.states: list[torch.Tensor] = []

    def forward(self, image, state):
        self.states.append(state.detach().clone())
        return self.linear(state)


def test_state_dropout_blanks_that_fraction_of_training_states_and_none_by_default():
    from flame_learning.dataset import Samples

    data = Samples(torch.zeros(2000, 3, 8, 8, dtype=torch.uint8), torch.rand(2000, 8) + 0.5, torch.zeros(2000, 8))
    for fraction in (0.0, 0.3):
        model = _StatesSeen()
        train(model, data, TrainConfig(local_epochs=2, batch_size=100, state_dropout=fraction))
        seen = torch.cat(model.states)
        blank = (seen == 0).all(dim=1)
        assert len(seen) == 4000 and bool(((seen == 0).any(dim=1) == blank).all())  # whole rows or nothing
        assert abs(blank.float().mean().item() - fraction) < 0.03, (fraction, blank.float().mean())
    config = TrainConfig.from_flower(ConfigRecord({"state-dropout": 0.25, "augment": "random_shift"}), seed=0)
    assert config.state_dropout == 0.25 and TrainConfig().state_dropout == 0.0
    for bad in (1.0, -0.1):
        with pytest.raises(ValueError, match=f"state_dropout must be at least 0, below 1, got {bad}"):
            TrainConfig(state_dropout=bad)
    for bad, message in (({"learning_rate": float("inf")}, "learning_rate must be a finite number above 0, got inf"),
                         ({"weight_decay": float("nan")}, "weight_decay must be a finite number, 0 or above, got nan"),
                         ({"learning_rate": 0.0}, "learning_rate must be a finite number above 0, got 0.0")):
        with pytest.raises(ValueError, match=message):
            TrainConfig(**bad)


def test_colour_jitter_changes_each_frames_colours_within_range_and_composes():
    from flame_learning.normalization import pixels
    images = pixels(torch.randint(0, 256, (8, 3, 32, 32), dtype=torch.uint8))
    jittered = colour_jitter(images, torch.Generator().manual_seed(3))
    assert torch.equal(jittered, colour_jitter(images, torch.Generator().manual_seed(3)))  # seeded
    assert jittered.shape == images.shape and jittered.min() >= -1.0 and jittered.max() <= 1.0
    # Each frame gets its own colours: the channel means move by different amounts frame to frame.
    shift = (jittered - images).mean(dim=(2, 3))
    assert shift.abs().min() > 0 and len(set(shift[:, 0].round(decimals=3).tolist())) == len(images)
    # Colours only: where a pixel sits is kept (the jitter is monotone in each channel's intensity).
    flat, flat_jittered = images[0, 0].flatten(), jittered[0, 0].flatten()
    order = flat.argsort()
    assert bool((flat_jittered[order].diff() >= -1e-6).all())
    # Joined names apply left to right with one generator, as a training batch sees them.
    both = augment(images, "random_shift+colour_jitter", torch.Generator().manual_seed(5))
    generator = torch.Generator().manual_seed(5)
    assert torch.equal(both, colour_jitter(random_shift(images, generator), generator))
    for bad in ("random_shift+random_shift", "random_shift+", "none+colour_jitter"):
        with pytest.raises(ValueError, match=f"augment must be one of .*, got '{re.escape(bad)}'"):
            TrainConfig(augment=bad)


def test_every_bench_train_table_holds_the_variants_its_rows_are_compared_with():
    from flame_learning.bench import BARE, DEFAULT_THREADS_VARIANTS, VARIANTS
    for table in (VARIANTS, DEFAULT_THREADS_VARIANTS):
        names = {variant.name for variant in table}
        assert BARE in names
        assert {variant.reference for variant in table} <= names


@pytest.mark.slow
@pytest.mark.parametrize("fleet_host", [False, True], ids=["processes", "fleet_host"])
def test_bench_schedule_lets_no_more_robots_train_at_once_than_its_schedule_says(fleet_host):
    """Else its rows would compare the same schedule under different names."""
    from flame_learning.bench_schedule import Schedule, training_spans

    spans = sorted(training_spans(3, Schedule("one at a time", 1, fleet_host=fleet_host)))
    assert len(spans) == 3
    assert all(end <= next_start for (_, end), (next_start, _) in zip(spans, spans[1:])), spans


def test_make_policy_takes_every_field_of_the_policy_config():
    """The aggregator builds the global model as make_policy(**model_args), model_args being a PolicyConfig."""
    from flame_learning.policy import PolicyConfig, make_policy

    config = PolicyConfig(image_size=32, labels="elsa")
    assert make_policy(**config.to_json()).config == config
