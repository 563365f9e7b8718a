"""A robot driver that does not fit the robot contract, for the driver check: its joints have their
own names, it has no camera, and it takes velocity commands of the wrong type."""

import sys

import rclpy
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64

from flame_transport import robot_contract as contract


def main() -> int:
    rclpy.init()
    node = rclpy.create_node("broken_driver")
    joints = node.create_publisher(JointState, contract.JOINT_STATES.name, contract.QOS)
    node.create_subscription(Float64, contract.VELOCITY_COMMAND.name, lambda _msg: None, contract.QOS)
    names = [f"j{k}" for k in range(1, 8)]
    node.create_timer(0.02, lambda: joints.publish(JointState(name=names, position=[0.0] * 7, velocity=[0.0] * 7)))
    try:
        rclpy.spin(node)
    except KeyboardInterrupt:
        pass
    return 0


if __name__ == "__main__":
    sys.exit(main())
