"""How demonstrations are recorded does not change what is recorded: pairs of processes share out the
environments (flame_bringup.recording), and a bag holds the same bytes whichever pair recorded it."""

import hashlib

import numpy as np
from rclpy.serialization import deserialize_message, serialize_message

from flame_bringup import recording
from flame_learning import bags
from flame_learning.devices import usable_cores
from flame_transport import robot_contract as contract

TASK = "close_box"
TOPICS = {t.name: t for t in bags.RECORDED_TOPICS}
# Env 0's first demonstration as the close_box expert of revision 2 (gripper kept open) records it: the
# layout of its messages (topics, log times, sizes, the camera's calibration and the success flags, byte for
# byte) and where the arm ends. A change here is a change of the demonstration: the robot's scene, the expert
# or the sim node's messages. The physics' and the camera's numbers are compared with a tolerance, not by
# their bytes, because they are the host's as much as ours: on the machines this project moved to, the
# whole demonstration's digest changed with the code unchanged (an AVX-512 Xeon on 2026-12-23 changed the
# pixels, Mesa's llvmpipe drawing them; an AMD EPYC the same day changed the joint states' last bits too).
# That everything is the same byte for byte wherever on one machine it is recorded, the pairs' comparison checks.
ENV_0_FIRST_DEMO_LAYOUT = "28c9b69e72d5001f"
# The last joint state's positions: the arm's 7 joints (rad) and the 2 fingers (m).
ENV_0_FINAL_ARM = [-0.3497, -0.3327, 0.3340, -2.4549, 0.1541, 2.2164, 2.0637, 0.0396, 0.0394]


def test_environments_are_shared_out_by_the_work_left_and_never_split():
    wanted = {e: 10 for e in range(8)} | {e: 2 for e in range(400, 415)}
    jobs = recording.share_out(wanted, pairs=4)
    assert len(jobs) == 4 and sorted(e for j in jobs for e in j.demos) == sorted(wanted)
    work = [sum(j.demos.values()) for j in jobs]
    assert work == sorted(work, reverse=True) and max(work) - min(work) <= 2  # heaviest first, even
    assert all(sum(1 for e in j.demos if e < 8) == 2 for j in jobs)  # the long ones spread first
    assert len({j.namespace for j in jobs}) == 4
    # What is there already counts as done, but a job asks its recorder for the whole number wanted.
    jobs = recording.share_out({0: 10, 1: 10, 2: 10}, pairs=2, recorded={0: 9, 1: 10})
    assert [j.demos for j in jobs] == [{2: 10}, {0: 10}]
    assert recording.share_out({0: 3}, pairs=2, recorded={0: 3}) == []
    assert len(recording.share_out({0: 1, 1: 1}, pairs=8)) == 2  # no pair without an environment
    jobs = recording.share_out({e: 1 for e in range(60)}, pairs=2, envs_per_recorder=25)
    assert len(jobs) == 3 and max(len(j.demos) for j in jobs) <= 25


def test_recording_scales_with_the_cores_this_process_may_use():
    assert recording.default_pairs() == recording.PAIRS_PER_CORE * usable_cores() >= 1


def test_a_command_serializes_to_the_same_bytes_wherever_it_is_serialized():
    velocity, gripper = contract.command_messages([0.1, -0.2, 0.3, 0.0, 1.5, -1e-9, 2.0], 0.0)
    for topic, msg in ((contract.VELOCITY_COMMAND, velocity), (contract.GRIPPER_COMMAND, gripper)):
        cdr = bags.canonical_cdr(topic, serialize_message(msg))
        assert deserialize_message(cdr, topic.msg_type) == msg
        assert bags.canonical_cdr(topic, cdr) == cdr
    velocity_cdr = bags.canonical_cdr(contract.VELOCITY_COMMAND, serialize_message(velocity))
    assert velocity_cdr[16:20] == bytes(4)  # the padding before the float64s, uninitialised by rclpy


def _demonstrations(root, env_ids) -> dict[str, list[bags.RecordedMessage]]:
    return {f"env_{e}/{bag.name}": bags.recorded_messages(bag)
            for e in env_ids for bag in bags.list_bags(bags.env_dir(root, TASK, e)).complete}


def _layout_digest(messages: list[bags.RecordedMessage]) -> str:
    """Over the topics, log times and sizes of every message, and the bytes of those that hold no physics
    (the camera's calibration, the success flags)."""
    h = hashlib.sha256()
    for m in messages:
        h.update(repr((m.topic, m.log_time, len(m.data))).encode())
        if m.topic in (contract.CAMERA_INFO.name, contract.TASK_SUCCESS.name):
            h.update(m.data)
    return h.hexdigest()[:16]


def _final_arm(messages: list[bags.RecordedMessage]) -> list[float]:
    last = [m for m in messages if m.topic == contract.JOINT_STATES.name][-1]
    return list(deserialize_message(last.data, contract.JOINT_STATES.msg_type).position)


def test_one_pair_or_two_in_parallel_record_the_same_bytes(fleet, tmp_path):
    """Env 0 (2 demonstrations) and env 401 (1) recorded by one pair one after the other, and by two
    pairs at once in other namespaces: every bag's messages are the same, byte for byte."""
    wanted = {0: 2, 401: 1}
    one, two = tmp_path / "one_pair", tmp_path / "two_pairs"
    recording.run_pairs(TASK, [recording.RecorderJob("/solo", wanted)], one, tmp_path / "logs_one", fleet.env, 1)
    recording.run_pairs(TASK, recording.share_out(wanted, pairs=2), two, tmp_path / "logs_two", fleet.env, 2)
    first, second = _demonstrations(one, wanted), _demonstrations(two, wanted)
    assert list(first) == ["env_0/episode_000", "env_0/episode_001", "env_401/episode_000"]
    assert list(second) == list(first)
    for name in first:
        assert first[name] == second[name], f"{name}: the messages differ between one pair and two"
    assert bags.read_description(one / TASK / "env_0" / "episode_000")["namespace"] == "/solo"
    demo = first["env_0/episode_000"]
    assert _layout_digest(demo) == ENV_0_FIRST_DEMO_LAYOUT, "env 0's first demonstration changed its messages"
    np.testing.assert_allclose(_final_arm(demo), ENV_0_FINAL_ARM, atol=1e-3,
                               err_msg="env 0's first demonstration ends elsewhere")


def test_a_recorder_refuses_demonstration_counts_that_do_not_fit_its_environments(fleet):
    from flame_bringup.processes import resolve_executable, ros_params

    exe = str(resolve_executable("flame_client", "demo_recorder"))
    short = fleet.start("short", [exe, "--ros-args", *ros_params(task=TASK, env_ids=[0, 1], env_demos=[2])])
    twice = fleet.start("twice", [exe, "--ros-args", *ros_params(task=TASK, env_ids=[3, 3])])
    assert short.wait(60) == 2 and twice.wait(60) == 2
    assert "env_demos must give a number of at least 1 for each of the 2 env_ids, got [2]" in short.log
    assert "env_ids names an environment twice: [3, 3]" in twice.log
