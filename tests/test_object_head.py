"""The object head (beyond the paper): a policy that also says where the task's objects are, trained on
labelled scenes each robot renders of its own environment (flame_learning.objects)."""

import pytest
import torch
from flwr.app import ArrayRecord, ConfigRecord, Context, Message, RecordDict
from flwr.app.message_type import MessageType

from flame_bringup.presets import PRESETS
from flame_client.apps.bc import app as bc_app
from flame_learning import bags
from flame_learning.checkpoints import load_policy
from flame_learning.dataset import load_client_data
from flame_learning.normalization import pixels
from flame_learning.objects import ObjectSamples, render_scenes
from flame_learning.policy import OBJECT_HEAD_KEY, TCP_OFFSET, make_policy
from flame_learning.training import TrainConfig, pretrain_objects, train
from flame_sim.envs import EnvSpec
from flame_transport.flower_compat import SUPERLINK_NODE_ID, set_task_identity

TASK = "slide_block_to_target"
ENV = 4
SIZE = 32
HEAD_KEYS = {OBJECT_HEAD_KEY, "object_head.bias"}


@pytest.fixture(scope="module")
def env_dir(demo_bags):
    """Three demonstrations of env 4, recorded over ROS 2."""
    return bags.env_dir(demo_bags.root_with(TASK, [ENV], demos=3), TASK, ENV)


@pytest.fixture(scope="module")
def scenes(env_dir):
    """240 labelled scenes of env 4, the arm in poses of its demonstrations: 200 to train on, 40 held out."""
    data = load_client_data(env_dir, SIZE)
    rendered = ObjectSamples.of(render_scenes(EnvSpec.from_json(data.environment), 240, data.poses, seed=0,
                                              image_size=data.frame_size), SIZE)
    return (ObjectSamples(rendered.images[:200], rendered.offsets[:200]),
            ObjectSamples(rendered.images[200:], rendered.offsets[200:]))


def test_without_scenes_a_policy_with_the_head_trains_as_the_papers_does_number_for_number(env_dir):
    data = load_client_data(env_dir, SIZE)
    paper, with_head = make_policy(SIZE), make_policy(SIZE, aux_objects=TCP_OFFSET)
    assert set(with_head.state_dict()) - set(paper.state_dict()) == HEAD_KEYS
    assert not set(paper.state_dict()) - set(with_head.state_dict())
    config = TrainConfig(local_epochs=1, learning_rate=1e-3, seed=2)
    assert train(paper, data.train, config).objects is None
    train(with_head, data.train, config)
    for name, value in paper.state_dict().items():
        assert torch.equal(value, with_head.state_dict()[name]), name
    with pytest.raises(ValueError, match="no object head"):
        paper.locate(torch.zeros(1, 256))
    with pytest.raises(ValueError, match="object head"):
        train(paper, data.train, config, scenes=ObjectSamples(data.train.images[:2], torch.zeros(2, 6)))


def _object_error(model, held_out: ObjectSamples) -> float:
    with torch.no_grad():
        model.eval()
        return float(((model.locate(model.encode(pixels(held_out.images))) - held_out.offsets) ** 2).mean())


def test_the_head_learns_where_the_objects_are_from_scenes_it_never_saw(env_dir, scenes):
    data = load_client_data(env_dir, SIZE)
    fitted, held_out = scenes
    model = make_policy(SIZE, aux_objects=TCP_OFFSET)
    guess = float(((fitted.offsets.mean(0) - held_out.offsets) ** 2).mean())  # the mean offset, whatever the image
    before = _object_error(model, held_out)
    curve = []
    losses = train(model, data.train, TrainConfig(local_epochs=15, learning_rate=1e-3, seed=1), scenes=fitted,
                   on_epoch=lambda _epoch, loss: curve.append(loss))
    after = _object_error(model, held_out)
    assert after < 0.5 * guess, (before, after, guess)
    assert losses.objects is not None and losses.objects < 0.5 * guess
    assert curve[-1] < curve[0]  # and it still learns the actions


def test_pretraining_on_scenes_alone_teaches_the_encoder_and_head_and_leaves_the_action_path(env_dir, scenes):
    fitted, held_out = scenes
    model = make_policy(SIZE, aux_objects=TCP_OFFSET)
    before = {k: v.clone() for k, v in model.state_dict().items()}
    guess = float(((fitted.offsets.mean(0) - held_out.offsets) ** 2).mean())
    config = TrainConfig(learning_rate=1e-3, seed=3, aux_scenes=len(fitted), aux_pretrain_epochs=15)
    curve = []
    last = pretrain_objects(model, fitted, config, on_epoch=lambda _epoch, loss: curve.append(loss))
    assert len(curve) == 15 and last == curve[-1] < curve[0]
    assert _object_error(model, held_out) < 0.5 * guess
    after = model.state_dict()
    for name, value in before.items():  # the action head and the state encoder are BC's alone
        assert torch.equal(value, after[name]) == name.startswith(("head.", "state_encoder.")), name
    # BC after pretraining draws what BC without it draws: the pretrained and a fresh copy of the same
    # weights take the same batches.
    data = load_client_data(env_dir, SIZE)
    twin = make_policy(SIZE, aux_objects=TCP_OFFSET)
    twin.load_state_dict(model.state_dict())
    bc = TrainConfig(local_epochs=1, learning_rate=1e-3, seed=3)
    assert train(model, data.train, bc).behaviour == train(twin, data.train, bc).behaviour
    with pytest.raises(ValueError, match="object head"):
        pretrain_objects(make_policy(SIZE), fitted, config)


def test_a_preset_pretrains_only_on_scenes_and_with_every_robot_in_round_1():
    assert "aux-pretrain-epochs" in TrainConfig().to_flower()
    with pytest.raises(ValueError, match="aux_pretrain_epochs \\(0 without scenes"):
        PRESETS["default"].with_overrides(aux_pretrain_epochs=5)
    with pytest.raises(ValueError, match="aux_pretrain_epochs \\(0 unless every robot trains every round"):
        PRESETS["fleet"].with_overrides(aux_objects=TCP_OFFSET, aux_scenes=10, aux_pretrain_epochs=5)
    both = PRESETS["default"].with_overrides(aux_objects=TCP_OFFSET, aux_scenes=10, aux_pretrain_epochs=5)
    assert both.train.aux_pretrain_epochs == 5


def test_a_checkpoint_with_the_head_loads_as_such(tmp_path):
    model = make_policy(SIZE, aux_objects=TCP_OFFSET)
    torch.save(model.state_dict(), tmp_path / "head.pt")
    loaded = load_policy(tmp_path / "head.pt")
    assert loaded.config.aux_objects == TCP_OFFSET
    image = torch.rand(2, 3, SIZE, SIZE) * 2 - 1
    assert torch.equal(loaded.locate(loaded.encode(image)), model.eval().locate(model.encode(image)))


def _message(model, config: dict) -> Message:
    set_task_identity(run_id=1, node_id=SUPERLINK_NODE_ID)
    content = RecordDict({"arrays": ArrayRecord(model.state_dict()), "config": ConfigRecord(config)})
    return Message(content=content, dst_node_id=1, message_type=MessageType.TRAIN)


def test_a_robot_renders_scenes_of_its_own_environment_and_trains_the_head_on_them(env_dir):
    context = Context(run_id=1, node_id=1, state=RecordDict(), run_config={},
                      node_config={"bag-dir": str(env_dir), "image-size": SIZE, "aux-objects": TCP_OFFSET})
    model = make_policy(SIZE, aux_objects=TCP_OFFSET)
    config = {"server-round": 1, "local-epochs": 1, "aux-scenes": 20}
    reply = bc_app(_message(model, config), context)
    assert not reply.has_error(), reply.error
    assert reply.content["metrics"]["aux_loss"] > 0 and "pretrain_loss" not in reply.content["metrics"]
    # Pretraining on the scenes comes before round 1's behaviour cloning, and only then.
    pretraining = {**config, "aux-pretrain-epochs": 2}
    first = bc_app(_message(model, pretraining), context).content["metrics"]
    second = bc_app(_message(model, {**pretraining, "server-round": 2}), context).content["metrics"]
    assert first["pretrain_loss"] > 0 and "pretrain_loss" not in second
    trained = reply.content["arrays"].to_torch_state_dict()
    assert not torch.equal(trained[OBJECT_HEAD_KEY], model.state_dict()[OBJECT_HEAD_KEY])
    with pytest.raises(ValueError, match="aux_scenes must be 0 to 20000"):
        bc_app(_message(model, {**config, "aux-scenes": 10**7}), context)
    paper = Context(run_id=1, node_id=1, state=RecordDict(), run_config={},
                    node_config={"bag-dir": str(env_dir), "image-size": SIZE})
    with pytest.raises(ValueError, match="no object head"):
        bc_app(_message(make_policy(SIZE), config), paper)


def test_a_hand_offset_head_learns_from_the_same_scenes_labelled_in_the_grippers_axes(env_dir):
    from flame_client.apps.bc import scenes_for
    from flame_learning.policy import HAND_OFFSET, PolicyConfig

    data = load_client_data(env_dir, SIZE)
    config = TrainConfig(aux_scenes=12)
    world, hand = (scenes_for(data, config, PolicyConfig(image_size=SIZE, aux_objects=kind), str(env_dir), seed=0)
                   for kind in (TCP_OFFSET, HAND_OFFSET))
    assert torch.equal(world.images, hand.images)  # the same scenes
    lengths = lambda s: s.offsets.reshape(-1, 2, 3).norm(dim=2)  # noqa: E731
    torch.testing.assert_close(lengths(world), lengths(hand), atol=1e-5, rtol=1e-5)  # the same offsets, turned
    assert (world.offsets - hand.offsets).abs().max() > 0.05


def test_a_preset_asks_for_scenes_and_the_head_together():
    with pytest.raises(ValueError, match="aux_scenes \\(0 without an object head"):
        PRESETS["default"].with_overrides(aux_scenes=100)
    with pytest.raises(ValueError, match="aux_scenes \\(at least 1 with an object head"):
        PRESETS["default"].with_overrides(aux_objects=TCP_OFFSET)
    both = PRESETS["default"].with_overrides(aux_objects=TCP_OFFSET, aux_scenes=100)
    assert both.policy.aux_objects == TCP_OFFSET and both.train.aux_scenes == 100
