"""Assembles the MJCF of one environment: table, lights, camera, Panda and the task's objects."""

from __future__ import annotations

import hashlib
import math
import re

import numpy as np

from . import panda
from .factors import Factors
from .textures import texture

ROBOT_BASE = (-0.55, 0.0, 0.0)
TABLE_HALF = (0.75, 0.6, 0.02)
# The front camera faces the robot across the table and frames the whole workspace, as RLBench's
# `front` camera does: aimed at the table just before the robot, every task's objects begin every
# episode inside the frame (`./flame views`); aimed higher, at the arm, half of slide_block's did not.
CAMERA_POS = np.array([0.9, 0.0, 0.95])
CAMERA_TARGET = np.array([-0.2, 0.0, 0.0])
# The scene's lights, each lit with the environment's light colour as its diffuse and specular, as
# Colosseum's light_color variation sets both on every light of RLBench's scene (DefaultLightA, B, D).
LIGHTS = (("key", (0.3, -0.6, 2.0), (-0.1, 0.3, -1.0)),
          ("fill", (0.3, 0.8, 1.6), (0.0, -0.4, -1.0)),
          ("front", (1.0, 0.0, 1.6), (-0.6, 0.0, -1.0)))
# Fixed ambient light, as CoppeliaSim's scene ambient, which no variation changes: all the scene
# keeps when a light colour is drawn near black (the headlight adds no diffuse or specular).
AMBIENT = 0.3


def _fmt(values) -> str:
    return " ".join(f"{float(v):.6g}" for v in values)


def camera_xyaxes(offset, rotation) -> tuple[str, str]:
    """Position and xyaxes of the front camera after the environment's pose perturbation."""
    pos = CAMERA_POS + np.asarray(offset)
    forward = CAMERA_TARGET - CAMERA_POS
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, [0, 0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    rx, ry, rz = rotation
    rot = _rotation(rx, ry, rz)
    # Camera frame: x right, y up, looking along -z.
    frame = rot @ np.stack([right, up, -forward], axis=1)
    return _fmt(pos), _fmt(np.concatenate([frame[:, 0], frame[:, 1]]))


def _rotation(rx, ry, rz) -> np.ndarray:
    cx, sx, cy, sy, cz, sz = math.cos(rx), math.sin(rx), math.cos(ry), math.sin(ry), math.cos(rz), math.sin(rz)
    x = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    y = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    z = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return z @ y @ x


def build_mjcf(task, factors: Factors, image_size: int, names: panda.PandaNames, wrist_camera: bool = True) -> str:
    if not (isinstance(factors.variation, int) and 0 <= factors.variation < task.variations):
        raise ValueError(f"{task.name} has {task.variations} variation(s), 0..{task.variations - 1}: "
                         f"got variation {factors.variation!r}")
    appearance = panda.look()
    arm, actuators = panda.mjcf(names, base_pos=ROBOT_BASE, appearance=appearance, wrist_camera=wrist_camera)
    background, table_tex, object_tex = (texture(i) for i in
                                         (factors.background_texture, factors.table_texture, factors.object_texture))
    cam_pos, cam_axes = camera_xyaxes(factors.camera_offset, factors.camera_rotation)
    light = _fmt(factors.light_color)
    lights = "".join(f'<light name="{name}" pos="{_fmt(pos)}" dir="{_fmt(direction)}" diffuse="{light}" '
                     f'specular="{light}" castshadow="false"/>' for name, pos, direction in LIGHTS)
    table_rgba, object_rgba = f"{_fmt(factors.table_color)} 1", f"{_fmt(factors.object_color)} 1"
    return f"""
<mujoco model="flame_{task.name}">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.002" cone="elliptic" impratio="10" integrator="implicitfast"/>
  <visual>
    <quality shadowsize="0" offsamples="0" numslices="12" numstacks="6" numquads="1"/>
    <global offwidth="{image_size}" offheight="{image_size}" fovy="55"/>
    <headlight ambient="{_fmt([AMBIENT] * 3)}" diffuse="0 0 0" specular="0 0 0"/>
  </visual>
  <default>{panda.mjcf_defaults(appearance)}
    <default class="object"><geom contype="1" conaffinity="3" group="2" friction="0.8 0.01 0.001" condim="4"/></default>
    <default class="static"><geom contype="1" conaffinity="3" group="2" friction="0.8 0.01 0.001"/></default>
    <default class="marker"><geom contype="0" conaffinity="0" group="2"/></default>
  </default>
  <asset>
    {background.mjcf("background_tex")}
    {table_tex.mjcf("table_tex")}
    {object_tex.mjcf("object_tex")}
    <material name="background" texture="background_tex" texrepeat="{background.repeat * 2} {background.repeat * 2}"/>
    <material name="table" texture="table_tex" texrepeat="{table_tex.repeat} {table_tex.repeat}" rgba="{table_rgba}"/>
    <material name="object" texture="object_tex" texrepeat="1 1" texuniform="true" rgba="{object_rgba}"/>
    {task.assets_xml(factors)}
    {panda.mjcf_assets(appearance)}
  </asset>
  <worldbody>
    {lights}
    <geom name="floor" type="plane" pos="0 0 -0.76" size="4 4 0.1" material="background" class="marker"/>
    <geom name="backdrop" type="box" pos="-1.6 0 0.5" size="0.01 3 1.5" material="background" class="marker"/>
    <geom name="table" type="box" pos="0 0 {-TABLE_HALF[2]}" size="{_fmt(TABLE_HALF)}" material="table" class="static"/>
    <camera name="front" pos="{cam_pos}" xyaxes="{cam_axes}"/>
    {arm}
    <body name="task_base" mocap="true" pos="0 0 0">{task.base_xml(factors)}</body>
    {task.objects_xml(factors)}
  </worldbody>
  <contact>{task.contact_xml(factors)}</contact>{task.custom_xml(factors)}
  <equality>{panda.mjcf_equality(names)}{"".join(
      f'<weld name="attach_{b}" body1="{names.prefix}hand" body2="{b}" active="false" solref="0.004 1"/>'
      for b in task.attach_on_grasp)}</equality>
  <actuator>{actuators}</actuator>
</mujoco>
"""


def scene_digest(task, factors: Factors) -> str:
    """A fingerprint of an environment's scene as this code builds it: the same on every machine
    (files are named, not located), another once the camera, the objects, the lights or the textures
    change, or the task's expert (`Task.expert_revision`). Recordings keep it, so demonstrations of an
    older scene are never mixed with new ones. The wrist camera is left out: a camera moves no body and
    shows in no other camera's frame, so bags recorded before it was mounted hold the same scene."""
    xml = build_mjcf(task, factors, 128, panda.PandaNames("panda_"), wrist_camera=False)
    xml = re.sub(r'file="[^"]*/([^"/]*)"', r'file="\1"', xml)
    if task.expert_revision != 1:  # revision 1 is every bag recorded before experts had revisions
        xml += f"<!-- expert revision {task.expert_revision} -->"
    return hashlib.sha256(xml.encode()).hexdigest()[:16]

