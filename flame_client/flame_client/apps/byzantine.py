"""The Byzantine ClientApp: the BC app (`flame_client.apps.bc`) with one attack on its train replies.

Node config: the BC app's own (bag-dir, demos, image-size, train-fraction, seed, torch-threads)
plus
  attack        sign_flip, noise, free_rider or label_shuffle (required)
  attack-scale  the attack's scale where it takes one (sign_flip: 4, noise: 10 by default)
e.g. `-p client_app:=flame_client.apps.byzantine:app -p node_config:="bag-dir='bags/close_box/env_7'
image-size=64 attack='sign_flip' attack-scale=4.0"`. What each attack sends is defined in
`flame_client.attacks`; training is the BC app's, and evaluation is the BC app's, honest.
An unknown attack or a bad scale fails the instruction with an error reply naming it.
"""

from __future__ import annotations

import numpy as np
import torch
from flwr.app import Array, ArrayRecord, Context, Message, MetricRecord, RecordDict
from flwr.clientapp import ClientApp

from flame_client.apps import bc
from flame_client.attacks import Attack, noised, sign_flipped
from flame_client.progress import report
from flame_learning.dataset import Samples
from flame_learning.training import action_rmse

app = ClientApp()
app.evaluate()(bc.evaluate_policy)


def shuffled_actions(samples: Samples, seed: int) -> Samples:
    """The same images and states, each paired with another sample's action (a seeded permutation)."""
    order = torch.randperm(len(samples), generator=torch.Generator().manual_seed(seed))
    return Samples(images=samples.images, states=samples.states, actions=samples.actions[order])


def _free_ride(msg: Message, context: Context) -> Message:
    model, data, _seed = bc.robot_setup(msg, context)
    report(stage="training", epoch=1, total_epochs=1, fraction=1.0)
    # The loss an honest robot would start from: the reply looks like one of a robot that trained.
    metrics = {"num-examples": len(data.train), "train_loss": action_rmse(model, data.train) ** 2}
    return Message(content=RecordDict({"arrays": msg.content["arrays"], "metrics": MetricRecord(metrics)}),
                   reply_to=msg)


def _poisoned_weights(msg: Message, honest: Message, attack: Attack, context: Context) -> Message:
    """The honest reply with its weights replaced by what the model-poisoning attack sends."""
    global_record: ArrayRecord = msg.content["arrays"]
    local_record: ArrayRecord = honest.content["arrays"]
    names = list(global_record.keys())
    global_arrays = [global_record[name].numpy() for name in names]
    local_arrays = [local_record[name].numpy() for name in names]
    if attack.name == "sign_flip":
        sent = sign_flipped(global_arrays, local_arrays, attack.scale)
    else:
        config = msg.content["config"] if "config" in msg.content else {}
        rng = np.random.default_rng([int(context.node_config.get("seed", 0)), int(config.get("server-round", 0))])
        sent = noised(global_arrays, local_arrays, attack.scale, rng)
    arrays = ArrayRecord({name: Array(array) for name, array in zip(names, sent)})
    return Message(content=RecordDict({"arrays": arrays, "metrics": honest.content["metrics"]}), reply_to=msg)


@app.train()
def train_as_attacker(msg: Message, context: Context) -> Message:
    attack = Attack.from_node_config(context.node_config)
    if attack.name == "free_rider":
        return _free_ride(msg, context)
    if attack.name == "label_shuffle":
        return bc.train_reply(msg, context, poison=shuffled_actions)
    return _poisoned_weights(msg, bc.train_reply(msg, context), attack, context)
