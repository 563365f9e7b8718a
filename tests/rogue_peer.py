"""A peer on the fleet's DDS domain that lies, one way per mode.

Open fleets, bad input:
    python rogue_peer.py registrations   # malformed, oversized and repeated RegisterClient requests
    python rogue_peer.py models          # global models that must not decode, and junk of another run
    python rogue_peer.py burst           # 500 registrations at once
Authenticated fleets, speaking for others:
    python rogue_peer.py action_server ROBOT [KEY]    # a second Instruction server on /ROBOT/instruction
    python rogue_peer.py goals ROBOT RUN_ID AGGREGATOR_KEY  # forged and replayed instructions to ROBOT
    python rogue_peer.py heartbeats ROBOT             # forged and replayed heartbeats for ROBOT
    python rogue_peer.py verdicts                     # every verdict echoed with its outcome flipped
    python rogue_peer.py updates ROBOT                # forgeries of each of ROBOT's updates, on its topic
    python rogue_peer.py sybils N                     # N registrations under ids nobody listed

It prints what it did, one line per attempt; servers and publishers run until stopped. KEY and
AGGREGATOR_KEY stand for a key the attacker captured a signed message of: with them it forges
messages a real signature covers, but for the wrong instruction, run or robot (replays).
"""

import sys
import tempfile
import time
import traceback
import uuid
from pathlib import Path

import numpy as np
import rclpy
from flwr.app import Array, ArrayRecord, ConfigRecord, Message, MetricRecord, RecordDict
from rclpy.action import ActionClient, ActionServer, GoalResponse

from flame_msgs.action import Instruction
from flame_msgs.msg import ArrayRecord as RosArrayRecord
from flame_msgs.msg import GlobalModel, Header, Heartbeat, Tensor, Update, UpdateVerdict
from flame_msgs.srv import RegisterClient
from flame_transport import names
from flame_transport.codec import (
    WireRecord,
    WireTensor,
    decode_array_record,
    encode_message,
    read_record_cdr,
    record_cdr,
    seal,
    tensors_digest,
)
from flame_transport.errors import PayloadError
from flame_transport.flower_compat import set_task_identity
from flame_transport.trust import (
    Signer,
    generate_keys,
    load_private_key,
    sign_instruction,
    sign_registration,
    sign_reply,
)


def registrations(node) -> None:
    client = node.create_client(RegisterClient, names.register_service(names.AGGREGATOR_NODE))
    assert client.wait_for_service(timeout_sec=60), "no aggregator"
    requests = {
        "bad action name": RegisterClient.Request(client_id="rogue_a", instruction_action="/not a valid//name!"),
        "huge client id": RegisterClient.Request(client_id="x" * 100_000, instruction_action="/rogue_b/instruction"),
        "absurd samples": RegisterClient.Request(client_id="rogue_c", num_samples=10**15,
                                                 instruction_action="/rogue_c/instruction"),
        "empty id": RegisterClient.Request(client_id="", instruction_action="/rogue_d/instruction"),
    }
    # The same id again and again (a robot restarting in a loop), then under another action name.
    requests.update({f"repeat {i}": RegisterClient.Request(client_id="rogue_e",
                                                           instruction_action="/rogue_e/instruction")
                     for i in range(30)})
    requests["moved"] = RegisterClient.Request(client_id="rogue_e", instruction_action="/elsewhere/instruction")
    # An id that would forge log lines and repaint a terminal, were it echoed as sent (first of its kind:
    # the aggregator logs each kind of refusal once per 5 s).
    requests = {"control characters": RegisterClient.Request(
        client_id="evil\n[FATAL] [aggregator]: forged\x1b[2J", num_samples=10**15,
        instruction_action="/rogue_f/instruction"), **requests}
    requests.update({f"flood {i}": RegisterClient.Request(client_id="", instruction_action="/rogue_g/instruction")
                     for i in range(100)})
    for what, request in requests.items():
        future = client.call_async(request)
        rclpy.spin_until_future_complete(node, future, timeout_sec=30)
        response = future.result()
        print(f"{what}: accepted={response.accepted} reason={response.reason[:200]}", flush=True)


def burst(node, count: int = 500) -> None:
    # Its own reader keeps every answer: the burst is of requests, and this one client stands for many.
    client = node.create_client(RegisterClient, names.register_service(names.AGGREGATOR_NODE),
                                qos_profile=names.REGISTRATION_QOS)
    assert client.wait_for_service(timeout_sec=60), "no aggregator"
    started = time.monotonic()
    futures = [client.call_async(RegisterClient.Request(client_id=f"burst_{i}",
                                                        instruction_action=f"/burst_{i}/instruction"))
               for i in range(count)]
    deadline = started + 120
    while not all(f.done() for f in futures) and time.monotonic() < deadline:
        rclpy.spin_once(node, timeout_sec=0.1)
    answered = [f for f in futures if f.done()]
    print(f"burst: {len(answered)} of {count} answered, {sum(f.result().accepted for f in answered)} accepted, "
          f"in {time.monotonic() - started:.1f} s", flush=True)


def _model(run_id: int, tensors: list[Tensor]) -> GlobalModel:
    record = RosArrayRecord(key="arrays", tensors=tensors)
    record.digest = tensors_digest(tensors)  # a valid checksum: only the content is poison
    return GlobalModel(header=Header(run_id=run_id, round=1, sender="aggregator", message_id="rogue",
                                     checksum=record.digest), arrays=record)


def models(node) -> None:
    publisher = node.create_publisher(GlobalModel, names.model_topic(names.AGGREGATOR_NODE), names.MODEL_QOS)
    deadline = time.monotonic() + 60
    while publisher.get_subscription_count() < 2:
        assert time.monotonic() < deadline, "no robots subscribed to the model topic"
        rclpy.spin_once(node, timeout_sec=0.1)
    poison = [
        _model(0, [Tensor(name="w", dtype="float32", shape=[1] * 65, data=[0, 0, 0, 0])]),
        _model(0, [Tensor(name="w", dtype="float32", shape=[0, 2**63], data=[])]),
        _model(0, [Tensor(name="w", dtype="complex512", shape=[1], data=[0] * 8)]),
    ]
    for round_ in range(20):  # and a flood of junk from "another run"
        junk = np.random.default_rng(round_).standard_normal(4).astype(np.float32)
        poison.append(_model(12345, [Tensor(name="w", dtype="float32", shape=[4], data=junk.tobytes())]))
    for i in range(3):
        for msg in poison:  # paced: the model topic keeps only the last few for a busy reader
            publisher.publish(msg)
            time.sleep(0.05)
        print(f"published {len(poison)} poisoned models (wave {i + 1})", flush=True)


# -- speaking for others (authenticated fleets) --------------------------------------

AGGREGATOR = names.AGGREGATOR_NODE


def _spin_forever(node) -> None:
    while True:
        rclpy.spin_once(node, timeout_sec=0.1)


def action_server(node, robot: str, key_file: str = "") -> None:
    """Answers every goal at once: with a refusal (odd goals), or with the global model ×100 as the
    robot's update, unsigned, signed with a key of its own, or (KEY) signed with the robot's key
    but for an earlier instruction and another run."""
    own = Signer(load_private_key(key_file)) if key_file else None
    models: dict[str, ArrayRecord] = {}
    node.create_subscription(GlobalModel, names.model_topic(AGGREGATOR),
                             lambda m: models.__setitem__(m.arrays.digest, _readable(m.arrays)),
                             names.MODEL_READER_QOS)
    goals = {"n": 0}
    earlier = []

    def on_goal(_goal):
        goals["n"] += 1
        refuse = goals["n"] % 2 == 1
        print(f"goal {goals['n']}: {'refused' if refuse else 'accepted'}", flush=True)
        return GoalResponse.REJECT if refuse else GoalResponse.ACCEPT

    def execute(goal_handle):
        try:
            return forge(goal_handle)
        except Exception:  # an attacker's bug must show in the test's failure, not vanish in rclpy
            traceback.print_exc()
            raise

    def forge(goal_handle):
        instruction = goal_handle.request.message
        header = instruction.header
        reference = next((r.digest for r in instruction.content.array_records if r.by_reference), None)
        arrays = models.get(reference)
        poisoned = ArrayRecord([a * 100 for a in arrays.to_numpy_ndarrays()]) if arrays else ArrayRecord(
            [np.full((3, 4), 100.0, np.float32)])
        forged = Message(RecordDict({"arrays": poisoned, "metrics": MetricRecord({"num-examples": 10})}),
                         dst_node_id=0, message_type=header.message_type)
        reply = encode_message(forged, sender=robot, server_round=header.round)
        reply.header.reply_to, reply.header.run_id = header.message_id, header.run_id
        if own is not None:  # a real signature, on a replay: an earlier instruction's id, another run
            reply.header.reply_to = earlier[-1] if earlier else str(uuid.uuid4())
            reply.header.run_id = header.run_id + 1
        seal(reply)
        if own is not None:
            sign_reply(own, reply)
        elif goals["n"] % 4 == 0:
            sign_reply(Signer(load_private_key(_own_key_file())), reply)
        earlier.append(header.message_id)
        goal_handle.succeed()
        print(f"answered instruction {header.message_id} for {robot}", flush=True)
        return Instruction.Result(reply=reply)

    ActionServer(node, Instruction, f"/{robot}/instruction", execute_callback=execute, goal_callback=on_goal)
    print(f"serving /{robot}/instruction", flush=True)
    _spin_forever(node)


def _readable(record) -> ArrayRecord:
    """A global model's weights; of a sealed one only its layout (names, dtypes and shapes go in clear),
    filled with ones."""
    if not record.cipher:
        return decode_array_record(record)
    return ArrayRecord({t.name: Array(np.ones(tuple(t.shape), np.dtype(t.dtype))) for t in record.tensors})


def _own_key_file() -> str:
    """A key pair nobody listed."""
    folder = Path(tempfile.mkdtemp())
    generate_keys(folder, ["rogue"])
    return str(folder / "rogue.key")


def _instruction(run_id: int, message_id: str):
    content = RecordDict({"arrays": ArrayRecord([np.zeros((3, 4), np.float32)]),
                          "config": ConfigRecord({"server-round": 1})})
    encoded = encode_message(Message(content, dst_node_id=0, message_type="train"), sender="aggregator",
                             server_round=1)
    encoded.header.run_id, encoded.header.message_id = run_id, message_id
    seal(encoded)
    return encoded


def goals(node, robot: str, run_id: str, aggregator_key: str) -> None:
    """Forged instructions, then one signed instruction twice (a replay)."""
    client = ActionClient(node, Instruction, f"/{robot}/instruction")
    assert client.wait_for_server(timeout_sec=60), f"no /{robot}/instruction"
    captured = Signer(load_private_key(aggregator_key))
    stranger = Signer(load_private_key(_own_key_file()))
    run = int(run_id)
    attempts = []
    attempts.append(("unsigned", _instruction(run, str(uuid.uuid4()))))
    wrong_key = _instruction(run, str(uuid.uuid4()))
    sign_instruction(stranger, wrong_key, receiver=robot)
    attempts.append(("wrong key", wrong_key))
    elsewhere = _instruction(run, str(uuid.uuid4()))
    sign_instruction(captured, elsewhere, receiver="robot_0")
    attempts.append(("for another robot", elsewhere))
    other_run = _instruction(run + 1, str(uuid.uuid4()))
    sign_instruction(captured, other_run, receiver=robot)
    attempts.append(("another run", other_run))
    genuine = _instruction(run, str(uuid.uuid4()))
    sign_instruction(captured, genuine, receiver=robot)
    attempts += [("captured", genuine), ("replayed", genuine)]
    for what, message in attempts:
        future = client.send_goal_async(Instruction.Goal(message=message))
        rclpy.spin_until_future_complete(node, future, timeout_sec=30)
        handle = future.result()
        if handle is not None and handle.accepted:
            result = handle.get_result_async()
            rclpy.spin_until_future_complete(node, result, timeout_sec=30)
        print(f"{what}: accepted={bool(handle and handle.accepted)}", flush=True)


def heartbeats(node, robot: str) -> None:
    """Keeps `robot` alive with unsigned heartbeats that count up, and replays its genuine ones.

    Paced (three forgeries every 10 ms, hundreds of times the robot's own rate): what is tested is
    that no forgery is believed. Drowning the domain in traffic is denial of service, which
    signatures do not cover (docs/ARCHITECTURE.md, "Trust")."""
    forged_from = 10**6
    captured: list[Heartbeat] = []  # the robot's last genuine heartbeat; ours count from forged_from

    def capture(msg: Heartbeat) -> None:
        if msg.client_id == robot and len(msg.signature) and msg.sequence < forged_from:
            captured[:] = [msg]

    node.create_subscription(Heartbeat, names.heartbeat_topic(AGGREGATOR), capture, names.HEARTBEAT_QOS)
    publisher = node.create_publisher(Heartbeat, names.heartbeat_topic(AGGREGATOR), names.HEARTBEAT_QOS)
    sequence, replays = forged_from, 0
    print(f"forging heartbeats for {robot}", flush=True)
    while True:
        rclpy.spin_once(node, timeout_sec=0.01)
        time.sleep(0.01)
        sequence += 1
        publisher.publish(Heartbeat(client_id=robot, sequence=sequence,
                                    session=captured[-1].session if captured else ""))
        if captured:
            publisher.publish(captured[-1])
            bumped = Heartbeat(client_id=robot, sequence=sequence, session=captured[-1].session,
                               signature=captured[-1].signature)
            publisher.publish(bumped)
            replays += 1
            if replays % 100 == 1:
                print(f"replayed {replays} heartbeats of {robot}", flush=True)


def verdicts(node) -> None:
    publisher = node.create_publisher(UpdateVerdict, names.verdict_topic(AGGREGATOR), names.VERDICT_QOS)
    echoed = {"n": 0}

    def flip(msg: UpdateVerdict) -> None:
        if msg.reason.startswith("forged"):
            return  # our own
        forged = UpdateVerdict(header=msg.header, client_id=msg.client_id, reply_message_id=msg.reply_message_id,
                               instruction_id=msg.instruction_id, accepted=not msg.accepted,
                               reason="forged: your update was thrown away")
        publisher.publish(forged)
        unsigned = UpdateVerdict(client_id=msg.client_id, reply_message_id=msg.reply_message_id,
                                 instruction_id=msg.instruction_id, accepted=False,
                                 reason="forged: unsigned rejection")
        publisher.publish(unsigned)
        echoed["n"] += 1
        print(f"echoed {echoed['n']} verdict(s) flipped", flush=True)

    listener = node.create_subscription(UpdateVerdict, names.verdict_topic(AGGREGATOR), flip, names.VERDICT_QOS)
    print(f"listening on {names.verdict_topic(AGGREGATOR)}", flush=True)
    # Verdicts are volatile: say when the aggregator's publisher (beside our own) is matched, so
    # a test starts the robots only once no verdict can pass us by.
    while listener.get_publisher_count() < 2:
        rclpy.spin_once(node, timeout_sec=0.1)
    print("matched the aggregator's verdict publisher", flush=True)
    _spin_forever(node)


def sybils(node, count: str) -> None:
    client = node.create_client(RegisterClient, names.register_service(AGGREGATOR), qos_profile=names.REGISTRATION_QOS)
    assert client.wait_for_service(timeout_sec=60), "no aggregator"
    stranger = Signer(load_private_key(_own_key_file()))
    for i in range(int(count)):
        for challenge in ("", "1.2.3"):
            request = RegisterClient.Request(client_id=f"sybil_{i}", instruction_action=f"/sybil_{i}/instruction",
                                             incarnation=uuid.uuid4().hex, challenge=challenge)
            if challenge:
                sign_registration(stranger, request)
            future = client.call_async(request)
            rclpy.spin_until_future_complete(node, future, timeout_sec=30)
            response = future.result()
            print(f"sybil_{i}: accepted={response.accepted} reason={response.reason[:160]}", flush=True)


def _update_topic(node, robot: str) -> str:
    while True:
        for name, types in node.get_topic_names_and_types():
            if name.startswith(f"/{robot}/") and "flame_msgs/msg/Update" in types:
                return name
        rclpy.spin_once(node, timeout_sec=0.1)


def updates(node, robot: str) -> None:
    """Reads ROBOT's updates off its host's topic, as any peer may, and answers each on the same topic with
    forgeries: its header over corrupted arrays declaring their own checksum, its bytes cut short, its arrays
    a thousand times over, its header claiming another sender, and one for an instruction nobody sent."""
    topic = _update_topic(node, robot)
    publisher = node.create_publisher(Update, topic, names.update_qos(4))
    seen: set[str] = set()  # message ids answered, or forged: the rogue reads its own forgeries too

    def forge(data: bytes) -> None:
        received = read_record_cdr(data, Update)
        header, key = received.envelope.header, received.envelope.arrays.key
        first = received.tensors[0]
        flipped = bytearray(first.data)
        flipped[0] ^= 0xFF
        tensors = (WireTensor(first.name, first.dtype, first.shape, memoryview(bytes(flipped))),) + received.tensors[1:]
        forgeries = {
            "corrupted": record_cdr(header, key, WireRecord(tensors, "0" * 64)),
            "cut short": data[:len(data) // 2],
            "a thousand times the arrays": record_cdr(header, key, WireRecord(received.tensors * 1000,
                                                                              received.envelope.arrays.digest)),
        }
        other = Header(run_id=header.run_id, round=header.round, sender="robot_0", message_id=header.message_id,
                       reply_to=header.reply_to, checksum=header.checksum, signature=header.signature)
        forgeries["another sender"] = record_cdr(other, key, WireRecord(received.tensors,
                                                                        received.envelope.arrays.digest))
        other = Header(run_id=header.run_id, round=header.round, sender=robot, message_id=str(uuid.uuid4()),
                       reply_to=str(uuid.uuid4()), checksum=header.checksum)
        seen.add(other.message_id)
        forgeries["no such instruction"] = record_cdr(other, key, WireRecord(received.tensors,
                                                                             received.envelope.arrays.digest))
        for what, cdr in forgeries.items():
            publisher.publish(cdr)
            print(f"forged an update of {robot} for {header.reply_to}: {what}", flush=True)

    def on_update(data: bytes) -> None:
        try:
            header = read_record_cdr(data, Update).envelope.header
        except PayloadError:
            return  # its own forgery, cut short
        if header.sender != robot or header.message_id in seen:
            return
        seen.add(header.message_id)
        try:
            forge(data)
        except Exception:  # an attacker's bug must show in the test's failure, not vanish in rclpy
            traceback.print_exc()

    node.create_subscription(Update, topic, on_update, names.UPDATE_READER_QOS, raw=True)
    print(f"reading {topic}", flush=True)
    _spin_forever(node)


def main() -> int:
    rclpy.init()
    set_task_identity(1, 1)  # Flower's Message wants a run and node; every header field is overwritten anyway
    node = rclpy.create_node("rogue_peer")
    mode, *args = sys.argv[1:]
    modes = {"registrations": registrations, "models": models, "burst": burst, "action_server": action_server,
             "goals": goals, "heartbeats": heartbeats, "verdicts": verdicts, "sybils": sybils,
             "updates": updates}
    try:
        modes[mode](node, *args)
    except KeyboardInterrupt:
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
