"""The simulated world: MuJoCo physics, every robot's gait controller, moving obstacles,
scans and ground truth, built from a ``Scenario``.

``World`` is a context manager and is single-threaded and deterministic: the same
scenario, configuration and command sequence give the same trajectory bit for bit.

Frames: positions in the world frame (m), orientations as quaternions (w, x, y, z) and
roll/pitch/yaw (rad, ZYX); velocities in the body frame (m/s), yaw rate rad/s.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import mujoco
import numpy as np

from scenarios.model import MovingObstacle, Scenario
from simhost.battery import BatteryBank, BatteryConfig, BatteryState
from simhost.gait import BodyObservation, GaitConfig, GaitController, ServoCommand, roll_pitch_yaw
from simhost.ground_truth import GroundTruth, GroundTruthConfig, GroundTruthSummary
from simhost.mjcf import PhysicsConfig, scenario_model
from simhost.protective_stop import Footprint
from simhost.robots import JOINT_NAMES, LEG_NAMES, robot_type
from simhost.scan import Scan, ScanConfig, Scanner

logger = logging.getLogger(__name__)

# Robots spawn this far (m) above their standing height so no foot starts inside the floor.
SPAWN_CLEARANCE_M = 0.002


@dataclass(frozen=True)
class WorldConfig:
    """Everything that configures a world besides the scenario.

    ``locomotion``: ``"legged"`` (default: real legs, real contacts, robots can fall) or
    ``"kinematic"`` (for very large fleets only: each base is moved directly along its
    slew-limited command, legs are animated by the same gait, contacts are detected but
    do not push anything, nobody falls, battery drains at idle).
    """

    physics: PhysicsConfig = field(default_factory=PhysicsConfig)
    gait: GaitConfig = field(default_factory=GaitConfig)
    scan: ScanConfig = field(default_factory=ScanConfig)
    ground_truth: GroundTruthConfig = field(default_factory=GroundTruthConfig)
    battery: BatteryConfig = field(default_factory=BatteryConfig)
    locomotion: str = "legged"


@dataclass(frozen=True)
class RobotState:
    """One robot's state, as its driver publishes it.

    ``position`` world m; ``quaternion`` (w, x, y, z) body→world; ``rpy`` rad;
    ``velocity`` body-frame linear velocity (vx, vy, vz) m/s; ``yaw_rate`` rad/s about world
    z; ``angular_velocity`` body frame rad/s; ``foot_contacts`` FL, FR, RL, RR;
    ``joint_positions``/``joint_velocities`` 12 values, legs FL, FR, RL, RR × hip, thigh,
    calf (rad, rad/s); ``error`` "none", "fallen" or "not-upright".
    """

    robot_id: str
    sim_time: float
    mode: str
    error: str
    position: tuple[float, float, float]
    quaternion: tuple[float, float, float, float]
    rpy: tuple[float, float, float]
    velocity: tuple[float, float, float]
    yaw_rate: float
    angular_velocity: tuple[float, float, float]
    foot_contacts: tuple[bool, bool, bool, bool]
    joint_positions: tuple[float, ...]
    joint_velocities: tuple[float, ...]
    battery: BatteryState


def quat_to_rot(quat: np.ndarray) -> np.ndarray:
    """Rotation matrices (N,3,3) body→world from unit quaternions (N,4) (w, x, y, z)."""
    w, x, y, z = quat[:, 0], quat[:, 1], quat[:, 2], quat[:, 3]
    return np.stack(
        (
            np.stack((1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)), -1),
            np.stack((2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)), -1),
            np.stack((2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)), -1),
        ),
        axis=1,
    )


def moving_obstacle_xy(mob: MovingObstacle, t: float) -> tuple[float, float]:
    """Position (m, world) of a moving obstacle at sim time t (s) along its waypoints."""
    pts = np.asarray(mob.waypoints, dtype=float)
    if mob.loop and len(pts) > 1:
        pts = np.vstack((pts, pts[:1]))
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    total = float(seg.sum())
    if len(pts) < 2 or total <= 0.0 or t <= mob.start_time_s:
        return float(pts[0, 0]), float(pts[0, 1])
    s = mob.speed * (t - mob.start_time_s)
    s = s % total if mob.loop else min(s, total)
    k = int(np.searchsorted(np.cumsum(seg), s, side="right"))
    k = min(k, len(seg) - 1)
    s0 = float(np.sum(seg[:k]))
    a = (s - s0) / seg[k] if seg[k] > 0 else 0.0
    p = pts[k] + (pts[k + 1] - pts[k]) * min(max(a, 0.0), 1.0)
    return float(p[0]), float(p[1])


def _geom_plan_points(model: mujoco.MjModel, data: mujoco.MjData, g: int) -> np.ndarray:
    """World points (K,3) m whose horizontal spread bounds geom ``g``: a box's corners, a
    capsule's or sphere's centres each pushed out by the radius along world x and y."""
    centre, rot, size = data.geom_xpos[g], data.geom_xmat[g].reshape(3, 3), model.geom_size[g]
    kind = model.geom_type[g]
    if kind == mujoco.mjtGeom.mjGEOM_BOX:
        signs = np.array([(a, b, c) for a in (-1, 1) for b in (-1, 1) for c in (-1, 1)], dtype=float)
        return centre + (signs * size) @ rot.T
    if kind == mujoco.mjtGeom.mjGEOM_CAPSULE or kind == mujoco.mjtGeom.mjGEOM_CYLINDER:
        centres, radius = centre + np.outer((-size[1], size[1]), rot[:, 2]), size[0]
    else:  # sphere, or anything else by its bounding sphere
        centres, radius = centre[None], float(model.geom_rbound[g])
    push = radius * np.array(((1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0)), dtype=float)
    return (centres[:, None, :] + push[None]).reshape(-1, 3)


class World:
    """MuJoCo world of N legged robots driven by their gait controllers."""

    def __init__(self, scenario: Scenario, config: WorldConfig | None = None):
        self.scenario = scenario
        self.cfg = config or WorldConfig()
        if self.cfg.locomotion not in ("legged", "kinematic"):
            raise ValueError(f"locomotion must be 'legged' or 'kinematic', got {self.cfg.locomotion!r}")
        self.kinematic = self.cfg.locomotion == "kinematic"
        self.robot_ids: tuple[str, ...] = scenario.robot_ids
        self._index = {rid: i for i, rid in enumerate(self.robot_ids)}
        self.types = [robot_type(s.type) for s in scenario.robots]
        self.model = scenario_model(scenario, self.cfg.physics)
        self.data = mujoco.MjData(self.model)
        self._resolve_indices()
        torque = np.array([t.actuation == "torque" for t in self.types], dtype=bool)
        self._servo_rows = np.flatnonzero(~torque)
        self._torque_rows = np.flatnonzero(torque)
        self._torque_pd: tuple[np.ndarray, ...] | None = None  # set at every control tick
        self._torque_act = self._act[self._torque_rows].ravel()
        self._torque_qpos = self._joint_qpos[self._torque_rows].ravel()
        self._torque_dof = self._joint_dof[self._torque_rows].ravel()
        self.gait = GaitController(self.types, self.cfg.gait)
        self.battery = BatteryBank(len(self.robot_ids), self.cfg.battery)
        self.dt = float(self.model.opt.timestep)
        self.steps_per_tick = max(1, round(1.0 / (self.cfg.gait.rate_hz * self.dt)))
        if abs(self.steps_per_tick * self.dt * self.cfg.gait.rate_hz - 1.0) > 1e-6:
            logger.warning("gait rate %.1f Hz is not a whole number of physics steps (dt %.4f s): "
                           "running it at %.1f Hz", self.cfg.gait.rate_hz, self.dt,
                           1.0 / (self.steps_per_tick * self.dt))
        self._steps = 0
        self._contacts: np.ndarray | None = None
        self._contacts_at = -1
        self._frames: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        self._frames_at = -1
        self._place_robots()
        self.gait.set_com_offset(self._standing_com())
        self._place_robots()
        self._footprints = self._standing_footprints()
        self.scanner = Scanner(self.model, self.data, self._trunk_body, self.cfg.scan, scenario.seed)
        self.ground_truth = GroundTruth(self.model, scenario, self.cfg.ground_truth)
        self._closed = False

    # ------------------------------------------------------------- set-up
    def _resolve_indices(self):
        m = self.model
        n = len(self.robot_ids)
        self._root_qpos = np.zeros(n, dtype=int)
        self._root_dof = np.zeros(n, dtype=int)
        self._joint_qpos = np.zeros((n, 12), dtype=int)
        self._joint_dof = np.zeros((n, 12), dtype=int)
        self._act = np.zeros((n, 12), dtype=int)
        self._trunk_body = np.zeros(n, dtype=int)
        self._foot_of_geom = np.full(m.ngeom, -1, dtype=int)
        floor = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "floor")
        self._floor_geom = floor
        for i, rid in enumerate(self.robot_ids):
            root = m.joint(f"{rid}/root")
            self._root_qpos[i] = root.qposadr[0]
            self._root_dof[i] = root.dofadr[0]
            self._trunk_body[i] = m.body(f"{rid}/trunk").id
            k = 0
            for leg, lname in enumerate(LEG_NAMES):
                self._foot_of_geom[m.geom(f"{rid}/{lname}_foot").id] = 4 * i + leg
                for jname in JOINT_NAMES:
                    j = m.joint(f"{rid}/{lname}_{jname}")
                    self._joint_qpos[i, k] = j.qposadr[0]
                    self._joint_dof[i, k] = j.dofadr[0]
                    self._act[i, k] = m.actuator(f"{rid}/{lname}_{jname}").id
                    k += 1
        self._moving_mocap = [
            m.body_mocapid[m.body(f"moving/{k}").id] for k in range(len(self.scenario.world.moving))
        ]

    def _standing_com(self) -> np.ndarray:
        """Whole-robot centres of mass (N,2) m in each body frame, current pose."""
        d = self.data
        com = d.subtree_com[self._trunk_body] - d.xpos[self._trunk_body]
        rot = d.xmat[self._trunk_body].reshape(-1, 3, 3)
        return np.einsum("nji,nj->ni", rot, com)[:, :2]

    def _standing_footprints(self) -> list[Footprint]:
        """Each robot's plan-view extent (trunk frame, m) in the standing pose: every
        collision geom of the robot, trunk and legs. Trotting swings the legs a few cm
        beyond it (the XG's rear knees about 3 cm); the protective stop's margin covers that."""
        m, d = self.model, self.data
        extents: list[list[np.ndarray]] = [[] for _ in self.robot_ids]
        robot_of_root = {int(b): i for i, b in enumerate(self._trunk_body)}
        for g in range(m.ngeom):
            i = robot_of_root.get(int(m.body_rootid[m.geom_bodyid[g]]))
            if i is not None:
                extents[i].append(_geom_plan_points(m, d, g))
        footprints = []
        for i, pts in enumerate(extents):
            body = self._trunk_body[i]
            local = (np.vstack(pts) - d.xpos[body]) @ d.xmat[body].reshape(3, 3)
            footprints.append(Footprint(front=float(local[:, 0].max()), rear=float(-local[:, 0].min()),
                                        half_width=float(np.abs(local[:, 1]).max())))
        return footprints

    def _place_robots(self):
        """Start poses: standing joint angles, feet just touching the floor."""
        q_stand = self.gait.standing_pose().reshape(len(self.robot_ids), 12)
        for i, spec in enumerate(self.scenario.robots):
            x, y, yaw = spec.start
            a = self._root_qpos[i]
            self.data.qpos[a : a + 3] = (x, y, self.types[i].stand_height + SPAWN_CLEARANCE_M)
            self.data.qpos[a + 3 : a + 7] = (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))
            self.data.qpos[self._joint_qpos[i]] = q_stand[i]
        self._move_obstacles(0.0)
        mujoco.mj_forward(self.model, self.data)

    # ------------------------------------------------------------ context
    def __enter__(self) -> "World":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        """Release the MuJoCo model and data."""
        if not self._closed:
            self._closed = True
            self.data = None  # type: ignore[assignment]
            self.model = None  # type: ignore[assignment]

    # ------------------------------------------------------------ control
    @property
    def time(self) -> float:
        """Simulated time (s)."""
        return self._steps * self.dt

    def index(self, robot_id: str) -> int:
        try:
            return self._index[robot_id]
        except KeyError:
            raise KeyError(f"no robot {robot_id!r} in this world") from None

    def set_command(self, robot_id: str, mode: str, vx: float = 0.0, vy: float = 0.0, wz: float = 0.0):
        """Command robot ``robot_id``: mode name and body-frame vx, vy (m/s), yaw rate wz (rad/s).

        Values are clamped to the gait's ``CommandLimits``; non-finite values become 0.
        """
        self.gait.set_command(self.index(robot_id), mode, vx, vy, wz)

    def step(self, duration_s: float) -> None:
        """Advance physics, gait controllers and moving obstacles by ``duration_s`` (s),
        rounded to whole physics steps."""
        n = max(0, int(round(duration_s / self.dt)))
        if self.kinematic:
            self._step_kinematic(n)
            return
        m, d = self.model, self.data
        has_moving = bool(self._moving_mocap)
        for _ in range(n):
            if self._steps % self.steps_per_tick == 0:
                self._control_tick()
            if has_moving:
                self._move_obstacles((self._steps + 1) * self.dt)
            if self._torque_pd is not None:
                self._apply_torque_pd()
            mujoco.mj_step(m, d)
            self._steps += 1
            self.ground_truth.on_physics_step(self.time, d)

    def _step_kinematic(self, n: int) -> None:
        """Kinematic mode: per control tick move bases along their references, pose the
        legs, then only detect contacts (no dynamics)."""
        m, d = self.model, self.data
        for _ in range(n):
            self._steps += 1
            if self._steps % self.steps_per_tick:
                continue
            tick_dt = self.steps_per_tick * self.dt
            obs = self._kinematic_observation()
            cmd = self.gait.update(self.time, tick_dt, obs)
            self.battery.update(np.zeros((len(self.robot_ids), 12)), np.zeros((len(self.robot_ids), 12)), tick_dt)
            v = self.gait.v_ref
            yaw = roll_pitch_yaw(obs.rot)[:, 2] + v[:, 2] * tick_dt / 2.0
            vx = np.cos(yaw) * v[:, 0] - np.sin(yaw) * v[:, 1]
            vy = np.sin(yaw) * v[:, 0] + np.cos(yaw) * v[:, 1]
            yaw_end = yaw + v[:, 2] * tick_dt / 2.0
            a = self._root_qpos
            d.qpos[a] += vx * tick_dt
            d.qpos[a + 1] += vy * tick_dt
            d.qpos[a + 2] = [t.stand_height for t in self.types]
            d.qpos[a + 3] = np.cos(yaw_end / 2.0)
            d.qpos[a + 4] = 0.0
            d.qpos[a + 5] = 0.0
            d.qpos[a + 6] = np.sin(yaw_end / 2.0)
            dof = self._root_dof
            d.qvel[dof], d.qvel[dof + 1], d.qvel[dof + 2] = vx, vy, 0.0
            d.qvel[dof + 3], d.qvel[dof + 4], d.qvel[dof + 5] = 0.0, 0.0, v[:, 2]
            d.qpos[self._joint_qpos] = cmd.q.reshape(-1, 12)
            d.qvel[self._joint_dof] = cmd.dq.reshape(-1, 12)
            self._move_obstacles(self.time)
            mujoco.mj_kinematics(m, d)
            mujoco.mj_collision(m, d)
            self._contacts_at = -1  # contacts changed within this step
            self.ground_truth.on_physics_step(self.time, d)
            self.ground_truth.on_tick(self.time, d.qpos[a[:, None] + np.arange(3)], self.gait.fallen,
                                      self._moving_positions(), d)

    def _kinematic_observation(self) -> BodyObservation:
        """What the gait would measure if it tracked perfectly (kinematic mode)."""
        obs = self._observe()
        obs.contact = ~self.gait.in_swing
        return obs

    def _observe(self) -> BodyObservation:
        d = self.data
        n = len(self.robot_ids)
        root = self._root_qpos[:, None] + np.arange(7)
        qroot = d.qpos[root]
        vroot = d.qvel[self._root_dof[:, None] + np.arange(6)]
        contact = self._foot_contacts()
        return BodyObservation(
            pos=qroot[:, :3].copy(),
            rot=quat_to_rot(qroot[:, 3:7]),
            vel=vroot[:, :3].copy(),
            omega=vroot[:, 3:6].copy(),
            q=d.qpos[self._joint_qpos].reshape(n, 4, 3),
            dq=d.qvel[self._joint_dof].reshape(n, 4, 3),
            contact=contact.copy(),
        )

    def _control_tick(self):
        d = self.data
        tick_dt = self.steps_per_tick * self.dt
        obs = self._observe()
        self.battery.update(
            d.actuator_force[self._act], d.qvel[self._joint_dof], tick_dt if self._steps else 0.0
        )
        cmd = self.gait.update(self.time, tick_dt, obs)
        if self._servo_rows.size:
            self._command_servos(cmd, self._servo_rows)
        if self._torque_rows.size:
            self._command_torque_pd(cmd, self._torque_rows)
        self.ground_truth.on_tick(self.time, obs.pos, self.gait.fallen, self._moving_positions(), d)

    def _command_servos(self, cmd: ServoCommand, rows: np.ndarray):
        """Servo actuators (our MJCF) of robots ``rows``: the physics runs the PD from gains
        and a set-point written here."""
        m, d = self.model, self.data
        kp = cmd.kp.reshape(-1, 12)[rows]
        kd = cmd.kd.reshape(-1, 12)[rows]
        act = self._act[rows]
        m.actuator_gainprm[act, 0] = kp
        m.actuator_biasprm[act, 1] = -kp
        m.actuator_biasprm[act, 2] = -kd
        # force = kp·(ctrl − q) − kd·q̇  ⇒  fold the velocity target and feed-forward into ctrl.
        extra = (cmd.tau + cmd.kd * cmd.dq).reshape(-1, 12)[rows]
        ctrl = cmd.q.reshape(-1, 12)[rows] + np.divide(extra, kp, out=np.zeros_like(extra), where=kp > 0)
        d.ctrl[act] = np.where(kp > 0, ctrl, 0.0)

    def _command_torque_pd(self, cmd: ServoCommand, rows: np.ndarray):
        """Torque motors of robots ``rows``: hold this tick's set-points and gains for the PD
        that ``_apply_torque_pd`` computes every physics step."""
        flat = [a.reshape(-1, 12)[rows].ravel() for a in (cmd.q, cmd.dq, cmd.tau, cmd.kp, cmd.kd)]
        self._torque_pd = tuple(flat)

    def _apply_torque_pd(self):
        """τ = kp·(q* − q) + kd·(q̇* − q̇) + τ_ff (N·m) on every torque motor, from the joint
        state of this physics step: the law the servo actuators run, at their rate (as a
        motor driver's own loop would), so the two actuations differ only in who computes
        it. The motors' ctrlrange clips τ to the torque limits."""
        q_des, dq_des, tau, kp, kd = self._torque_pd
        d = self.data
        q = d.qpos[self._torque_qpos]
        dq = d.qvel[self._torque_dof]
        d.ctrl[self._torque_act] = kp * (q_des - q) + kd * (dq_des - dq) + tau

    def _move_obstacles(self, t: float):
        for k, mob in enumerate(self.scenario.world.moving):
            x, y = moving_obstacle_xy(mob, t)
            self.data.mocap_pos[self._moving_mocap[k]] = (x, y, mob.height / 2)

    def _moving_positions(self) -> np.ndarray:
        """Current (x, y) of every moving obstacle (K,2) m."""
        if not self._moving_mocap:
            return np.zeros((0, 2))
        return self.data.mocap_pos[self._moving_mocap, :2].copy()

    def push(self, robot_id: str, delta_v: tuple[float, float, float]) -> None:
        """Shove a robot: add ``delta_v`` (m/s, world frame) to its trunk velocity at once
        (an impulse, e.g. to test fall detection and recovery)."""
        dof = self._root_dof[self.index(robot_id)]
        self.data.qvel[dof : dof + 3] += np.asarray(delta_v, dtype=float)

    # ------------------------------------------------------------ queries
    def robot_state(self, robot_id: str) -> RobotState:
        """Current state of one robot (see ``RobotState``)."""
        i = self.index(robot_id)
        d = self.data
        a = self._root_qpos[i]
        quat, rots, rpys = self._trunk_frames()
        rot = rots[i]
        dof = self._root_dof[i]
        v_world = d.qvel[dof : dof + 3]
        omega = d.qvel[dof + 3 : dof + 6]
        return RobotState(
            robot_id=robot_id,
            sim_time=self.time,
            mode=self.gait.mode_name(i),
            error=self.gait.error[i],
            position=tuple(d.qpos[a : a + 3].tolist()),
            quaternion=tuple(quat[i].tolist()),
            rpy=tuple(rpys[i].tolist()),
            velocity=tuple((rot.T @ v_world).tolist()),
            yaw_rate=float(rot[2] @ omega),
            angular_velocity=tuple(omega.tolist()),
            foot_contacts=tuple(self._foot_contacts()[i].tolist()),
            joint_positions=tuple(d.qpos[self._joint_qpos[i]].tolist()),
            joint_velocities=tuple(d.qvel[self._joint_dof[i]].tolist()),
            battery=self.battery.state(i),
        )

    def _trunk_frames(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Every trunk's unit quaternion (N,4), body→world rotation (N,3,3) and roll,
        pitch, yaw (N,3) rad, from qpos: computed once per physics step for all robots."""
        if self._frames_at != self._steps or self._frames is None:
            quat = self.data.qpos[self._root_qpos[:, None] + np.arange(3, 7)]
            rot = quat_to_rot(quat)
            self._frames = (quat, rot, roll_pitch_yaw(rot))
            self._frames_at = self._steps
        return self._frames

    def _foot_contacts(self) -> np.ndarray:
        """(N,4) feet touching the floor now (cached per physics step)."""
        if self._contacts_at == self._steps and self._contacts is not None:
            return self._contacts
        d = self.data
        contact = np.zeros(4 * len(self.robot_ids), dtype=bool)
        if d.ncon:
            g = d.contact.geom[: d.ncon]
            feet = np.where(g[:, 0] == self._floor_geom, self._foot_of_geom[g[:, 1]],
                            np.where(g[:, 1] == self._floor_geom, self._foot_of_geom[g[:, 0]], -1))
            contact[feet[feet >= 0]] = True
        self._contacts = contact.reshape(-1, 4)
        self._contacts_at = self._steps
        return self._contacts

    def footprint(self, robot_id: str) -> Footprint:
        """The robot's standing plan-view extent about its trunk centre (body frame, m)."""
        return self._footprints[self.index(robot_id)]

    def poses(self) -> np.ndarray:
        """(N,3) array of (x m, y m, yaw rad) of every robot, world frame."""
        q = self.data.qpos[self._root_qpos[:, None] + np.arange(7)]
        yaw = roll_pitch_yaw(quat_to_rot(q[:, 3:7]))[:, 2]
        return np.column_stack((q[:, 0], q[:, 1], yaw))

    def scan(self, robot_id: str) -> Scan:
        """LiDAR-like 360° scan of one robot (see ``simhost.scan``)."""
        i = self.index(robot_id)
        return self.scanner.scan(i, self.time)

    def ground_truth_summary(self) -> GroundTruthSummary:
        """What the benchmarks score, from the start until now."""
        return self.ground_truth.summary(self.time)
