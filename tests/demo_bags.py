"""Expert demonstrations for tests, recorded once per test run over ROS 2 (a real sim node and demo
recorder) and shared by every test that asks for the same ones (conftest's `demo_bags`)."""

from __future__ import annotations

from pathlib import Path

from fleet import Fleet

from flame_bringup.processes import resolve_executable, ros_params
from flame_learning import bags

RECORDING_TIMEOUT_S = 240


class DemoBags:
    """One bag root, filled on request: demonstrations of (task, environment) are recorded the first
    time a test asks for them, and topped up when a later test asks for more (the recorder goes on
    after the episodes a folder holds, and the same environment and seed give the same demonstration,
    so every test sees the same first episodes whatever ran before it)."""

    def __init__(self, root: Path):
        self.root = root
        self._recorded: dict[tuple[str, int], int] = {}  # (task, env) -> demonstrations recorded
        self._count = 0

    def root_with(self, task: str, env_ids: list[int], demos: int) -> Path:
        """A bag root holding at least `demos` demonstrations of each of `env_ids` (bags.env_dir's layout)."""
        missing = [e for e in env_ids if self._recorded.get((task, e), 0) < demos]
        if missing:
            self._record(task, missing, demos)
        return self.root

    def env_dir(self, task: str, env_id: int, demos: int) -> Path:
        return bags.env_dir(self.root_with(task, [env_id], demos), task, env_id)

    def _record(self, task: str, env_ids: list[int], demos: int) -> None:
        self._count += 1
        namespace = f"/demo_bags_{self._count}"
        fleet = Fleet(self.root.parent / f"demo_bags_logs_{self._count}")
        try:
            fleet.start("sim", [str(resolve_executable("flame_sim", "sim_node")), "--ros-args",
                                "-r", f"__ns:={namespace}", *ros_params(task=task, env_id=env_ids[0])])
            recorder = fleet.start("recorder", [
                str(resolve_executable("flame_client", "demo_recorder")), "--ros-args", "-r", f"__ns:={namespace}",
                *ros_params(task=task, env_ids=env_ids, demos=demos, bag_root=str(self.root))])
            assert recorder.wait(RECORDING_TIMEOUT_S) == 0, recorder.log[-4000:]
        finally:
            fleet.close()
        self._recorded.update({(task, e): demos for e in env_ids})
