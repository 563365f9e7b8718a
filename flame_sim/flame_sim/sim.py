"""One simulated FLAME environment: the Panda, a task and its variation factors, in MuJoCo.

Actions follow ELSA/FLAME: 7 joint velocities (rad/s) and a gripper command (1 open, 0
closed), applied for one control step (lockstep). Observations: the front RGB image and the
joint positions and velocities (7 arm + 2 finger joints), as the robot contract publishes them.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass

os.environ.setdefault("MUJOCO_GL", "egl")  # headless offscreen rendering; must precede `import mujoco`
# Without a GPU, EGL is Mesa's llvmpipe. Its raster threads cost more to wake than a 64-128 px frame takes
# to draw in the calling thread (1.4 against 2.1 ms at 64 px, the same pixels; ../shared/notes), and
# robots and rollout workers already use every core. A GPU driver ignores it.
os.environ.setdefault("LP_NUM_THREADS", "0")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from flame_transport.panda_spec import CONTROL_DT, FINGER_OPEN, VELOCITY_LIMITS  # noqa: E402

from . import panda  # noqa: E402
from .factors import Factors  # noqa: E402
from .scene import build_mjcf  # noqa: E402
from .tasks.base import Task, yaw_quat  # noqa: E402


class CommandError(ValueError):
    """A command the sim cannot execute (wrong length, NaN, out of range)."""


# The cameras a sim renders: the paper's front view, and the wrist view on the hand (beyond the paper).
FRONT, WRIST = "front", "wrist"
CAMERAS = (FRONT, WRIST)


@dataclass
class Observation:
    image: np.ndarray          # (H, W, 3) uint8, the front camera's
    joint_positions: np.ndarray   # (9,) arm + fingers
    joint_velocities: np.ndarray  # (9,)
    wrist_image: np.ndarray | None = None  # (H, W, 3) uint8, where the sim renders the wrist view


class FlameSim:
    def __init__(self, task: Task, factors: Factors, image_size: int = 128, prefix: str = "panda_",
                 wrist_camera: bool = False):
        """`wrist_camera`: every observation carries the wrist view too (any sim renders it on request)."""
        self.task, self.factors, self.image_size, self.wrist_camera = task, factors, image_size, wrist_camera
        self.names = panda.PandaNames(prefix)
        self.model = mujoco.MjModel.from_xml_string(build_mjcf(task, factors, image_size, self.names))
        self.data = mujoco.MjData(self.model)
        self.substeps = int(round(CONTROL_DT / self.model.opt.timestep))
        joint = lambda n: self.model.joint(n)  # noqa: E731
        self._arm_qpos = np.array([joint(n).qposadr[0] for n in self.names.arm_joints])
        self._arm_dof = np.array([joint(n).dofadr[0] for n in self.names.arm_joints])
        self._finger_qpos = np.array([joint(n).qposadr[0] for n in self.names.finger_joints])
        self._finger_dof = np.array([joint(n).dofadr[0] for n in self.names.finger_joints])
        self._arm_act = np.array([self.model.actuator(f"{n}_velocity").id for n in self.names.arm_joints])
        self._gripper_act = self.model.actuator(f"{prefix}gripper").id
        self._tcp = self.model.site(self.names.tcp_site).id
        self._mocap = self.model.body("task_base").mocapid[0]
        self._attachments = [(self.model.equality(f"attach_{b}").id, self.model.body(b).id)
                             for b in task.attach_on_grasp]
        self._hand = self.model.body(f"{prefix}hand").id
        self._fingers = {self.model.body(f"{prefix}{side}finger").id for side in ("left", "right")}
        self._renderers: dict[int, mujoco.Renderer] = {}
        self.gripper_command = 1.0
        self.steps = 0
        self.base_pos = np.zeros(3)
        self.base_yaw = 0.0

    # -- episode ---------------------------------------------------------------------------
    def reset(self, seed: int) -> Observation:
        """A new episode for the seed; its first observation (rendered)."""
        self.reset_scene(seed)
        return self.observation()

    def reset_scene(self, seed: int) -> None:
        """A new episode for the seed, not rendered: a physics-only copy of the scene (the recorder's
        expert plans in one) never builds a renderer, which costs a GL context and a frame a reset."""
        rng = np.random.default_rng(seed)
        mujoco.mj_resetData(self.model, self.data)
        self.data.eq_active[[eq for eq, _ in self._attachments]] = 0
        self.data.qpos[self._arm_qpos] = panda.HOME
        self.data.act[self.model.actuator_actadr[self._arm_act]] = panda.HOME
        self.data.qpos[self._finger_qpos] = FINGER_OPEN
        self.gripper_command = 1.0
        self.data.ctrl[self._gripper_act] = FINGER_OPEN
        for _ in range(100):  # the seed decides: the same seed, the same draw
            self.base_pos = np.array([rng.uniform(*self.task.workspace_x), rng.uniform(*self.task.workspace_y), 0.0])
            self.base_yaw = float(rng.uniform(*self.task.yaw_range))
            if self.task.base_ok(self):
                break
        self.data.mocap_pos[self._mocap] = self.base_pos
        self.data.mocap_quat[self._mocap] = yaw_quat(self.base_yaw)
        mujoco.mj_forward(self.model, self.data)
        self.task.place_objects(self, rng)
        mujoco.mj_forward(self.model, self.data)
        for _ in range(10):  # let objects settle on the table
            mujoco.mj_step(self.model, self.data)
        self.steps = 0

    def pose_arm(self, arm_positions, gripper: float) -> None:
        """Put the arm at `arm_positions` (7 joint angles) and the fingers open (gripper 1) or closed (0), the
        objects left where they are, without stepping the physics: a scene to render and label, not an episode
        to go on with (the arm may overlap an object)."""
        q = np.asarray(arm_positions, dtype=float)
        if q.shape != (7,) or not np.all(np.isfinite(q)):
            raise CommandError(f"expected 7 finite joint angles, got {q!r}")
        self.data.qpos[self._arm_qpos] = q
        self.data.act[self.model.actuator_actadr[self._arm_act]] = q
        self.gripper_command = 1.0 if gripper >= 0.5 else 0.0
        self.data.qpos[self._finger_qpos] = FINGER_OPEN * self.gripper_command
        self.data.ctrl[self._gripper_act] = FINGER_OPEN * self.gripper_command
        mujoco.mj_forward(self.model, self.data)

    def step(self, joint_velocities, gripper: float) -> None:
        """One control step. Rendering is left to `observation()`: experts and physics-only
        loops need no image, and a frame costs more than the physics."""
        qdot = np.asarray(joint_velocities, dtype=float)
        if qdot.shape != (7,):
            raise CommandError(f"expected 7 joint velocities, got shape {qdot.shape}")
        if not np.all(np.isfinite(qdot)) or not math.isfinite(gripper):
            raise CommandError("command holds NaN or Inf")
        self.data.ctrl[self._arm_act] = np.clip(qdot, -VELOCITY_LIMITS, VELOCITY_LIMITS)
        self.gripper_command = 1.0 if gripper >= 0.5 else 0.0
        self.data.ctrl[self._gripper_act] = FINGER_OPEN * self.gripper_command
        mujoco.mj_step(self.model, self.data, nstep=self.substeps)
        self._update_attachments()
        self.steps += 1

    @property
    def done(self) -> bool:
        return self.steps >= self.task.max_steps or self.success()

    def success(self) -> bool:
        return self.task.success(self)

    def fingers_touching(self, body: int) -> bool:
        """Both fingers in contact with `body`."""
        touching = set()
        for c in self.data.contact[:self.data.ncon]:
            pair = {self.model.geom_bodyid[c.geom1], self.model.geom_bodyid[c.geom2]}
            if body in pair:
                touching |= pair & self._fingers
        return touching == self._fingers

    def _update_attachments(self) -> None:
        for eq, body in self._attachments:
            active = bool(self.data.eq_active[eq])
            if self.gripper_command < 0.5 and not active and self.fingers_touching(body):
                # Hold the body where it is now relative to the hand.
                hand_pos, hand_quat = self.data.xpos[self._hand], self.data.xquat[self._hand]
                inv = np.zeros(4)
                mujoco.mju_negQuat(inv, hand_quat)
                rel_pos, rel_quat = np.zeros(3), np.zeros(4)
                mujoco.mju_rotVecQuat(rel_pos, self.data.xpos[body] - hand_pos, inv)
                mujoco.mju_mulQuat(rel_quat, inv, self.data.xquat[body])
                self.model.eq_data[eq, 3:6], self.model.eq_data[eq, 6:10] = rel_pos, rel_quat
                self.model.eq_data[eq, 10] = 1.0
                self.data.eq_active[eq] = 1
            elif self.gripper_command >= 0.5 and active:
                self.data.eq_active[eq] = 0

    # -- observations ----------------------------------------------------------------------
    def observation(self) -> Observation:
        return Observation(
            image=self.render(),
            joint_positions=np.concatenate([self.data.qpos[self._arm_qpos], self.data.qpos[self._finger_qpos]]),
            joint_velocities=np.concatenate([self.data.qvel[self._arm_dof], self.data.qvel[self._finger_dof]]),
            wrist_image=self.render(WRIST) if self.wrist_camera else None,
        )

    def render(self, camera: str = FRONT, size: int | None = None) -> np.ndarray:
        """The camera's frame at `size` pixels (None: the sim's image size, what the robot publishes);
        `camera` one of CAMERAS or any camera of the model by name."""
        size = size or self.image_size
        camera = self.names.wrist_camera if camera == WRIST else camera
        if size not in self._renderers:
            # The offscreen buffer is sized when a renderer's context is made: grow it for a larger view.
            buffer = self.model.vis.global_
            buffer.offwidth, buffer.offheight = max(buffer.offwidth, size), max(buffer.offheight, size)
            self._renderers[size] = mujoco.Renderer(self.model, size, size)
        renderer = self._renderers[size]
        renderer.update_scene(self.data, camera)
        return renderer.render()

    # -- helpers for tasks and experts -------------------------------------------------------
    def body_pos(self, name: str) -> np.ndarray:
        return self.data.body(name).xpos.copy()

    def body_quat(self, name: str) -> np.ndarray:
        return self.data.body(name).xquat.copy()

    def set_free_pose(self, joint: str, pos, yaw: float) -> None:
        adr = self.model.joint(joint).qposadr[0]
        self.data.qpos[adr:adr + 3] = pos
        self.data.qpos[adr + 3:adr + 7] = yaw_quat(yaw)

    def tcp_pose(self) -> tuple[np.ndarray, np.ndarray]:
        return self.data.site_xpos[self._tcp].copy(), self.data.site_xmat[self._tcp].reshape(3, 3).copy()

    def tcp_jacobian(self) -> np.ndarray:
        jacp, jacr = np.zeros((3, self.model.nv)), np.zeros((3, self.model.nv))
        mujoco.mj_jacSite(self.model, self.data, jacp, jacr, self._tcp)
        return np.vstack([jacp[:, self._arm_dof], jacr[:, self._arm_dof]])

    def arm_positions(self) -> np.ndarray:
        return self.data.qpos[self._arm_qpos].copy()

    def close(self) -> None:
        for renderer in self._renderers.values():
            renderer.close()
        self._renderers.clear()
