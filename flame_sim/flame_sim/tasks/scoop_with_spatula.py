"""scoop_with_spatula: slide a spatula's blade under a 2 cm cube and lift it (RLBench semantics)."""

from __future__ import annotations

import math

import numpy as np

from ..factors import Factors
from .base import Task, Waypoint, rotate_z, within_reach

# Sizes at scale 1. Colosseum's object-size factor scales the spatula model as a whole: so do the
# blade's length and width, the riser and the handle (length and thickness). Only the blade's 2 mm
# sheet keeps its thickness (invisible at 128 px): from 2.2 mm on the blade pushed the cube off
# instead of slipping under it (6 of 100 expert episodes failed).
BLADE = np.array([0.12, 0.13, 0.002])
# A bevelled front edge, a ramp from the blade's top down to just below the table top. It
# does not collide with the table (the blade carries the spatula), so it slips under the cube.
LIP_LENGTH, LIP_DIP, LIP_THICKNESS = 0.02, 0.0015, 0.001
# The ramp's slope, about 10 degrees (the cube rides up to ~12).
LIP_SLOPE = (BLADE[2] + LIP_DIP) / LIP_LENGTH
# The handle rises from the blade's back edge, then runs level where the hand grips it.
RISER_LENGTH, RISER_PITCH, GRIP_LENGTH, HANDLE_RADIUS = 0.07, math.radians(35), 0.09, 0.007
GRASP_ALONG_GRIP = 0.045
# The blade slides flat (the cube rides a slope of up to ~12 degrees but is pushed along a
# steeper one), then tips nose up (negative pitch) while lifting, cradling the cube against the riser.
LIFT_PITCH = math.radians(-8)
LIFT_CLEARANCE = 0.015
PRESS = 0.02
SLIDE_PAST = 0.025
CUBE_HALF = 0.01
CUBE_GAP = 0.06  # between the blade's front edge and the cube
LIFT = 0.125
LIFTED = 0.105  # success: the cube's underside about 11 cm above the table


class ScoopWithSpatula(Task):
    name = "scoop_with_spatula"
    max_steps = 300
    in_view = ("cube", "blade", "handle")
    scale_range = (0.75, 1.25)
    # RLBench's default base_rotation_bounds: any turn about z (scoop_with_spatula keeps it).
    yaw_range = (-math.pi, math.pi)
    attach_on_grasp = ("spatula",)

    def base_xml(self, factors: Factors) -> str:
        return ""

    def _blade(self, factors: Factors) -> np.ndarray:
        return BLADE * np.array([factors.object_scale, factors.object_scale, 1.0])

    def _lip_length(self, factors: Factors) -> float:
        return (self._blade(factors)[2] + LIP_DIP) / LIP_SLOPE

    def _handle(self, factors: Factors) -> tuple[float, float, float]:
        """Riser length, grip length and handle radius at this size."""
        s = factors.object_scale
        return RISER_LENGTH * s, GRIP_LENGTH * s, HANDLE_RADIUS * s

    def objects_xml(self, factors: Factors) -> str:
        blade = self._blade(factors)
        riser_length, grip_length, radius = self._handle(factors)
        hx, hy, hz = blade / 2
        # The blade's front (scooping) edge faces -y; the handle rises from its back edge towards +y.
        drop = 2 * hz + LIP_DIP
        lip_length = self._lip_length(factors)
        pitch = math.atan2(drop, lip_length)
        ramp = math.hypot(drop, lip_length)
        # Centre of the ramp's top face, then half its thickness under it; relative to the blade centre.
        lip_y = -hy - lip_length / 2 + LIP_THICKNESS / 2 * math.sin(pitch)
        lip_z = hz - drop / 2 - LIP_THICKNESS / 2 * math.cos(pitch)
        # The riser's capsule starts with its underside level with the blade's, so the blade lies flat.
        riser_start = np.array([0.0, hy, radius - hz])
        riser_end = riser_start + riser_length * np.array([0.0, math.cos(RISER_PITCH), math.sin(RISER_PITCH)])
        grip_end = riser_end + np.array([0.0, grip_length, 0.0])
        lip_quat = f"{math.cos(pitch / 2)} {math.sin(pitch / 2)} 0 0"
        return (
            f'<body name="spatula" pos="0 0 {hz}"><freejoint name="spatula_joint"/>'
            f'<geom name="blade" type="box" size="{hx} {hy} {hz}" mass="0.04" material="object" class="object" '
            f'friction="0.3 0.01 0.001"/>'
            f'<geom name="lip" type="box" pos="0 {lip_y} {lip_z}" quat="{lip_quat}" '
            f'size="{hx} {ramp / 2} {LIP_THICKNESS / 2}" mass="0.005" material="object" class="object" '
            f'contype="4" conaffinity="4" friction="0.05 0.01 0.001"/>'
            f'<geom name="riser" type="capsule" fromto="0 {hy} {riser_start[2]} 0 {riser_end[1]} {riser_end[2]}" '
            f'size="{radius}" mass="0.01" rgba="0.15 0.15 0.15 1" class="object"/>'
            f'<geom name="handle" type="capsule" '
            f'fromto="0 {riser_end[1]} {riser_end[2]} 0 {grip_end[1]} {grip_end[2]}" '
            f'size="{radius}" mass="0.015" rgba="0.15 0.15 0.15 1" class="object"/>'
            "</body>"
            f'<body name="cube" pos="0 0 {CUBE_HALF}"><freejoint name="cube_joint"/>'
            f'<geom name="cube" type="box" size="{CUBE_HALF} {CUBE_HALF} {CUBE_HALF}" mass="0.02" '
            f'rgba="0.9 0.75 0.1 1" class="object" conaffinity="7" friction="0.05 0.01 0.001"/></body>')

    def contact_xml(self, factors: Factors) -> str:
        # A smooth blade on the table: the held spatula slides rather than dragging and tipping.
        return '<pair geom1="blade" geom2="table" condim="3" friction="0.1 0.1 0.005 0.0001 0.0001"/>'

    def _grasp_along(self, factors: Factors) -> float:
        """Distance from the blade's centre, along the spatula, to where the hand grips the handle."""
        riser_length = self._handle(factors)[0]
        return (self._blade(factors)[1] / 2 + riser_length * math.cos(RISER_PITCH)
                + GRASP_ALONG_GRIP * factors.object_scale)

    def base_ok(self, sim) -> bool:
        blade = self._blade(sim.factors)
        grasp = sim.base_pos[:2] + rotate_z([0.0, self._grasp_along(sim.factors)], sim.base_yaw)
        cube = sim.base_pos[:2] + rotate_z([0.0, -blade[1] / 2 - self._lip_length(sim.factors) - CUBE_GAP],
                                             sim.base_yaw)
        # The handle is gripped low and pulled back: keep it well inside the arm's reach.
        return within_reach(grasp, (0.40, 0.64)) and within_reach(cube)

    def place_objects(self, sim, rng: np.random.Generator) -> None:
        blade = self._blade(sim.factors)
        sim.set_free_pose("spatula_joint", [*sim.base_pos[:2], blade[2] / 2], sim.base_yaw)
        cube_local = np.array([rng.uniform(-0.02, 0.02), -blade[1] / 2 - self._lip_length(sim.factors) - CUBE_GAP
                               - CUBE_HALF])
        sim.set_free_pose("cube_joint", [*(sim.base_pos[:2] + rotate_z(cube_local, sim.base_yaw)), CUBE_HALF],
                          sim.base_yaw + rng.uniform(-0.3, 0.3))

    def _held(self, sim) -> bool:
        return sim.fingers_touching(sim.model.body("spatula").id)

    def key_objects(self, sim) -> dict[str, np.ndarray]:
        return {"handle": sim.data.geom("handle").xpos.copy(), "blade": sim.data.geom("blade").xpos.copy()}

    def success(self, sim) -> bool:
        return bool(sim.body_pos("cube")[2] - CUBE_HALF >= LIFTED and self._held(sim))

    def expert_waypoints(self, sim) -> list:
        blade = self._blade(sim.factors)
        along = self._grasp_along(sim.factors)
        riser_length, _, radius = self._handle(sim.factors)
        height = radius + riser_length * math.sin(RISER_PITCH)
        spatula = sim.body_pos("spatula")
        grasp = spatula[:2] + rotate_z([0.0, along], sim.base_yaw)
        yaw = sim.base_yaw + math.pi / 2  # fingers close across the handle

        def scoop(sim) -> list[Waypoint]:
            # Held, the spatula moves with the hand: plan the hand from where the spatula must go.
            tcp, tcp_rot = sim.tcp_pose()
            s_pos, s_rot = sim.body_pos("spatula"), quat_to_matrix(sim.body_quat("spatula"))
            hand_in_spatula = (s_rot.T @ (tcp - s_pos), s_rot.T @ tcp_rot)
            forward = rotate_z([0.0, 1.0, 0.0], sim.base_yaw)
            cube = sim.body_pos("cube")
            # To put the cube a little behind mid-blade: the lip pushes it ahead a few cm before it
            # slips on, the more so when the blade is pushed away from the robot.
            slide = float(np.dot(cube[:2] - s_pos[:2], forward[:2])) - SLIDE_PAST

            def hand_for(shift: float, pitch: float, centre_height: float, tolerance: float = 0.006) -> Waypoint:
                rot = rotation_z(sim.base_yaw) @ rotation_x(pitch)
                pos = s_pos + shift * forward
                pos[2] = centre_height
                hand_pos, hand_rot = pos + rot @ hand_in_spatula[0], rot @ hand_in_spatula[1]
                return Waypoint(tuple(hand_pos), 0.0, 0.0, tolerance=tolerance, max_speed=0.08,
                                orientation_tolerance=0.05, rotation=tuple(map(tuple, hand_rot)))

            resting = blade[2] / 2  # blade centre height when it lies flat on the table
            pressed = resting - PRESS  # aim a little into the table: the blade then stays on it
            # The table stops the blade short of a pressed target: count that as arrived.
            return [hand_for(0.0, 0.0, pressed, PRESS + 0.003), hand_for(slide, 0.0, pressed, PRESS + 0.003),
                    hand_for(slide, LIFT_PITCH, resting + LIFT_CLEARANCE), hand_for(slide, LIFT_PITCH, resting + LIFT)]

        return [
            Waypoint((*grasp, height + 0.12), yaw, 1.0, tolerance=0.01),
            Waypoint((*grasp, height), yaw, 1.0, tolerance=0.003, max_speed=0.1),
            Waypoint((*grasp, height), yaw, 0.0, tolerance=0.01, settle_steps=8, give_up_after=20),
            scoop,
        ]


def rotation_x(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rotation_z(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def quat_to_matrix(quat) -> np.ndarray:
    w, x, y, z = quat
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])
