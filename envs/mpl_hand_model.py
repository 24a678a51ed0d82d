"""MJCF of an MPL-like hand built from capsules, over a table with one target body.

Frames: world z is up, the table is the plane z = 0. The hand's palm frame has x pointing
from the wrist to the fingers, y towards the thumb (a right hand, palm down) and z out of
the back of the hand, so the palmar side faces -z, towards the table. Finger flexion
joints turn about +y, which curls a finger towards -z.

Kinematics follow the Modular Prosthetic Limb model of MuJoCo's HAPTIX release (segment
lengths, joint ranges, actuator ranges, 22 joints, 13 actuators, 132 sensors in the
original order). Every collision geom on the hand is a capsule because MJX has no
box-cylinder or box-ellipsoid collision. The target body carries one geom per shape class
in ``shape_classes``; at reset all but the drawn class are shrunk to a point at the body
centre, where they can touch nothing.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import numpy as np

SHAPE_NAMES = ("box", "cylinder", "ellipsoid")
FINGERS = ("index", "middle", "ring", "pinky")
DIGITS = ("thumb",) + FINGERS

JOINTS = (
    "wrist_PRO",
    "wrist_UDEV",
    "wrist_FLEX",
    "thumb_ABD",
    "thumb_MCP",
    "thumb_PIP",
    "thumb_DIP",
    "index_ABD",
    "index_MCP",
    "index_PIP",
    "index_DIP",
    "middle_MCP",
    "middle_PIP",
    "middle_DIP",
    "ring_ABD",
    "ring_MCP",
    "ring_PIP",
    "ring_DIP",
    "pinky_ABD",
    "pinky_MCP",
    "pinky_PIP",
    "pinky_DIP",
)
ACTUATORS = (
    "wrist_PRO",
    "wrist_UDEV",
    "wrist_FLEX",
    "thumb_ABD",
    "thumb_MCP",
    "thumb_PIP",
    "thumb_DIP",
    "index_ABD",
    "index_MCP",
    "middle_MCP",
    "ring_MCP",
    "pinky_ABD",
    "pinky_MCP",
)
ACTUATOR_RANGES = (
    (-1.57, 1.57),
    (-0.26, 0.79),
    (-1.0, 1.0),
    (0.0, 2.1),
    (0.0, 1.0),
    (0.0, 1.0),
    (-0.82, 1.3),
    (0.0, 0.34),
    (0.0, 1.6),
    (0.0, 1.6),
    (0.0, 1.6),
    (0.0, 0.34),
    (0.0, 1.6),
)
TOUCH_SITES = ("palm_thumb", "palm_pinky", "palm_side", "palm_back") + tuple(
    f"{d}_{seg}" for d in DIGITS for seg in ("proximal", "medial", "distal")
)


@dataclasses.dataclass(frozen=True)
class HandGeometry:
    """Static parameters of the model that set compiled shapes or physics constants."""

    palm_height: float = 0.075  # world z of the wrist / palm frame origin
    timestep: float = 0.005  # physics step, seconds
    solver_iterations: int = 4
    ls_iterations: int = 8
    finger_kp: float = 5.0  # position-servo gain, N m / rad
    wrist_kp: float = 10.0
    thumb_kp: float = 3.0
    # Actuator force limit, N m. At 1 N m the fingers opened at a damping-limited 1.5 rad/s
    # and never reached the open pose between grasps (their angles kept the shape held).
    finger_force: float = 5.0
    wrist_force: float = 5.0
    shape_classes: tuple[int, ...] = (0, 1, 2)
    thumb_base: tuple[float, float, float] = (0.025, 0.030, -0.010)
    # Thumb flexion axis in the thumb frame (thumb along +y before abduction): it curls the
    # thumb to the palmar side and forward, so after abduction it closes on the fingers.
    thumb_flex_axis: tuple[float, float, float] = (-1.0, 0.0, -1.0)


# Finger base (MCP) positions in the palm frame and segment lengths
# (proximal, medial, distal), from the MPL's body offsets.
_FINGER_BASE = {
    "index": (0.090, 0.026, 0.0),
    "middle": (0.095, 0.004, 0.0),
    "ring": (0.090, -0.018, 0.0),
    "pinky": (0.082, -0.039, 0.0),
}
_FINGER_LEN = {
    "index": (0.0435, 0.0245, 0.021),
    "middle": (0.0435, 0.0245, 0.021),
    "ring": (0.0435, 0.0245, 0.021),
    "pinky": (0.033, 0.0175, 0.016),
}
_FINGER_RADIUS = {"index": 0.009, "middle": 0.009, "ring": 0.0088, "pinky": 0.008}
# Flexion axes lean so the fingers converge on the middle finger as they close.
_FLEX_AXIS = {"index": "0 1 -0.3", "middle": "0 1 -0.05", "ring": "0 1 0.2", "pinky": "0 1 0.45"}
_ABD_AXIS = {"index": "0 0 1", "ring": "0 0 -1", "pinky": "0 0 -1"}
_THUMB_LEN = (0.0335, 0.0335, 0.024)
_THUMB_RADIUS = 0.0095
_SEG_MASS = (0.0048, 0.0034, 0.0027)
_SEG_NAME = {"MCP": "proximal", "PIP": "medial", "DIP": "distal"}


class _Seg(NamedTuple):
    """One phalanx: a capsule along the digit's axis, its hinge, touch site and IMU."""

    digit: str
    joint: str  # MCP | PIP | DIP
    length: float
    radius: float
    mass: float
    axis: str  # hinge axis in the segment frame
    joint_range: tuple[float, float]
    imu: bool = False


def _fmt(v) -> str:
    return " ".join(f"{x:.5f}" for x in v)


def _chain(segs: list[_Seg], along: np.ndarray, palmar: np.ndarray) -> str:
    """Nested bodies of a digit's segments; ``palmar`` is the side its touch sites cover."""
    palmar = palmar / np.linalg.norm(palmar)
    xml = ""
    for i, seg in reversed(list(enumerate(segs))):
        end = along * seg.length
        # The touch site is a slightly larger ellipsoid shifted to the palmar side, so it
        # catches contacts on the gripping face of the capsule.
        half = seg.length / 2 + seg.radius
        size = np.full(3, 1.35 * seg.radius)
        size[2] = 1.2 * seg.radius
        size[np.argmax(along)] = half
        imu = (
            f'<site name="{seg.digit}_imu" pos="{_fmt(along * min(0.009, seg.length * 0.6))}" size="0.003"/>'
            if seg.imu
            else ""
        )
        child = (
            f'<body name="{seg.digit}{i + 2}" pos="{_fmt(along * seg.length)}">{xml}</body>'
            if xml
            else ""
        )
        xml = f"""
      <joint name="{seg.digit}_{seg.joint}" axis="{seg.axis}" range="{seg.joint_range[0]} {seg.joint_range[1]}"/>
      <geom name="{seg.digit}_{seg.joint}_geom" type="capsule" fromto="0 0 0 {_fmt(end)}" size="{seg.radius}" mass="{seg.mass}" class="hand"/>
      <site name="{seg.digit}_{_SEG_NAME[seg.joint]}_touch" type="ellipsoid" pos="{_fmt(end / 2 + palmar * 0.35 * seg.radius)}" size="{_fmt(size)}" rgba="0.9 0.3 0.3 0.25"/>
      {imu}{child}"""
    return xml


def _finger(finger: str) -> str:
    lengths, r, flex = _FINGER_LEN[finger], _FINGER_RADIUS[finger], _FLEX_AXIS[finger]
    ranges = ((-0.785, 1.57), (0, 1.72), (0, 1.38))
    segs = [
        _Seg(
            finger,
            j,
            lengths[i],
            r * (1.0, 0.95, 0.9)[i],
            _SEG_MASS[i],
            flex,
            ranges[i],
            imu=j == "DIP",
        )
        for i, j in enumerate(("MCP", "PIP", "DIP"))
    ]
    abd = (
        f'<joint name="{finger}_ABD" axis="{_ABD_AXIS[finger]}" range="0 0.345"/>'
        if finger in _ABD_AXIS
        else ""
    )
    x, y, z = _FINGER_BASE[finger]
    chain = _chain(segs, np.array([1.0, 0, 0]), np.array([0, 0, -1.0]))
    return f'<body name="{finger}1" pos="{x} {y} {z}">{abd}{chain}</body>'


def _thumb(g: HandGeometry) -> str:
    ax = np.asarray(g.thumb_flex_axis, float)
    ranges = ((0, 1.03), (0, 1.03), (-0.819, 1.28))
    segs = [
        _Seg(
            "thumb",
            j,
            _THUMB_LEN[i],
            _THUMB_RADIUS * (1.0, 0.95, 0.9)[i],
            _SEG_MASS[i],
            _fmt(ax),
            ranges[i],
            imu=j == "DIP",
        )
        for i, j in enumerate(("MCP", "PIP", "DIP"))
    ]
    along = np.array([0, 1.0, 0])
    # The palmar side is where the segment moves when it flexes.
    chain = _chain(segs, along, np.cross(ax, along))
    # Abduction swings the thumb from the palm plane (pointing +y) down under the palm.
    return f"""
    <body name="thumb0" pos="{_fmt(g.thumb_base)}">
      <joint name="thumb_ABD" axis="-1 0 0" range="0 2.07"/>
      <inertial pos="0 0 0" mass="0.005" diaginertia="1e-7 1e-7 1e-7"/>
      <body name="thumb1" pos="0 0.004 0">{chain}</body>
    </body>"""


def _target_geoms(shape_classes) -> str:
    geoms = []
    for k in shape_classes:
        # Sizes are overwritten at reset; these are placeholders of a graspable size.
        size = {0: "0.03 0.03 0.03", 1: "0.03 0.03", 2: "0.03 0.03 0.03"}[k]
        geoms.append(
            f'<geom name="target_{SHAPE_NAMES[k]}" type="{SHAPE_NAMES[k]}" size="{size}" '
            f'contype="1" conaffinity="6" rgba="0.2 0.5 0.9 1" friction="1.0 0.005 0.0001"/>'
        )
    return "\n        ".join(geoms)


def hand_xml(geom: HandGeometry = HandGeometry()) -> str:
    """The MJCF string for the hand, table and target."""
    g = geom
    fingers = "\n".join(_finger(f) for f in FINGERS)
    acts = []
    for name, (lo, hi) in zip(ACTUATORS, ACTUATOR_RANGES, strict=True):
        kp = (
            g.wrist_kp
            if name.startswith("wrist")
            else (g.thumb_kp if name.startswith("thumb") else g.finger_kp)
        )
        fmax = g.wrist_force if name.startswith("wrist") else g.finger_force
        acts.append(
            f'<position name="{name}" joint="{name}" kp="{kp}" ctrlrange="{lo} {hi}" '
            f'forcerange="{-fmax} {fmax}"/>'
        )
    acts = "\n    ".join(acts)
    coupling = []
    for f in FINGERS:
        coupling.append(f'<joint joint1="{f}_PIP" joint2="{f}_MCP" polycoef="0 1 0 0 0"/>')
        coupling.append(f'<joint joint1="{f}_DIP" joint2="{f}_PIP" polycoef="0 1.14 0 0 0"/>')
    coupling.append('<joint joint1="ring_ABD" joint2="pinky_ABD" polycoef="0 0.5 0 0 0"/>')
    coupling = "\n    ".join(coupling)
    sensors = []
    sensors += [f'<jointpos name="jointpos_{j}" joint="{j}"/>' for j in JOINTS]
    sensors += [f'<jointvel name="jointvel_{j}" joint="{j}"/>' for j in JOINTS]
    sensors += [f'<actuatorpos name="actuatorpos_{a}" actuator="{a}"/>' for a in ACTUATORS]
    sensors += [f'<actuatorvel name="actuatorvel_{a}" actuator="{a}"/>' for a in ACTUATORS]
    sensors += [f'<actuatorfrc name="actuatorfrc_{a}" actuator="{a}"/>' for a in ACTUATORS]
    sensors += [f'<accelerometer name="accel_{d}" site="{d}_imu"/>' for d in DIGITS]
    sensors += [f'<gyro name="gyro_{d}" site="{d}_imu"/>' for d in DIGITS]
    sensors += [f'<touch name="touch_{s}" site="{s}_touch"/>' for s in TOUCH_SITES]
    sensors = "\n    ".join(sensors)
    pr = 0.015  # palm capsule radius
    return f"""
<mujoco model="mpl_hand_capsules">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{g.timestep}" iterations="{g.solver_iterations}" ls_iterations="{g.ls_iterations}"
          integrator="implicitfast" cone="pyramidal" solver="Newton"/>
  <size memory="4M"/>
  <visual><global offwidth="640" offheight="480"/><quality shadowsize="2048"/></visual>
  <default>
    <joint armature="0.01" damping="0.2" limited="true"/>
    <geom condim="3" friction="1.0 0.005 0.0001" rgba="0.75 0.72 0.68 1"/>
    <site type="sphere" group="3"/>
    <default class="hand"><geom contype="2" conaffinity="0"/></default>
  </default>
  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.3 0.32 0.35" rgb2="0.25 0.27 0.3" width="256" height="256"/>
    <material name="grid" texture="grid" texrepeat="8 8"/>
  </asset>
  <worldbody>
    <light pos="0.1 -0.3 0.6" dir="-0.1 0.4 -1" diffuse="0.9 0.9 0.9"/>
    <body name="look" pos="0.07 0 0.05"/>
    <camera name="side" mode="targetbody" target="look" pos="0.3 -0.28 0.2"/>
    <camera name="thumbside" mode="targetbody" target="look" pos="0.2 0.3 0.12"/>
    <camera name="front" mode="targetbody" target="look" pos="0.4 0.0 0.06"/>
    <geom name="table" type="plane" size="0.5 0.5 0.02" material="grid" contype="4" conaffinity="0"/>
    <body name="forearm" pos="0 0 {g.palm_height}">
      <body name="wristy">
        <inertial pos="0 0 0" mass="0.01" diaginertia="1e-6 1e-6 1e-6"/>
        <joint name="wrist_PRO" axis="1 0 0" range="-1.57 1.57" damping="0.4"/>
        <body name="wristx">
          <inertial pos="0 0 0" mass="0.01" diaginertia="1e-6 1e-6 1e-6"/>
          <joint name="wrist_UDEV" axis="0 0 -1" range="-0.261 0.785" damping="0.4"/>
          <body name="palm">
            <joint name="wrist_FLEX" axis="0 1 0" range="-1.04 1.04" damping="0.4"/>
            <geom name="palm_a" type="capsule" fromto="0.030 -0.045 0 0.030 0.034 0" size="{pr}" mass="0.06" class="hand"/>
            <geom name="palm_b" type="capsule" fromto="0.068 -0.045 0 0.068 0.034 0" size="{pr}" mass="0.06" class="hand"/>
            <site name="palm_thumb_touch" type="ellipsoid" pos="0.048 0.017 -0.009" size="0.04 0.022 0.011"/>
            <site name="palm_pinky_touch" type="ellipsoid" pos="0.048 -0.027 -0.009" size="0.04 0.022 0.011"/>
            <site name="palm_side_touch" type="ellipsoid" pos="0.048 -0.058 0" size="0.04 0.012 0.016"/>
            <site name="palm_back_touch" type="ellipsoid" pos="0.048 -0.005 0.010" size="0.045 0.045 0.009"/>
            {_thumb(g)}
            {fingers}
          </body>
        </body>
      </body>
    </body>
    <body name="target" pos="0.055 0 0.03">
      <freejoint name="target"/>
      <inertial pos="0 0 0" mass="0.1" diaginertia="6e-5 6e-5 6e-5"/>
        {_target_geoms(g.shape_classes)}
    </body>
  </worldbody>
  <equality>
    {coupling}
  </equality>
  <actuator>
    {acts}
  </actuator>
  <sensor>
    {sensors}
  </sensor>
</mujoco>
"""
