"""The robot's facts come from the robot contract's side (flame_transport.panda_spec), not the simulator:
what runs on a real robot (the policy, the policy node, the driver check) loads no flame_sim module."""

import subprocess
import sys

import pytest

ON_A_REAL_ROBOT = ["flame_learning.policy", "flame_learning.normalization", "flame_client.policy_node",
                   "flame_bringup.check_robot"]


@pytest.mark.parametrize("module", ON_A_REAL_ROBOT)
def test_loads_no_simulator_module(module):
    # A fresh interpreter: this one has the simulator loaded by other tests already.
    script = f"import sys, {module}; print(' '.join(m for m in sys.modules if m.split('.')[0] == 'flame_sim'))"
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert result.stdout.split() == [], f"importing {module} loads {result.stdout.strip()}"
