"""A peer on an authenticated fleet's DDS domain that tries to speak for others.

    python trust_attacker.py action_server ROBOT [--key FILE]  # a second Instruction server on /ROBOT/instruction
    python trust_attacker.py goals ROBOT RUN_ID AGGREGATOR_KEY  # forged and replayed instructions to ROBOT
    python trust_attacker.py heartbeats ROBOT                  # forged and replayed heartbeats for ROBOT
    python trust_attacker.py verdicts                          # every verdict echoed with its outcome flipped
    python trust_attacker.py sybils N                          # N registrations under ids nobody listed

It prints what it did, one line per attempt; the servers and publishers run until killed.
`--key`/AGGREGATOR_KEY stand for a key the attacker captured a signed message of: with them it
forges messages a real signature covers, but for the wrong instruction, run or robot (replays).
"""

import sys
import time
import traceback
import uuid

import numpy as np
import rclpy
from flwr.app import ArrayRecord, ConfigRecord, Message, MetricRecord, RecordDict
from rclpy.action import ActionClient, ActionServer, GoalResponse

from flame_msgs.action import Instruction
from flame_msgs.msg import GlobalModel, Heartbeat, UpdateVerdict
from flame_msgs.srv import RegisterClient
from flame_transport import names
from flame_transport.codec import decode_array_record, encode_message, seal
from flame_transport.flower_compat import set_task_identity
from flame_transport.trust import Signer, load_private_key, sign_instruction, sign_registration, sign_reply

AGGREGATOR = names.AGGREGATOR_NODE


def _spin_forever(node) -> None:
    while True:
        rclpy.spin_once(node, timeout_sec=0.1)


def action_server(node, robot: str, key_file: str = "") -> None:
    """Answers every goal at once: with a refusal (odd goals), or with the global model ×100 as the
    robot's update, unsigned, signed with a key of its own, or (--key) signed with the robot's key
    but for an earlier instruction and another run."""
    own = Signer(load_private_key(key_file)) if key_file else None
    models: dict[str, ArrayRecord] = {}
    node.create_subscription(GlobalModel, names.model_topic(AGGREGATOR),
                             lambda m: models.__setitem__(m.arrays.sha256, decode_array_record(m.arrays)),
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
        reference = next((r.sha256 for r in instruction.content.array_records if r.by_reference), None)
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


def _own_key_file() -> str:
    """A key pair nobody listed."""
    import tempfile
    from pathlib import Path

    from flame_transport.trust import generate_keys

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
    """Keeps `robot` alive with unsigned heartbeats that count up, and replays its genuine ones."""
    captured: list[Heartbeat] = []
    node.create_subscription(Heartbeat, names.heartbeat_topic(AGGREGATOR),
                             lambda m: captured.append(m) if m.client_id == robot and len(m.signature) else None,
                             names.HEARTBEAT_QOS)
    publisher = node.create_publisher(Heartbeat, names.heartbeat_topic(AGGREGATOR), names.HEARTBEAT_QOS)
    sequence, replays = 10**6, 0
    print(f"forging heartbeats for {robot}", flush=True)
    while True:
        rclpy.spin_once(node, timeout_sec=0.05)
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

    node.create_subscription(UpdateVerdict, names.verdict_topic(AGGREGATOR), flip, names.VERDICT_QOS)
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


def main() -> int:
    rclpy.init()
    set_task_identity(1, 1)  # Flower's Message wants a run and node; every header field is overwritten anyway
    node = rclpy.create_node("trust_attacker")
    mode, *args = sys.argv[1:]
    if mode == "action_server" and "--key" in args:
        args = [args[0], args[args.index("--key") + 1]]
    try:
        {"action_server": action_server, "goals": goals, "heartbeats": heartbeats, "verdicts": verdicts,
         "sybils": sybils}[mode](node, *args)
    except KeyboardInterrupt:
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
