"""insert_onto_square_peg: put a square ring onto the colour-coded target peg (RLBench semantics)."""

from __future__ import annotations

import math

import numpy as np

from flame_transport.panda_spec import JOINT_LIMITS

from ..factors import Factors
from .base import Task, Waypoint, base_to_world, rotate_z, within_reach, world_to_base_xy

BASE = np.array([0.4, 0.1, 0.02])
PEG_X = (-0.125, 0.0, 0.125)
PEG_HALF, PEG_HEIGHT = 0.0125, 0.12
# At scale 1; the opening is 3 cm. Colosseum's object-size factor scales the ring as a whole (all three axes).
RING_OUTER, RING_BAR, RING_HEIGHT = 0.05, 0.01, 0.012
GRASP_HEIGHT = 0.011  # TCP height at which the fingertip pads cover the ring without touching the table
# The held ring's centre (the TCP) comes down level with the peg top before letting go: the peg
# is then already inside the ring, so a few millimetres of error no longer leave it on top.
INSERT_DEPTH = 0.0
# The Panda's top-down reach over the table, measured with the expert's controller (0.30-0.75 m
# from its base): a little inside it for the pegs, more for the ring, which is grasped low and turned.
PEG_REACH, RING_REACH = (0.32, 0.72), (0.35, 0.66)
# The colours a peg can take, with their names: RLBench's `rlbench.const.colors`. As in RLBench's
# insert_onto_square_peg, variation v paints the target peg colour v and the two other pegs two others
# of the list; FLAME's data is variation 0, a red target on one of the three spokes.
PEG_COLOURS = [
    ("red", (1.0, 0.0, 0.0)), ("maroon", (0.5, 0.0, 0.0)), ("lime", (0.0, 1.0, 0.0)), ("green", (0.0, 0.5, 0.0)),
    ("blue", (0.0, 0.0, 1.0)), ("navy", (0.0, 0.0, 0.5)), ("yellow", (1.0, 1.0, 0.0)), ("cyan", (0.0, 1.0, 1.0)),
    ("magenta", (1.0, 0.0, 1.0)), ("silver", (0.75, 0.75, 0.75)), ("gray", (0.5, 0.5, 0.5)),
    ("orange", (1.0, 0.5, 0.0)), ("olive", (0.5, 0.5, 0.0)), ("purple", (0.5, 0.0, 0.5)), ("teal", (0.0, 0.5, 0.5)),
    ("azure", (0.0, 0.5, 1.0)), ("violet", (0.5, 0.0, 1.0)), ("rose", (1.0, 0.0, 0.5)), ("black", (0.0, 0.0, 0.0)),
    ("white", (1.0, 1.0, 1.0)),
]


def _yaw_of(quat) -> float:
    w, x, y, z = quat
    return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def _wrap_quarter(angle: float) -> float:
    """The square ring looks the same every quarter turn: wrap to (-pi/4, pi/4]."""
    return (angle + math.pi / 4) % (math.pi / 2) - math.pi / 4


class InsertOntoSquarePeg(Task):
    name = "insert_onto_square_peg"
    max_steps = 300
    in_view = ("ring_0", "ring_1", "ring_2", "ring_3", "peg_0", "peg_1", "peg_2")
    scale_range = (1.0, 1.5)
    # RLBench's default base_rotation_bounds: any turn about z (insert_onto_square_peg keeps it).
    yaw_range = (-math.pi, math.pi)
    # The grasped ring sticks to the hand, as RLBench (PyRep) attaches a grasped object to the gripper.
    attach_on_grasp = ("ring",)
    # Anywhere on the task workspace (RLBench samples the base over its whole workspace boundary);
    # poses whose pegs or ring area the arm cannot reach are drawn again (base_ok).

    variations = len(PEG_COLOURS)

    def __init__(self):
        self.target_peg = 0
        self.peg_colours = ["gray"] * len(PEG_X)  # colour names, peg by peg (the instruction names the target's)

    def assets_xml(self, factors: Factors) -> str:
        return "".join(f'<material name="peg_colour_{i}" rgba="{r} {g} {b} 1"/>'
                       for i, (_, (r, g, b)) in enumerate(PEG_COLOURS))

    def custom_xml(self, factors: Factors) -> str:
        return (f'<custom><text name="rlbench_variation" data="{factors.variation}: the target peg '
                f'{PEG_COLOURS[factors.variation][0]}"/></custom>')

    def base_xml(self, factors: Factors) -> str:
        pegs = "".join(
            f'<geom name="peg_{i}" type="box" pos="{x} 0 {BASE[2] + PEG_HEIGHT / 2}" '
            f'size="{PEG_HALF} {PEG_HALF} {PEG_HEIGHT / 2}" rgba="0.6 0.6 0.6 1" class="static"/>'
            for i, x in enumerate(PEG_X))
        return (f'<geom name="peg_base" type="box" pos="0 0 {BASE[2] / 2}" '
                f'size="{BASE[0] / 2} {BASE[1] / 2} {BASE[2] / 2}" '
                f'rgba="0.35 0.25 0.15 1" class="static"/>' + pegs)

    def objects_xml(self, factors: Factors) -> str:
        s = factors.object_scale
        outer, bar, h = RING_OUTER * s, RING_BAR * s, RING_HEIGHT * s
        off = outer / 2 - bar / 2
        bars = [(0, off, outer / 2, bar / 2), (0, -off, outer / 2, bar / 2),
                (off, 0, bar / 2, outer / 2 - bar), (-off, 0, bar / 2, outer / 2 - bar)]
        geoms = "".join(f'<geom name="ring_{k}" type="box" pos="{x} {y} 0" size="{sx} {sy} {h / 2}" mass="0.01" '
                        f'material="object" class="object"/>' for k, (x, y, sx, sy) in enumerate(bars))
        return f'<body name="ring" pos="0 0 {h / 2}"><freejoint name="ring_joint"/>{geoms}</body>'

    def base_ok(self, sim) -> bool:
        # RLBench re-draws a placement whose demonstration fails; here: every peg and the middle of
        # the ring's spawn area within reach (the ring itself is drawn again until it is).
        points = [(x, 0.0) for x in PEG_X] + [(0.0, -0.15)]
        reach = [PEG_REACH] * len(PEG_X) + [RING_REACH]
        return all(within_reach(sim.base_pos[:2] + rotate_z(p, sim.base_yaw), r) for p, r in zip(points, reach))

    def place_objects(self, sim, rng: np.random.Generator) -> None:
        self.target_peg = int(rng.integers(0, len(PEG_X)))
        colour = sim.factors.variation
        others = iter(rng.choice([c for c in range(len(PEG_COLOURS)) if c != colour], size=len(PEG_X) - 1,
                                 replace=False))
        for i in range(len(PEG_X)):
            name, rgb = PEG_COLOURS[colour if i == self.target_peg else int(next(others))]
            sim.model.geom(f"peg_{i}").rgba = (*rgb, 1)
            self.peg_colours[i] = name
        # In front of the pegs (towards the robot), far enough that the hand, turned with the
        # ring by up to 45 degrees, clears them, and where the arm reaches the table.
        for _ in range(100):
            local = np.array([rng.uniform(-0.15, 0.15), -rng.uniform(0.11, 0.19)])
            xy = sim.base_pos[:2] + rotate_z(local, sim.base_yaw)
            if within_reach(xy, RING_REACH):
                break
        sim.set_free_pose("ring_joint", [*xy, RING_HEIGHT * sim.factors.object_scale / 2],
                          sim.base_yaw + rng.uniform(-math.pi, math.pi))

    def key_objects(self, sim) -> dict[str, np.ndarray]:
        return {"ring": sim.body_pos("ring"), "target peg": sim.data.geom(f"peg_{self.target_peg}").xpos.copy()}

    def success(self, sim) -> bool:
        ring = sim.body_pos("ring")
        local = world_to_base_xy(sim, ring[:2]) - np.array([PEG_X[self.target_peg], 0.0])
        opening = RING_OUTER * sim.factors.object_scale / 2 - RING_BAR * sim.factors.object_scale
        around = np.all(np.abs(local) < opening - PEG_HALF + 0.003)
        # Down on the peg base (its centre half its height over it), not resting on a peg's top.
        return bool(around and ring[2] < BASE[2] + RING_HEIGHT * sim.factors.object_scale / 2 + 0.01)

    def expert_waypoints(self, sim) -> list:
        ring = sim.body_pos("ring")
        # Pinch the ring by two opposite outer sides (at most 7.5 cm, the hand opens to 8), the
        # hand's long axis along the peg row so that it keeps clear of the 12 cm pegs.
        along_row = sim.base_yaw + math.pi / 2  # top_down(yaw) opens the fingers across yaw
        grip_yaw = along_row + _wrap_quarter(_yaw_of(sim.body_quat("ring")) - along_row)
        peg = np.array(base_to_world(sim, PEG_X[self.target_peg], 0.0, 0.0))
        top = BASE[2] + PEG_HEIGHT

        def over_peg(sim) -> list[Waypoint]:
            # Plan from where the ring sits in the hand now; squeezed, it is square to the fingers.
            tcp, rot = sim.tcp_pose()
            hand_yaw = math.atan2(rot[1, 0], rot[0, 0])
            # The square ring fits the peg every quarter turn: take the smallest turn the wrist allows.
            nearest = hand_yaw + _wrap_quarter(sim.base_yaw + math.pi / 2 - hand_yaw)
            q7 = sim.arm_positions()[6]
            low, high = JOINT_LIMITS[6] + np.array([0.3, -0.3])
            options = sorted((nearest + k * math.pi / 2 for k in (-1, 0, 1)), key=lambda y: abs(y - hand_yaw))
            place_yaw = next((y for y in options if low <= q7 - (y - hand_yaw) <= high), options[0])
            offset = rotate_z((sim.body_pos("ring") - tcp)[:2], place_yaw - hand_yaw)
            target = peg[:2] - offset
            return [Waypoint((*target, top + 0.09), place_yaw, 0.0, tolerance=0.01),
                    Waypoint((*target, top + INSERT_DEPTH), place_yaw, 0.0, tolerance=0.003, max_speed=0.06,
                             settle_steps=4, orientation_tolerance=0.08, give_up_after=60),
                    Waypoint((*target, top + INSERT_DEPTH), place_yaw, 1.0, tolerance=0.01, settle_steps=10),
                    Waypoint((*target, top + 0.12), place_yaw, 1.0, tolerance=0.02)]

        return [
            Waypoint((*ring[:2], top + 0.1), grip_yaw, 1.0, tolerance=0.02),  # over the pegs, not through them
            Waypoint((*ring[:2], 0.08), grip_yaw, 1.0, tolerance=0.005),
            Waypoint((*ring[:2], GRASP_HEIGHT), grip_yaw, 1.0, tolerance=0.003, max_speed=0.1),
            Waypoint((*ring[:2], GRASP_HEIGHT), grip_yaw, 0.0, tolerance=0.01, settle_steps=8),
            Waypoint((*ring[:2], top + 0.09), grip_yaw, 0.0, tolerance=0.015),
            over_peg,
        ]
