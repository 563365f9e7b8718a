"""A robot process loads what its ClientApp needs and no more: hosting a ClientApp that needs only NumPy
(the toy app, the transport benchmark's), it maps neither torch nor MuJoCo; hosting the BC app, torch."""

from pathlib import Path

import pytest
from fleet import Fleet


def _mapped(pid: int) -> str:
    return Path(f"/proc/{pid}/maps").read_text()


@pytest.mark.parametrize("client_app, loads_torch", [("flame_client.apps.toy:app", False),
                                                     ("flame_client.apps.bc:app", True)])
def test_a_robot_process_maps_torch_only_when_its_client_app_needs_it(fleet: Fleet, client_app, loads_torch):
    robot = fleet.client("robot_0", client_app=client_app, env={"FLAME_DDS_SEGMENT_MB": "16"})
    robot.wait_for_log(f"hosting {client_app}", timeout=60)  # logged once the app is loaded
    maps = _mapped(robot.popen.pid)
    assert ("libtorch" in maps) == loads_torch
    assert "mujoco" not in maps
