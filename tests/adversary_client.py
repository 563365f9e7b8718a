"""A robot client that tampers with its replies after sealing them, as an attacker or a
broken link would. Parameter `tamper`: checksum | stale_round | sender | long_sender."""

import sys

from flame_client.robot_client import RobotClientNode
from flame_transport.codec import seal
from flame_transport.node_runner import run_node
from flame_transport.parameters import ParameterSpec


class TamperingClient(RobotClientNode):
    EXTRA_PARAMETERS = [ParameterSpec("tamper", "checksum", "how replies are tampered with: checksum, "
                                      "stale_round, sender or long_sender")]

    def __init__(self):
        super().__init__()
        self.tamper = self.get_parameter("tamper").value

    def finalize_reply(self, reply):
        if self.tamper == "checksum":
            if not reply.content.array_records:
                return reply  # evaluate replies carry no weights to corrupt
            # Flip one weight byte, keep the declared checksums: corruption in transit.
            tensor = reply.content.array_records[0].tensors[0]
            tensor.data[0] ^= 0xFF
        elif self.tamper == "stale_round":
            reply.header.round -= 1  # an honest but stale update, properly sealed
            seal(reply)
        elif self.tamper == "sender":
            reply.header.sender = "intruder"
            seal(reply)
        elif self.tamper == "long_sender":
            reply.header.sender = "x" * 100_000
            seal(reply)
        return reply


if __name__ == "__main__":
    sys.exit(run_node("robot_client", TamperingClient, parameters=TamperingClient.parameter_specs()))
