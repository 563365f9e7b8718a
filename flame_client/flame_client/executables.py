"""The package's executables (setup.py's console scripts): light to import, so that a stop during
a node's start-up is quiet (flame_transport.executable)."""

from flame_transport.executable import start


def robot_client() -> int:
    return start("flame_client.robot_client")


def fleet() -> int:
    return start("flame_client.fleet")


def demo_recorder() -> int:
    return start("flame_client.recorder")


def bag_player() -> int:
    return start("flame_client.bag_player")


def policy_node() -> int:
    return start("flame_client.policy_node")
