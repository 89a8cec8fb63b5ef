"""Build one MJCF (MuJoCo XML) model for a whole scenario.

Naming scheme (used to attribute contacts and for scans):

* ``floor``; walls ``wall/<i>``; boxes ``box/<i>``; cylinders ``cylinder/<i>``; moving
  obstacles are mocap bodies and geoms ``moving/<i>``.
* robot ``<id>``: bodies ``<id>/trunk``, ``<id>/<leg>_hip|thigh|calf``; geoms
  ``<id>/trunk``, ``<id>/<leg>_thigh``, ``<id>/<leg>_calf``, ``<id>/<leg>_foot``;
  free joint ``<id>/root``; hinge joints and actuators ``<id>/<leg>_<joint>``, legs
  FL, FR, RL, RR and joints hip, thigh, calf.

Geom groups: 0 obstacles and walls, 1 robot trunks, 2 robot legs, 3 floor. The scan
ray-casts groups 0 and 1 only.

Collision bits (contype/conaffinity): world 1, trunk 2, legs 4. Legs touch the world and
trunks (their own trunk excluded) but not other legs; trunks touch everything.

Actuators are torque sources with a servo PD computed by the physics at every step
(like a Go1-class motor driver): force = kp·(ctrl − q) − kd·q̇, clipped to the torque
limit. The gait controller folds its feed-forward torque and velocity target into ctrl.

Robot types with a packaged model (the Go2) are not written here: ``scenario_model``
attaches them to this XML's world with ``simhost.menagerie`` under the same names, their
actuators the model's own torque motors. A world of our types only is compiled from the
XML alone, exactly as before.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from xml.sax.saxutils import quoteattr

import mujoco

from scenarios.model import Box, Cylinder, MovingObstacle, Scenario
from simhost.robots import JOINT_NAMES, LEG_FRONT, LEG_NAMES, LEG_SIDE, RobotType, robot_type

GROUP_OBSTACLE = 0
GROUP_TRUNK = 1
GROUP_LEG = 2
GROUP_FLOOR = 3

BIT_WORLD = 1
BIT_TRUNK = 2
BIT_LEG = 4


@dataclass(frozen=True)
class PhysicsConfig:
    """MuJoCo solver settings.

    ``timestep`` physics dt (s); ``iterations``/``ls_iterations`` solver limits (fewer is
    faster, the defaults are enough for walking); ``foot_solref`` (time constant s, damping
    ratio) and ``foot_solimp`` make the sphere feet soft; ``floor_margin`` extra floor
    beyond the arena on each side (m).
    """

    timestep: float = 0.002
    iterations: int = 20
    ls_iterations: int = 8
    foot_solref: tuple[float, float] = (0.01, 1.0)
    foot_solimp: tuple[float, float, float] = (0.9, 0.95, 0.001)
    floor_friction: float = 1.0
    floor_margin: float = 5.0


def _f(*values: float) -> str:
    """Format numbers for an XML attribute."""
    return " ".join(f"{v:.6g}" for v in values)


def yaw_quat(yaw: float) -> tuple[float, float, float, float]:
    """Quaternion (w, x, y, z) of a rotation by ``yaw`` rad about world z."""
    return (math.cos(yaw / 2.0), 0.0, 0.0, math.sin(yaw / 2.0))


def _leg_xml(rid: str, rt: RobotType, leg: int) -> str:
    """XML of one leg: hip (abduction) → thigh → calf with foot."""
    name = LEG_NAMES[leg]
    side, front = LEG_SIDE[leg], LEG_FRONT[leg]
    hx, hy = rt.hip_offset
    l1, l2 = rt.thigh_length, rt.calf_length
    lo, hi = rt.joint_lower, rt.joint_upper
    jattr = f'armature="{_f(rt.armature)}" damping="{_f(rt.joint_damping)}"'
    leg_geom = f'contype="{BIT_LEG}" conaffinity="{BIT_WORLD}" group="{GROUP_LEG}"'
    thigh_r, calf_r = 0.022 * l1 / 0.213, 0.013 * l2 / 0.213
    return f"""
      <body name="{rid}/{name}_hip" pos="{_f(front * hx, side * hy, 0)}">
        <joint name="{rid}/{name}_hip" axis="1 0 0" range="{_f(lo[0], hi[0])}" {jattr}/>
        <geom type="cylinder" size="0.04 0.025" euler="1.5708 0 0" mass="{rt.hip_mass}"
              contype="0" conaffinity="0" group="{GROUP_LEG}" rgba=".2 .2 .2 1"/>
        <body name="{rid}/{name}_thigh" pos="{_f(0, side * rt.abduction_length, 0)}">
          <joint name="{rid}/{name}_thigh" axis="0 1 0" range="{_f(lo[1], hi[1])}" {jattr}/>
          <geom name="{rid}/{name}_thigh" type="capsule" fromto="{_f(0, 0, 0, 0, 0, -l1)}"
                size="{_f(thigh_r)}" mass="{rt.thigh_mass}" {leg_geom} rgba=".3 .3 .35 1"/>
          <body name="{rid}/{name}_calf" pos="{_f(0, 0, -l1)}">
            <joint name="{rid}/{name}_calf" axis="0 1 0" range="{_f(lo[2], hi[2])}" {jattr}/>
            <geom name="{rid}/{name}_calf" type="capsule"
                  fromto="{_f(0, 0, 0, 0, 0, -(l2 - rt.foot_radius))}" size="{_f(calf_r)}"
                  mass="{rt.calf_mass * 0.75}" {leg_geom} rgba=".15 .15 .15 1"/>
            <geom name="{rid}/{name}_foot" class="foot" pos="{_f(0, 0, -l2)}"
                  size="{_f(rt.foot_radius)}" mass="{rt.calf_mass * 0.25}"
                  friction="{_f(rt.foot_friction, 0.02, 0.01)}" {leg_geom}/>
          </body>
        </body>
      </body>"""


def robot_xml(rid: str, rt: RobotType, start: tuple[float, float, float]) -> str:
    """Worldbody XML of one robot standing at ``start`` (x m, y m, yaw rad)."""
    x, y, yaw = start
    sx, sy, sz = rt.trunk_size
    legs = "".join(_leg_xml(rid, rt, leg) for leg in range(4))
    colour = "0.85 0.85 0.9 1" if rt.name == "xg" else "0.12 0.12 0.14 1"
    return f"""
    <body name="{rid}/trunk" pos="{_f(x, y, rt.stand_height)}" quat="{_f(*yaw_quat(yaw))}">
      <freejoint name="{rid}/root"/>
      <geom name="{rid}/trunk" type="box" size="{_f(sx / 2, sy / 2, sz / 2)}"
            mass="{rt.trunk_mass}" contype="{BIT_TRUNK}"
            conaffinity="{BIT_WORLD | BIT_TRUNK | BIT_LEG}" group="{GROUP_TRUNK}"
            rgba="{colour}"/>
      <site name="{rid}/imu" pos="0 0 0"/>{legs}
    </body>"""


def own_leg_pairs(rid: str) -> list[tuple[str, str]]:
    """Body pairs (trunk, thigh or calf) of robot ``rid`` that must never collide: a leg
    and its own trunk (MuJoCo filters only parent-child pairs by itself)."""
    return [(f"{rid}/trunk", f"{rid}/{name}_{part}") for name in LEG_NAMES for part in ("thigh", "calf")]


def _robot_excludes(rid: str) -> str:
    """``own_leg_pairs`` as MJCF excludes."""
    rows = [f'<exclude body1="{a}" body2="{b}"/>' for a, b in own_leg_pairs(rid)]
    return "\n    ".join(rows)


def _robot_actuators(rid: str, rt: RobotType) -> str:
    """Servo-PD torque actuators of one robot (gains set again at run time per mode)."""
    rows = []
    for name in LEG_NAMES:
        for j, joint in enumerate(JOINT_NAMES):
            kp, kd, tau = rt.kp[j], rt.kd[j], rt.torque_limit[j]
            rows.append(
                f'<general name="{rid}/{name}_{joint}" joint="{rid}/{name}_{joint}" '
                f'gainprm="{_f(kp)}" biasprm="{_f(0, -kp, -kd)}" biastype="affine" '
                f'forcelimited="true" forcerange="{_f(-tau, tau)}"/>'
            )
    return "\n    ".join(rows)


def _box_xml(name: str, box: Box) -> str:
    hx, hy = box.half_size
    cx, cy = box.centre
    return (
        f'<geom name="{name}" type="box" pos="{_f(cx, cy, box.height / 2)}" '
        f'size="{_f(hx, hy, box.height / 2)}" quat="{_f(*yaw_quat(box.yaw))}" '
        f'class="obstacle"/>'
    )


def _cylinder_xml(name: str, cyl: Cylinder) -> str:
    cx, cy = cyl.centre
    return (
        f'<geom name="{name}" type="cylinder" pos="{_f(cx, cy, cyl.height / 2)}" '
        f'size="{_f(cyl.radius, cyl.height / 2)}" class="obstacle"/>'
    )


def _moving_xml(name: str, mob: MovingObstacle) -> str:
    x, y = mob.waypoints[0]
    if mob.shape == "cylinder":
        geom = f'type="cylinder" size="{_f(mob.radius, mob.height / 2)}"'
    elif mob.shape == "box":
        geom = f'type="box" size="{_f(mob.half_size[0], mob.half_size[1], mob.height / 2)}"'
    else:
        raise ValueError(f"moving obstacle shape must be 'cylinder' or 'box', got {mob.shape!r}")
    return (
        f'<body name="{name}" mocap="true" pos="{_f(x, y, mob.height / 2)}">'
        f'<geom name="{name}" {geom} class="obstacle" rgba=".8 .4 .1 1"/></body>'
    )


def _wall_xml(scenario: Scenario) -> list[str]:
    """Four walls whose inner faces bound the arena."""
    w = scenario.world
    (ox, oy), (sx, sy) = w.origin, w.size
    t, h = w.wall_thickness, w.wall_height
    walls = [
        ((ox, oy + sy / 2 + t / 2), (sx / 2 + t, t / 2)),
        ((ox, oy - sy / 2 - t / 2), (sx / 2 + t, t / 2)),
        ((ox + sx / 2 + t / 2, oy), (t / 2, sy / 2)),
        ((ox - sx / 2 - t / 2, oy), (t / 2, sy / 2)),
    ]
    return [
        f'<geom name="wall/{i}" type="box" pos="{_f(cx, cy, h / 2)}" '
        f'size="{_f(hx, hy, h / 2)}" class="obstacle" rgba=".6 .6 .6 1"/>'
        for i, ((cx, cy), (hx, hy)) in enumerate(walls)
    ]


def scenario_xml(scenario: Scenario, physics: PhysicsConfig | None = None) -> str:
    """MJCF XML string of the whole scenario world with every robot at its start pose."""
    physics = physics or PhysicsConfig()
    w = scenario.world
    ids = scenario.robot_ids
    if len(set(ids)) != len(ids):
        raise ValueError(f"duplicate robot ids in scenario {scenario.name!r}")
    fx = w.size[0] / 2 + physics.floor_margin
    fy = w.size[1] / 2 + physics.floor_margin
    statics = _wall_xml(scenario) if w.walls else []
    statics += [_box_xml(f"box/{i}", b) for i, b in enumerate(w.boxes)]
    statics += [_cylinder_xml(f"cylinder/{i}", c) for i, c in enumerate(w.cylinders)]
    moving = [_moving_xml(f"moving/{i}", mob) for i, mob in enumerate(w.moving)]
    ours = [s for s in scenario.robots if robot_type(s.type).model is None]
    robots = [robot_xml(s.id, robot_type(s.type), s.start) for s in ours]
    excludes = [_robot_excludes(s.id) for s in ours]
    actuators = [_robot_actuators(s.id, robot_type(s.type)) for s in ours]
    nl = "\n    "
    return f"""<mujoco model={quoteattr("swarm-" + scenario.name)}>
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{_f(physics.timestep)}" integrator="implicitfast"
          iterations="{physics.iterations}" ls_iterations="{physics.ls_iterations}"/>
  <size memory="{max(8, 4 * len(ids))}M"/>
  <visual><global offwidth="640" offheight="480"/></visual>
  <default>
    <joint damping="0" armature="0"/>
    <geom condim="3"/>
    <default class="foot">
      <geom type="sphere" condim="3" solref="{_f(*physics.foot_solref)}"
            solimp="{_f(*physics.foot_solimp)}" rgba=".1 .1 .1 1"/>
    </default>
    <default class="obstacle">
      <geom contype="{BIT_WORLD}" conaffinity="0" group="{GROUP_OBSTACLE}" rgba=".5 .5 .55 1"/>
    </default>
  </default>
  <worldbody>
    <light pos="{_f(w.origin[0], w.origin[1], 20)}" dir="0 0 -1" directional="true"/>
    <geom name="floor" type="plane" pos="{_f(w.origin[0], w.origin[1], 0)}"
          size="{_f(fx, fy, 0.5)}" friction="{_f(physics.floor_friction, 0.005, 0.0001)}"
          contype="{BIT_WORLD}" conaffinity="{BIT_TRUNK | BIT_LEG}" group="{GROUP_FLOOR}"
          rgba=".75 .75 .7 1"/>
    {nl.join(statics)}
    {nl.join(moving)}
    {"".join(robots)}
  </worldbody>
  <contact>
    {nl.join(excludes)}
  </contact>
  <actuator>
    {nl.join(actuators)}
  </actuator>
</mujoco>
"""


def scenario_model(scenario: Scenario, physics: PhysicsConfig | None = None,
                   visual: bool = False) -> mujoco.MjModel:
    """The compiled world of ``scenario``: ``scenario_xml``, plus every robot whose type has a
    packaged model attached in scenario order (spawned at its type's standing height).
    ``visual``: those robots drawn with their meshes (for pictures; the physics is the same,
    building it takes longer)."""
    physics = physics or PhysicsConfig()
    xml = scenario_xml(scenario, physics)
    packaged = [s for s in scenario.robots if robot_type(s.type).model is not None]
    if not packaged:
        return mujoco.MjModel.from_xml_string(xml)
    from simhost import menagerie  # it imports this module's groups and collision bits

    spec = mujoco.MjSpec.from_string(xml)
    loaded: dict[str, mujoco.MjSpec] = {}
    for s in packaged:
        rt = robot_type(s.type)
        if rt.name not in loaded:
            loaded[rt.name] = menagerie.robot_spec(rt.model, visual)
            if visual:
                menagerie.share_meshes(spec, loaded[rt.name], rt.model, rt.name)
        menagerie.attach_robot(spec, loaded[rt.name], s.id, s.start, rt.stand_height)
        if visual:
            menagerie.link_meshes(spec, s.id, rt.name)
    return spec.compile()
