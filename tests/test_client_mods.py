"""Client mods given to a robot (`-p client_mods:=…`): applied as Flower applies them, around the app's own."""

import pytest
from flwr.app import Context, Message, MetricRecord, RecordDict
from flwr.clientapp import ClientApp

from flame_client.robot_client import load_client_app
from flame_transport.flower_compat import set_task_identity
from flame_transport.node_runner import StartupError

calls: list[str] = []


def outer_mod(msg, ctxt, call_next):
    calls.append("outer")
    return call_next(msg, ctxt)


def inner_mod(msg, ctxt, call_next):
    calls.append("inner")
    return call_next(msg, ctxt)


def own_mod(msg, ctxt, call_next):
    calls.append("own")
    return call_next(msg, ctxt)


app = ClientApp(mods=[own_mod])


@app.train()
def train(msg: Message, context: Context) -> Message:
    calls.append("train")
    return Message(RecordDict({"metrics": MetricRecord({"num-examples": 1})}), reply_to=msg)


@app.train("stage")
def train_stage(msg: Message, context: Context) -> Message:
    calls.append("train.stage")
    return Message(RecordDict({"metrics": MetricRecord({"num-examples": 1})}), reply_to=msg)


@app.evaluate()
def evaluate(msg: Message, context: Context) -> Message:
    calls.append("evaluate")
    return Message(RecordDict({"metrics": MetricRecord({"num-examples": 1})}), reply_to=msg)


def _serve(call, message_type: str) -> list[str]:
    set_task_identity(run_id=1, node_id=2)
    calls.clear()
    call(Message(RecordDict(), dst_node_id=2, message_type=message_type),
         Context(run_id=1, node_id=2, node_config={}, state=RecordDict(), run_config={}))
    return list(calls)


def test_mods_wrap_the_app_outermost_first_and_a_scoped_one_only_its_message_type():
    call = load_client_app("test_client_mods:app", "test_client_mods:outer_mod, train=test_client_mods:inner_mod")
    assert _serve(call, "train") == ["outer", "inner", "own", "train"]
    assert _serve(call, "evaluate") == ["outer", "own", "evaluate"]
    assert _serve(call, "train.stage") == ["outer", "inner", "own", "train.stage"]  # Flower's <type>.<action>


def test_without_mods_the_app_itself_serves():
    assert load_client_app("test_client_mods:app") is app


@pytest.mark.parametrize("mods, message", [
    ("fit=test_client_mods:inner_mod", "'fit=' names no message type"),
    ("test_client_mods:calls", "client mod 'test_client_mods:calls' is a list, not a Flower Mod"),
])
def test_a_mod_that_is_not_one_is_refused_by_name(mods, message):
    with pytest.raises(StartupError, match=message):
        load_client_app("test_client_mods:app", mods)
