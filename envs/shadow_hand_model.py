"""MJCF of a Shadow-like hand built from capsules, over a turntable carrying a soft wedge.

Frames as in ``envs/mpl_hand_model.py``: world z is up, the turntable's top is near z = 0.
The palm frame has x from the wrist to the fingers, y towards the thumb (a right hand, palm
down) and z out of the back of the hand, so the palmar side faces -z, towards the wedge.
Flexion joints turn about +y, which curls a finger towards -z.

Kinematics follow the Shadow Dexterous Hand's layout (24 joints, 20 actuators, the names
of its ROS interface without the ``rh_`` prefix):
  wrist   WRJ2 (deviation), WRJ1 (flexion)
  thumb   THJ5 (rotation), THJ4 (abduction) at the base, THJ3 and THJ2 at the hub, THJ1
  fingers FF, MF, RF: J4 (abduction), J3 (knuckle), J2 (middle), J1 (distal)
  little  LFJ5 (metacarpal cupping) and the four finger joints.
The distal and middle joints of FF, MF, RF and LF are driven as one, as the real hand's
tendon does: a fixed tendon ``<F>J0 = <F>J2 + <F>J1`` carries a position actuator, and a
joint equality holds J1 = J2 with a compliant ``solref`` (``coupling_solref``), so the two
move together in free air and part ways a little when a contact loads them. Abduction
ranges are narrowed so that no two fingers can meet (``tests/test_shadow_turntable.py``
measures the distance between neighbouring fingers over random poses); hand geoms collide
only with the wedge.

Sensors, in observation order after the 20 commanded positions the environment prepends:
``angles`` (24 jointpos), ``efforts`` (20 actuatorfrc: the signed force each position
servo exerts, its force limit included), ``pressures`` (5 touch sensors on the fingertip
pads). Touch sensors on every other segment and on the palm follow them; they only set the
``contact`` flag and are not observed.

The wedge is a convex mesh (a triangular prism truncated at its low end, so its
orientation about the vertical is unambiguous) with a soft contact (``wedge_solref``,
``wedge_solimp``): fingers sink into it by millimetres, as into foam.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import numpy as np

FINGERS = ("FF", "MF", "RF", "LF")
DIGITS = ("TH",) + FINGERS

JOINTS = (
    "WRJ2",
    "WRJ1",
    "THJ5",
    "THJ4",
    "THJ3",
    "THJ2",
    "THJ1",
    "FFJ4",
    "FFJ3",
    "FFJ2",
    "FFJ1",
    "MFJ4",
    "MFJ3",
    "MFJ2",
    "MFJ1",
    "RFJ4",
    "RFJ3",
    "RFJ2",
    "RFJ1",
    "LFJ5",
    "LFJ4",
    "LFJ3",
    "LFJ2",
    "LFJ1",
)
ACTUATORS = (
    "WRJ2",
    "WRJ1",
    "THJ5",
    "THJ4",
    "THJ3",
    "THJ2",
    "THJ1",
    "FFJ4",
    "FFJ3",
    "FFJ0",
    "MFJ4",
    "MFJ3",
    "MFJ0",
    "RFJ4",
    "RFJ3",
    "RFJ0",
    "LFJ5",
    "LFJ4",
    "LFJ3",
    "LFJ0",
)

# Joint ranges, radians. Wrist, thumb, knuckle and distal ranges are the Shadow hand's.
# Abduction (J4, positive towards the thumb) is narrowed so neighbouring fingers cannot
# meet, curled or straight: the index spreads only away from the middle finger, the middle
# finger barely moves, the ring finger spreads only away from it, and the little finger
# stays spread 3-7 degrees beyond the ring's side (a curled finger's tip points back, so
# spreading it moves the tip towards its neighbour). LFJ5 cups at most 7 degrees.
JOINT_RANGES = {
    "WRJ2": (-0.524, 0.175),
    "WRJ1": (-0.698, 0.489),
    "THJ5": (-1.047, 1.047),
    "THJ4": (0.0, 1.222),
    "THJ3": (-0.209, 0.209),
    "THJ2": (-0.698, 0.698),
    "THJ1": (-0.262, 1.571),
    "FFJ4": (0.0, 0.2),
    "MFJ4": (-0.02, 0.02),
    "RFJ4": (-0.08, 0.0),
    "LFJ4": (-0.12, -0.06),
    "LFJ5": (0.0, 0.12),
}
for _f in FINGERS:
    JOINT_RANGES[f"{_f}J3"] = (-0.262, 1.571)
    JOINT_RANGES[f"{_f}J2"] = (0.0, 1.571)
    JOINT_RANGES[f"{_f}J1"] = (0.0, 1.571)


def actuator_range(name: str) -> tuple[float, float]:
    """Control range of actuator ``name``: its joint's range, or J1 + J2's for a J0."""
    if name.endswith("J0"):
        lo1, hi1 = JOINT_RANGES[name[:2] + "J1"]
        lo2, hi2 = JOINT_RANGES[name[:2] + "J2"]
        return (lo1 + lo2, hi1 + hi2)
    return JOINT_RANGES[name]


ACTUATOR_RANGES = tuple(actuator_range(a) for a in ACTUATORS)
# Touch sites that are not observed but set ``contact``: all but the fingertip pads.
CONTACT_SITES = ("palm",) + tuple(f"{d}_{s}" for d in DIGITS for s in ("proximal", "middle"))


@dataclasses.dataclass(frozen=True)
class ShadowGeometry:
    """Static parameters of the model that set compiled shapes or physics constants."""

    palm_height: float = 0.088  # world z of the wrist / palm frame origin
    timestep: float = 0.005  # physics step, seconds
    solver_iterations: int = 6
    ls_iterations: int = 8
    finger_kp: float = 2.0  # position-servo gain, N m / rad
    thumb_kp: float = 2.0
    wrist_kp: float = 10.0
    # Actuator force limits, N m: the safety limits of the paper's rig. The servos saturate
    # at these once a finger presses on the wedge, so measured angles fall short of targets.
    finger_force: float = 0.6
    thumb_force: float = 0.6
    wrist_force: float = 4.0
    # J1 = J2 coupling: a compliant equality (time constant, damping ratio).
    coupling_solref: tuple[float, float] = (0.03, 1.0)
    # The wedge: length (x), width (y), tall-end and low-end heights, metres; a foam-like
    # soft contact (slower and more yielding than MuJoCo's default 0.02 s, 0.9 dmin).
    wedge_size: tuple[float, float, float, float] = (0.075, 0.05, 0.05, 0.014)
    wedge_solref: tuple[float, float] = (0.05, 1.0)
    wedge_solimp: tuple[float, float, float] = (0.5, 0.95, 0.01)
    wedge_mass: float = 0.02
    turntable_centre: tuple[float, float] = (0.088, 0.002)  # world (x, y) of the axis
    turntable_radius: float = 0.06
    # Slip option (``ShadowTurntableConfig.slip``): the turntable turns on a hinge held by
    # friction of ``slip_torque`` N m (the motor's holding torque) up to stops at +-the
    # episode's slip limit. Without the option the table has no joint at all.
    slip: bool = False
    slip_torque: float = 0.2
    turntable_damping: float = 0.02  # N m s / rad, with the slip option
    turntable_inertia: float = 2e-4  # kg m^2 about the axis, with the slip option
    # The motor's reflected inertia, kg m^2. MuJoCo's dry friction is a soft constraint
    # that creeps at a speed proportional to torque / inertia below the holding torque;
    # with the bare table's inertia it crept to the stops under a tenth of it.
    turntable_armature: float = 0.05


# Finger knuckle (J3) positions in the palm frame and segment lengths (proximal, middle,
# distal), roughly the Shadow hand's; 22 mm between neighbouring fingers.
_FINGER_BASE = {"FF": (0.095, 0.033, 0.0), "MF": (0.099, 0.011, 0.0), "RF": (0.095, -0.011, 0.0)}
_FINGER_LEN = (0.045, 0.025, 0.026)
_FINGER_RADIUS = (0.0085, 0.008, 0.0075)
_SEG_MASS = (0.012, 0.008, 0.006)
_THUMB_LEN = (0.038, 0.032, 0.0275)
_THUMB_RADIUS = (0.0095, 0.009, 0.0085)
_THUMB_BASE = (0.030, 0.030, -0.012)
# LF's metacarpal hinge (LFJ5) sits in the palm; its knuckle is 24 mm beyond the ring's.
_LF_METACARPAL = (0.035, -0.022, 0.0)
_LF_KNUCKLE = (0.051, -0.013, 0.0)  # from the metacarpal hinge
_SEG_NAMES = ("proximal", "middle", "distal")


class _Seg(NamedTuple):
    """One phalanx: a capsule along ``along`` from its joints, with a touch site."""

    name: str  # <digit>_<proximal|middle|distal>
    joints: tuple[tuple[str, str], ...]  # (joint name, axis) at the segment's base
    length: float
    radius: float
    mass: float


def _fmt(v) -> str:
    return " ".join(f"{x:.5f}" for x in v)


def _joint(name: str, axis: str) -> str:
    lo, hi = JOINT_RANGES[name]
    return f'<joint name="{name}" axis="{axis}" range="{lo} {hi}"/>'


def _chain(segs: list[_Seg], along: np.ndarray, palmar: np.ndarray, cls: str) -> str:
    """Nested bodies of a digit; ``palmar`` is the side its touch sites cover; ``cls`` is
    the geoms' default class (``finger`` or ``thumb``: which collide, see ``hand_xml``)."""
    palmar = palmar / np.linalg.norm(palmar)
    xml = ""
    for seg in reversed(segs):
        end = along * seg.length
        half = seg.length / 2 + seg.radius
        size = np.full(3, 1.3 * seg.radius)
        size[2] = 1.15 * seg.radius
        size[np.argmax(np.abs(along))] = half
        kind = "pad" if seg.name.endswith("distal") else "contact"
        site = seg.name.split("_")[0] if kind == "pad" else seg.name
        child = f'<body pos="{_fmt(end)}">{xml}</body>' if xml else ""
        joints = "".join(_joint(j, ax) for j, ax in seg.joints)
        xml = f"""
      <body name="{seg.name}">{joints}
      <geom name="{seg.name}" type="capsule" fromto="0 0 0 {_fmt(end)}" size="{seg.radius}" mass="{seg.mass}" class="{cls}"/>
      <site name="{site}_{kind}" type="ellipsoid" pos="{_fmt(end / 2 + palmar * 0.35 * seg.radius)}" size="{_fmt(size)}" rgba="0.9 0.3 0.3 0.25"/>
      {child}</body>"""
    return xml


def _finger_segs(f: str) -> list[_Seg]:
    joints = ((f"{f}J3", "0 1 0"),), ((f"{f}J2", "0 1 0"),), ((f"{f}J1", "0 1 0"),)
    return [
        _Seg(f"{f}_{_SEG_NAMES[i]}", joints[i], _FINGER_LEN[i], _FINGER_RADIUS[i], _SEG_MASS[i])
        for i in range(3)
    ]


def _finger(f: str) -> str:
    chain = _chain(_finger_segs(f), np.array([1.0, 0, 0]), np.array([0, 0, -1.0]), "finger")
    abd = _joint(f"{f}J4", "0 0 1")
    inertial = '<inertial pos="0 0 0" mass="0.004" diaginertia="1e-7 1e-7 1e-7"/>'
    knuckle = f'<body name="{f}_knuckle" pos="{{}}">{abd}{inertial}{chain}</body>'
    if f != "LF":
        return knuckle.format(_fmt(_FINGER_BASE[f]))
    # LFJ5 turns the little finger's metacarpal about the palm's long axis, cupping it.
    return f"""
    <body name="LF_metacarpal" pos="{_fmt(_LF_METACARPAL)}">{_joint("LFJ5", "1 0 0")}
      <geom name="LF_metacarpal" type="capsule" fromto="0 -0.011 0 0.045 -0.011 0" size="0.011" mass="0.02" class="finger"/>
      {knuckle.format(_fmt(_LF_KNUCKLE))}
    </body>"""


def _thumb() -> str:
    """The thumb: THJ5 turns it from the palm plane (pointing +y) down under the palm,
    THJ4 swings it forward towards the fingers, THJ3 sideways at the hub, THJ2 and THJ1
    flex it towards the fingers' side."""
    flex = np.array([-1.0, 0.0, -1.0])
    along = np.array([0.0, 1.0, 0.0])
    palmar = np.cross(flex, along)  # where a flexing segment moves: forward and down
    side = _fmt(palmar / np.linalg.norm(palmar))
    segs = [
        _Seg("TH_proximal", (), _THUMB_LEN[0], _THUMB_RADIUS[0], _SEG_MASS[0]),
        _Seg(
            "TH_middle",
            (("THJ3", side), ("THJ2", _fmt(flex))),
            _THUMB_LEN[1],
            _THUMB_RADIUS[1],
            _SEG_MASS[1],
        ),
        _Seg("TH_distal", (("THJ1", _fmt(flex)),), _THUMB_LEN[2], _THUMB_RADIUS[2], _SEG_MASS[2]),
    ]
    chain = _chain(segs, along, palmar, "thumb")
    # THJ5 = 0 leaves the thumb turned 60 degrees below the palm plane (a turn of
    # 1.047 rad about -x); its range reaches from the palm plane to 120 degrees.
    c, s = np.cos(1.047 / 2), np.sin(1.047 / 2)
    return f"""
    <body name="TH_base" pos="{_fmt(_THUMB_BASE)}" quat="{c:.6f} {-s:.6f} 0 0">
      {_joint("THJ5", "-1 0 0")}
      <inertial pos="0 0 0" mass="0.005" diaginertia="1e-7 1e-7 1e-7"/>
      <body name="TH_hub" pos="0 0.004 0">{_joint("THJ4", "0 0 -1")}
        <inertial pos="0 0 0" mass="0.004" diaginertia="1e-7 1e-7 1e-7"/>
        {chain}
      </body>
    </body>"""


def wedge_vertices(size: tuple[float, float, float, float]) -> np.ndarray:
    """The wedge mesh's 6 vertices [6, 3] in the turntable frame: tall end at +x."""
    length, width, tall, low = size
    x, y = length / 2, width / 2
    return np.array(
        [
            [-x, -y, 0.0],
            [-x, y, 0.0],
            [x, -y, 0.0],
            [x, y, 0.0],  # base
            [x, -y, tall],
            [x, y, tall],  # tall end
        ]
        + [[-x, -y, low], [-x, y, low]]
    )


def _turntable(g: ShadowGeometry) -> str:
    cx, cy = g.turntable_centre
    verts = wedge_vertices(g.wedge_size)
    joint = ""
    if g.slip:
        joint = (
            f'<joint name="turntable" type="hinge" axis="0 0 1" range="-0.35 0.35" '
            f'frictionloss="{g.slip_torque}" damping="{g.turntable_damping}" armature="{g.turntable_armature}"/>'
            f'<inertial pos="0 0 0" mass="0.3" diaginertia="{g.turntable_inertia / 2} '
            f'{g.turntable_inertia / 2} {g.turntable_inertia}"/>'
        )
    return (
        f"""
    <body name="turntable" pos="{cx} {cy} 0">
      {joint}
      <geom name="turntable" type="cylinder" size="{g.turntable_radius} 0.004" pos="0 0 -0.004"
            contype="0" conaffinity="0" rgba="0.35 0.35 0.4 1" mass="0.3"/>
      <geom name="turntable_mark" type="box" size="0.02 0.002 0.0005" pos="{g.turntable_radius - 0.02} 0 0.0005"
            contype="0" conaffinity="0" rgba="0.9 0.8 0.2 1" mass="0"/>
      <geom name="wedge" type="mesh" mesh="wedge" contype="1" conaffinity="2" mass="{g.wedge_mass}"
            solref="{_fmt(g.wedge_solref)}" solimp="{_fmt(g.wedge_solimp)}" friction="1.0 0.005 0.0001"
            rgba="0.95 0.6 0.2 1"/>
    </body>""",
        _fmt(verts.reshape(-1)),
    )


def hand_xml(geom: ShadowGeometry = ShadowGeometry()) -> str:
    """The MJCF string for the hand, the turntable and the wedge."""
    g = geom
    acts = []
    for name, (lo, hi) in zip(ACTUATORS, ACTUATOR_RANGES, strict=True):
        group = (
            "wrist" if name.startswith("WR") else ("thumb" if name.startswith("TH") else "finger")
        )
        kp, fmax = {
            "wrist": (g.wrist_kp, g.wrist_force),
            "thumb": (g.thumb_kp, g.thumb_force),
            "finger": (g.finger_kp, g.finger_force),
        }[group]
        trn = f'tendon="{name}"' if name.endswith("J0") else f'joint="{name}"'
        acts.append(
            f'<position name="{name}" {trn} kp="{kp}" ctrlrange="{lo} {hi}" '
            f'forcerange="{-fmax} {fmax}"/>'
        )
    tendons = [
        f'<fixed name="{f}J0"><joint joint="{f}J2" coef="1"/><joint joint="{f}J1" coef="1"/></fixed>'
        for f in FINGERS
    ]
    coupling = [
        f'<joint joint1="{f}J1" joint2="{f}J2" polycoef="0 1 0 0 0" solref="{_fmt(g.coupling_solref)}"/>'
        for f in FINGERS
    ]
    sensors = [f'<jointpos name="angles_{j}" joint="{j}"/>' for j in JOINTS]
    sensors += [f'<actuatorfrc name="efforts_{a}" actuator="{a}"/>' for a in ACTUATORS]
    sensors += [f'<touch name="pressures_{d}" site="{d}_pad"/>' for d in DIGITS]
    sensors += [f'<touch name="contact_{s}" site="{s}_contact"/>' for s in CONTACT_SITES]
    fingers = "\n".join(_finger(f) for f in FINGERS)
    turntable, wedge_verts = _turntable(g)
    pr = 0.016  # palm capsule radius
    join = "\n    ".join
    return f"""
<mujoco model="shadow_hand_capsules">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{g.timestep}" iterations="{g.solver_iterations}" ls_iterations="{g.ls_iterations}"
          integrator="implicitfast" cone="pyramidal" solver="Newton"/>
  <size memory="4M"/>
  <visual><global offwidth="640" offheight="480"/><quality shadowsize="2048"/></visual>
  <default>
    <joint armature="0.005" damping="0.1" limited="true"/>
    <geom condim="3" friction="1.0 0.005 0.0001" rgba="0.2 0.2 0.22 1"/>
    <site type="sphere" group="3"/>
    <!-- Every hand geom touches the wedge (contype 2 & its conaffinity 2). Of the hand's own
         pairs only thumb-finger collide (thumb contype 4 & finger conaffinity 4): the joint
         ranges keep the fingers apart, but the opposing thumb reaches through them. -->
    <default class="hand"><geom contype="2" conaffinity="0"/>
      <default class="finger"><geom conaffinity="4"/></default>
      <default class="thumb"><geom contype="6"/></default>
    </default>
  </default>
  <asset>
    <mesh name="wedge" vertex="{wedge_verts}"/>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.3 0.32 0.35" rgb2="0.25 0.27 0.3" width="256" height="256"/>
    <material name="grid" texture="grid" texrepeat="8 8"/>
  </asset>
  <worldbody>
    <light pos="0.1 -0.3 0.6" dir="-0.1 0.4 -1" diffuse="0.9 0.9 0.9"/>
    <body name="look" pos="0.08 0 0.04"/>
    <camera name="side" mode="targetbody" target="look" pos="0.3 -0.28 0.2"/>
    <camera name="top" mode="targetbody" target="look" pos="0.09 0.0 0.45"/>
    <geom name="floor" type="plane" pos="0 0 -0.008" size="0.5 0.5 0.02" material="grid" contype="0" conaffinity="0"/>
    <body name="forearm" pos="0 0 {g.palm_height}">
      <body name="wrist">
        <inertial pos="0 0 0" mass="0.05" diaginertia="1e-5 1e-5 1e-5"/>
        <joint name="WRJ2" axis="0 0 -1" range="{JOINT_RANGES["WRJ2"][0]} {JOINT_RANGES["WRJ2"][1]}" damping="0.5"/>
        <body name="palm">
          <joint name="WRJ1" axis="0 1 0" range="{JOINT_RANGES["WRJ1"][0]} {JOINT_RANGES["WRJ1"][1]}" damping="0.5"/>
          <geom name="palm_a" type="capsule" fromto="0.030 -0.028 0 0.030 0.036 0" size="{pr}" mass="0.1" class="hand"/>
          <geom name="palm_b" type="capsule" fromto="0.072 -0.024 0 0.072 0.036 0" size="{pr}" mass="0.1" class="hand"/>
          <site name="palm_contact" type="ellipsoid" pos="0.052 0.004 -0.008" size="0.045 0.045 0.012"/>
          {_thumb()}
          {fingers}
        </body>
      </body>
    </body>
    {turntable}
  </worldbody>
  <tendon>
    {join(tendons)}
  </tendon>
  <equality>
    {join(coupling)}
  </equality>
  <actuator>
    {join(acts)}
  </actuator>
  <sensor>
    {join(sensors)}
  </sensor>
</mujoco>
"""
