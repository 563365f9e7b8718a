"""The aggregator's instruction clients when two action servers answer for one robot, over a real DDS
domain and under the EventsExecutor they spin on: every goal still gets its one answer and result, the
second answer is dropped, and no answer can take the process down (an exception out of an action
client's `execute` under rclpy's EventsExecutor is a segmentation fault, so the scenario runs in a
process of its own: this file, run as a script)."""

import subprocess
import sys
import threading

import rclpy
from rclpy.action import ActionServer, GoalResponse
from rclpy.executors import SingleThreadedExecutor

from flame_msgs.action import Instruction
from flame_server.instruction_clients import InstructionClients

ACTION = "/robot_1/instruction"
GOALS = 300
BURST = 4  # two answers to each: within the depth (10) of the clients' response readers


def test_two_servers_accepting_every_goal_leave_each_goal_one_answer(fleet):
    done = subprocess.run([sys.executable, __file__, fleet.env["ROS_DOMAIN_ID"]], capture_output=True, text=True,
                          timeout=240, env=fleet.env)
    log = done.stdout + done.stderr
    assert done.returncode == 0, log[-4000:]
    assert f"{GOALS} goals, {GOALS} results" in done.stdout, log[-4000:]
    assert "the goal was answered already" in log, "the second server's answers never came in the way: " + log[-2000:]
    assert "Two goals were accepted" not in log and "could not be filed" not in log, log[-4000:]


def test_an_answer_that_cannot_be_filed_is_logged_and_the_client_goes_on(fleet, capfd):
    context = rclpy.Context()
    rclpy.init(context=context, domain_id=int(fleet.env["ROS_DOMAIN_ID"]))
    owner = rclpy.create_node("clients_test", context=context)
    clients = InstructionClients(owner, judge_goal=lambda _response: "", judge_result=lambda _goal, _response: "")
    try:
        client = clients.client(ACTION)
        garbled = client.execute({"status": "not a GoalStatusArray"})  # rclpy's own code fails on it
        try:
            garbled.send(None)
        except StopIteration:
            pass
        assert f"answers on {ACTION} could not be filed: AttributeError" in capfd.readouterr().err
    finally:
        clients.close()
        owner.destroy_node()
        rclpy.shutdown(context=context)


def two_servers_and_the_clients(domain_id: int) -> int:
    """Send GOALS goals in bursts to ACTION, served twice; say how many were answered."""
    rclpy.init(domain_id=domain_id)
    servers = [rclpy.create_node(f"server_{i}") for i in range(2)]
    for node in servers:
        ActionServer(node, Instruction, ACTION, execute_callback=lambda handle: (handle.succeed(),
                                                                                  Instruction.Result())[1],
                     goal_callback=lambda _goal: GoalResponse.ACCEPT)
    executor = SingleThreadedExecutor()
    for node in servers:
        executor.add_node(node)
    serving = threading.Thread(target=executor.spin, daemon=True)
    serving.start()

    owner = rclpy.create_node("aggregator")
    clients = InstructionClients(owner, judge_goal=lambda _response: "", judge_result=lambda _goal, _response: "")
    answered = threading.Semaphore(0)

    def send():
        client = clients.client(ACTION)
        if not client.server_is_ready():
            clients.retry_later(send)
            return
        # in bursts, so that both servers' answers to several goals queue up behind one another
        for _ in range(BURST):
            client.send_goal_async(Instruction.Goal()).add_done_callback(
                lambda goal: goal.result().get_result_async().add_done_callback(lambda _result: answered.release()))

    results = 0
    for _ in range(GOALS // BURST):
        clients.call_soon(send)
        results += sum(answered.acquire(timeout=20) for _ in range(BURST))
    print(f"{GOALS} goals, {results} results", flush=True)
    clients.close()
    # Stopped and joined before the nodes go: nodes destroyed under a waiting executor abort the
    # process at exit ("terminate called without an active exception"), failing a run that passed.
    executor.shutdown()
    serving.join(timeout=10)
    for node in (*servers, owner):
        node.destroy_node()
    rclpy.shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(two_servers_and_the_clients(int(sys.argv[1])))
