"""Where a scoop_with_spatula policy closes the gripper, against the expert in the same episodes.

For each environment, the first episode of the online evaluation (same seed): the step at which the
gripper is first commanded closed, whether the spatula got attached (both fingers on it while closed),
how close the hand's centre came to the handle, and how high the cube went. The expert's row is the
same episode driven by the expert that recorded the demonstrations.

    ./flame exec python docs/results/beyond_paper/grasp_probe.py RUN_DIR/round_008.pt 400 401 402 403 404
"""

from __future__ import annotations

import sys

import numpy as np

from flame_learning.checkpoints import load_policy
from flame_learning.controller import PolicyController
from flame_sim.envs import make_env, rollout_seed
from flame_sim.expert import WaypointExpert
from flame_sim.sim import FlameSim
from flame_sim.tasks import make_task

TASK = "scoop_with_spatula"


def probe(sim: FlameSim, act) -> dict:
    handle, attachment = sim.model.geom("handle").id, sim.model.equality("attach_spatula").id
    first_close, attached, nearest, cube_top = None, None, np.inf, 0.0
    while not sim.done:
        velocity, gripper = act()
        if velocity is None:
            break
        sim.step(velocity, gripper)
        if gripper < 0.5 and first_close is None:
            first_close = sim.steps
        if attached is None and sim.data.eq_active[attachment]:
            attached = sim.steps
        nearest = min(nearest, float(np.linalg.norm(sim.tcp_pose()[0] - sim.data.geom_xpos[handle])))
        cube_top = max(cube_top, float(sim.body_pos("cube")[2]))
    return {"success": sim.success(), "steps": sim.steps, "first close": first_close, "attached": attached,
            "nearest to handle cm": round(100 * nearest, 1), "cube height cm": round(100 * cube_top, 1)}


def drive(env_id: int, episode: int, controller: PolicyController | None) -> dict:
    """`probe` of an evaluation episode of the environment, driven by the policy's controller or, with
    None, by the expert."""
    spec = make_env(TASK, env_id)
    sim = FlameSim(make_task(TASK), spec.factors)
    sim.reset(rollout_seed(spec.seed, episode))
    if controller is not None:
        controller.reset()
        act = lambda: controller.act(sim.render(), sim.arm_positions())  # noqa: E731
    else:
        expert = WaypointExpert(sim, sim.task.expert_waypoints(sim))
        act = lambda: (None, None) if expert.finished else expert.act()  # noqa: E731
    try:
        return probe(sim, act)
    finally:
        sim.close()


def main(checkpoint: str, envs: list[int]) -> None:
    controller = PolicyController(load_policy(checkpoint))
    print("| env | driver | success | steps | first close | attached at | nearest to handle (cm) | cube height (cm) |")
    print("|---|---|---|---|---|---|---|---|")
    for env_id in envs:
        for driver, chosen in (("policy", controller), ("expert", None)):
            row = drive(env_id, 0, chosen)
            print(f"| {env_id} | {driver} | " + " | ".join(str(v) for v in row.values()) + " |", flush=True)


if __name__ == "__main__":
    main(sys.argv[1], [int(e) for e in sys.argv[2:]] or [400, 401, 402, 403, 404])
