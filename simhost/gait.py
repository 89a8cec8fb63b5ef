"""Low-level locomotion controller of the simulated XG: a trotting gait on real legs.

One ``GaitController`` drives every robot of a world at once (numpy over robots and legs).
Per control tick it turns a body-frame velocity command into servo set-points:

1. clamp the command to the limits, then slew-limit it (without slew limits robots fall);
2. an integral trim adds the low-passed velocity error to the gait velocity, so the
   *measured* velocity converges to the command;
3. trot: diagonal pairs (FL+RR, FR+RL) alternate; stance feet move backwards under the
   body at the gait velocity (and rotate for the yaw rate), swing feet fly to a
   Raibert touchdown point (neutral point + half the stance travel + a velocity-error
   term) along a smooth arc;
4. body levelling: foot heights are corrected with roll, pitch and their rates, and with
   the trunk height error;
5. analytic leg IK gives joint targets; stance legs get a gravity feed-forward torque
   (J^T of their share of the weight); the actuators' servo PD (physics rate) tracks them.

Modes: ``stand``, ``walk``, ``damp`` (zero stiffness, joint damping only),
``stand-up`` (fold, then rise), ``stand-down`` (lower to lying and stay),
``recovery`` (after a fall: damp, fold, stand up if upright). Falls are detected from trunk
tilt and height and reported with error code ``fallen``.

Frames: command and velocities in the body frame (x forward, y left, z up); the gait
works in the *heading frame* (yaw-only, at the trunk centre) and treats it as the body
frame for the legs, the levelling terms correcting for roll and pitch. Units m, rad, s.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from enum import IntEnum

import numpy as np

from simhost import kinematics
from simhost.robots import LEG_FRONT, LEG_SIDE, RobotType

logger = logging.getLogger(__name__)

GRAVITY = 9.81


class Mode(IntEnum):
    """Locomotion modes (the wire names are ``MODE_NAMES``)."""

    DAMP = 0
    STAND = 1
    WALK = 2
    STAND_UP = 3
    STAND_DOWN = 4
    RECOVERY = 5


MODE_NAMES = {
    Mode.DAMP: "damp",
    Mode.STAND: "stand",
    Mode.WALK: "walk",
    Mode.STAND_UP: "stand-up",
    Mode.STAND_DOWN: "stand-down",
    Mode.RECOVERY: "recovery",
}
MODE_BY_NAME = {name: mode for mode, name in MODE_NAMES.items()}

ERROR_NONE = "none"
ERROR_FALLEN = "fallen"
ERROR_NOT_UPRIGHT = "not-upright"  # fallen on its side/back: cannot self-right


@dataclass(frozen=True)
class CommandLimits:
    """Body-frame command limits: |vx| ≤ max_vx forward (max_vx_back backward) m/s,
    |vy| ≤ max_vy m/s, |wz| ≤ max_wz rad/s; slew limits are the accelerations (m/s², rad/s²)
    the reference may change with."""

    max_vx: float = 1.0
    max_vx_back: float = 0.5
    max_vy: float = 0.3
    max_wz: float = 1.5
    accel_x: float = 1.0
    accel_y: float = 0.6
    accel_wz: float = 2.5


@dataclass(frozen=True)
class GaitConfig:
    """Parameters of the trotting controller (defaults tuned for both robot types).

    Timing: ``rate_hz`` control rate (the physics dt is separate, ``PhysicsConfig``);
    ``period_s`` trot cycle (s); ``duty`` stance fraction; ``swing_height`` m;
    ``swing_arrive`` fraction of the swing at which the foot is over its touchdown point
    (it then only descends).

    Foot placement: ``raibert_gain`` s (touchdown shift per m/s of velocity error);
    ``neutral_from_measured`` takes the Raibert neutral point from the measured rather than
    the commanded velocity (much more stable); ``centripetal_gain`` scales the turning
    shift k·(h/g)·(v × ω); ``stance_from_measured`` anchors each stance where the foot
    actually landed; ``raibert_filter_s`` low-pass time constant (s) of the velocity used.

    Velocity trim: ``trim_gain`` 1/s, ``trim_limit`` (m/s, m/s, rad/s), on the velocity
    low-passed with ``velocity_filter_s``; bled off with ``trim_release_s`` when not walking.

    Body: ``level_gain`` (dimensionless, on roll/pitch rad → foot height per m of lever),
    ``level_rate_gain`` s on roll/pitch rates, ``level_integral_gain`` 1/s and
    ``level_integral_limit`` rad of their integral (removes steady lean in turns);
    ``height_gain`` on the trunk height error; ``max_joint_speed`` rad/s clip.

    Falls and sequences: a fall is tilt above ``fall_tilt`` rad or the trunk below
    ``fall_height_fraction`` of the standing height for ``fall_confirm_s`` s (watched in
    stand and walk); ``auto_recovery`` starts ``recovery`` on a fall (else ``damp``);
    durations ``stand_up_s``, ``fold_s``, ``stand_down_s``, ``recovery_damp_s``,
    ``recovery_retry_s``; ``upright_tilt`` rad is the most tilt a stand-up is tried from;
    ``damp_kd`` N·m·s/rad in damp. A standing robot stops stepping once its reference is
    below ``stop_speed`` (m/s, rad/s) and its trim below ``stop_trim``.
    """

    rate_hz: float = 100.0
    period_s: float = 0.26
    duty: float = 0.5
    swing_height: float = 0.07
    raibert_gain: float = 0.1
    centripetal_gain: float = 0.5
    neutral_from_measured: bool = True
    stance_from_measured: bool = True
    trim_gain: float = 1.5
    trim_limit: tuple[float, float, float] = (0.6, 0.3, 0.8)
    velocity_filter_s: float = 0.2
    raibert_filter_s: float = 0.03
    level_gain: float = 0.3
    level_rate_gain: float = 0.05
    level_integral_gain: float = 5.0
    level_integral_limit: float = 0.3
    height_gain: float = 0.5
    max_joint_speed: float = 25.0
    fall_tilt: float = 0.9
    fall_height_fraction: float = 0.5
    fall_confirm_s: float = 0.1
    auto_recovery: bool = True
    stand_up_s: float = 1.2
    fold_s: float = 0.8
    stand_down_s: float = 1.2
    recovery_damp_s: float = 1.0
    recovery_retry_s: float = 3.0
    upright_tilt: float = 0.5
    damp_kd: float = 1.0
    stop_speed: float = 0.02
    stop_trim: float = 0.1
    trim_release_s: float = 0.5
    swing_arrive: float = 0.8
    limits: CommandLimits = field(default_factory=CommandLimits)


@dataclass
class BodyObservation:
    """What the controller measures, N robots.

    ``pos`` (N,3) world m; ``rot`` (N,3,3) body→world; ``vel`` (N,3) world m/s;
    ``omega`` (N,3) body-frame angular velocity rad/s; ``q``/``dq`` (N,4,3) joint angles
    rad / rates rad/s; ``contact`` (N,4) feet touching the floor.
    """

    pos: np.ndarray
    rot: np.ndarray
    vel: np.ndarray
    omega: np.ndarray
    q: np.ndarray
    dq: np.ndarray
    contact: np.ndarray


@dataclass
class ServoCommand:
    """Servo set-points (N,4,3): torque = kp·(q − q_meas) + kd·(dq − dq_meas) + tau, clipped."""

    q: np.ndarray
    dq: np.ndarray
    tau: np.ndarray
    kp: np.ndarray
    kd: np.ndarray


def roll_pitch_yaw(rot: np.ndarray) -> np.ndarray:
    """ZYX Euler angles (N,3) rad (roll about x, pitch about y, yaw about z) of rot (N,3,3)."""
    roll = np.arctan2(rot[:, 2, 1], rot[:, 2, 2])
    pitch = -np.arcsin(np.clip(rot[:, 2, 0], -1.0, 1.0))
    yaw = np.arctan2(rot[:, 1, 0], rot[:, 0, 0])
    return np.stack((roll, pitch, yaw), axis=-1)


def _smoothstep(s: np.ndarray) -> np.ndarray:
    """0→1 with zero slope at both ends."""
    s = np.clip(s, 0.0, 1.0)
    return s * s * (3.0 - 2.0 * s)


class GaitController:
    """Trotting controller for N robots (see module docstring)."""

    def __init__(self, types: list[RobotType], config: GaitConfig | None = None):
        self.cfg = config or GaitConfig()
        self.types = list(types)
        n = self.n = len(types)
        self.geom = kinematics.LegGeometry.from_types(self.types)
        self.mass = np.array([t.total_mass for t in types])
        self.stand_height = np.array([t.stand_height for t in types])
        self.foot_radius = np.array([t.foot_radius for t in types])
        self.kp = np.array([[t.kp] * 4 for t in types])
        self.kd = np.array([[t.kd] * 4 for t in types])
        self.q_lower = np.array([[t.joint_lower] * 4 for t in types])
        self.q_upper = np.array([[t.joint_upper] * 4 for t in types])
        front, side = np.asarray(LEG_FRONT), np.asarray(LEG_SIDE)
        width = np.array(
            [t.hip_offset[1] + t.abduction_length + t.stance_widen for t in types]
        )
        hip_x = np.array([t.hip_offset[0] for t in types])
        # Neutral foot positions (N,4,2) in the heading frame.
        self.nominal_xy = np.stack((front * hip_x[:, None], side * width[:, None]), axis=-1)
        self._hip_footprint = self.nominal_xy.copy()
        self.q_stand = kinematics.inverse(self._nominal_feet(), self.geom)
        self.q_lie = np.broadcast_to(np.array([0.0, 1.15, -2.65]), (n, 4, 3)).copy()
        self.q_lie = np.clip(self.q_lie, self.q_lower, self.q_upper)
        # Per-robot state.
        self.mode = np.full(n, int(Mode.STAND))
        self.error = [ERROR_NONE] * n
        self.cmd = np.zeros((n, 3))
        self.v_ref = np.zeros((n, 3))
        self.trim = np.zeros((n, 3))
        self.v_filt = np.zeros((n, 3))
        self.v_fast = np.zeros((n, 3))
        self.v_ref_filt = np.zeros((n, 3))  # reference through the measurement's filter
        self.att_int = np.zeros((n, 2))
        self.phase = np.zeros(n)
        self.stepping = np.zeros(n, dtype=bool)
        self.in_swing = np.zeros((n, 4), dtype=bool)
        self.foot_xy = self.nominal_xy.copy()
        self.swing_start = self.nominal_xy.copy()
        self.mode_t0 = np.zeros(n)
        self.q_from = self.q_stand.copy()
        self.stage = np.zeros(n, dtype=int)  # sub-stage of stand-up / recovery sequences
        self.fall_timer = np.zeros(n)
        self.fallen = np.zeros(n, dtype=bool)
        self.plan_prev: np.ndarray | None = None  # planned feet (N,4,3) of the last tick
        self._q_from_pending: set[int] = set()
        self.time = 0.0

    def set_com_offset(self, com_xy: np.ndarray):
        """Centre the neutral footprint under each robot's centre of mass.

        ``com_xy`` (N,2) m: whole-robot CoM in the body frame when standing. The XG's
        knees point backwards, so its CoM sits a few cm behind the trunk centre; a
        footprint centred on the hips would make it fall backwards every stride.
        """
        self.nominal_xy = self._hip_footprint + np.asarray(com_xy, dtype=float)[:, None, :]
        self.q_stand = kinematics.inverse(self._nominal_feet(), self.geom)
        self.foot_xy = self.nominal_xy.copy()
        self.swing_start = self.nominal_xy.copy()

    # ----------------------------------------------------------------- commands
    def clamp(self, vx: float, vy: float, wz: float) -> np.ndarray:
        """Clamp a body-frame command (m/s, m/s, rad/s) to the limits; NaN → 0."""
        lim = self.cfg.limits
        # Plain floats: every driver cycle of every robot comes here (np.clip per value cost
        # more than the rest of the command path); min(max()) is np.clip for a number.
        vx, vy, wz = (c if math.isfinite(c) else 0.0 for c in (float(vx), float(vy), float(wz)))
        return np.array([min(max(vx, -lim.max_vx_back), lim.max_vx),
                         min(max(vy, -lim.max_vy), lim.max_vy),
                         min(max(wz, -lim.max_wz), lim.max_wz)])

    def set_command(self, i: int, mode: str, vx: float = 0.0, vy: float = 0.0, wz: float = 0.0):
        """Request ``mode`` (a name in ``MODE_BY_NAME``) and a velocity for robot i.

        Velocities apply in ``walk`` only. ``walk``/``stand`` are honoured only while the
        robot is standing or walking (a lying or fallen robot needs ``stand-up`` or
        ``recovery`` first); ``stand-up``, ``stand-down``, ``damp`` and ``recovery`` start
        their sequence when requested in a different mode.
        """
        try:
            want = MODE_BY_NAME[mode]
        except KeyError:
            raise ValueError(f"unknown mode {mode!r}; known: {sorted(MODE_BY_NAME)}") from None
        cur = Mode(int(self.mode[i]))
        self.cmd[i] = self.clamp(vx, vy, wz) if want == Mode.WALK else 0.0
        if want == cur:
            return
        if want in (Mode.WALK, Mode.STAND):
            if cur in (Mode.WALK, Mode.STAND):
                self.mode[i] = int(want)
            return
        if want == Mode.STAND_DOWN and cur not in (Mode.WALK, Mode.STAND):
            return
        self._enter(i, want)

    def _enter(self, i: int, mode: Mode):
        """Switch robot i to ``mode`` and start its sequence timer."""
        logger.debug("robot %d: %s → %s", i, MODE_NAMES[Mode(int(self.mode[i]))], MODE_NAMES[mode])
        self.mode[i] = int(mode)
        self.mode_t0[i] = self.time
        self.stage[i] = 0
        self._q_from_pending.add(i)  # start the sequence from the measured joints
        if mode in (Mode.STAND, Mode.WALK):
            self._reset_gait(i)

    def _reset_gait(self, i: int):
        """Standing still on the neutral footprint, no trim, not stepping."""
        self.v_ref[i] = 0.0
        self.v_ref_filt[i] = 0.0
        self.trim[i] = 0.0
        self.stepping[i] = False
        self.in_swing[i] = False
        self.foot_xy[i] = self.nominal_xy[i]
        self.swing_start[i] = self.nominal_xy[i]

    # -------------------------------------------------------------------- update
    def _nominal_feet(self) -> np.ndarray:
        """Neutral foot-centre positions (N,4,3) in the body frame, standing."""
        z = -(self.stand_height - self.foot_radius)
        return np.concatenate(
            (self.nominal_xy, np.broadcast_to(z[:, None, None], (self.n, 4, 1))), axis=-1
        )

    def update(self, t: float, dt: float, obs: BodyObservation) -> ServoCommand:
        """One control tick at sim time t (s), dt (s) since the last: servo set-points."""
        self.time = t
        for i in self._q_from_pending:
            self.q_from[i] = obs.q[i]
        self._q_from_pending.clear()
        rpy = roll_pitch_yaw(obs.rot)
        self._detect_falls(obs, rpy, dt)
        v_head, wz = self._measure(obs, rpy)
        v_meas = np.concatenate((v_head, wz[:, None]), axis=1)
        self.v_filt += (v_meas - self.v_filt) * min(1.0, dt / self.cfg.velocity_filter_s)
        self.v_fast += (v_meas - self.v_fast) * min(1.0, dt / self.cfg.raibert_filter_s)

        q_des = self.q_stand.copy()
        kp = self.kp.copy()
        kd = self.kd.copy()
        tau = np.zeros((self.n, 4, 3))
        dq_des = np.zeros((self.n, 4, 3))
        loco = (self.mode == Mode.WALK) | (self.mode == Mode.STAND)
        if loco.any():
            self._locomotion(loco, obs, rpy, dt, q_des, dq_des, tau)
        self._sequences(obs, rpy, q_des, kp, kd)
        q_des = np.clip(q_des, self.q_lower, self.q_upper)

        bad = ~(np.isfinite(q_des).all(axis=(1, 2)) & np.isfinite(dq_des).all(axis=(1, 2))
                & np.isfinite(tau).all(axis=(1, 2)))
        for i in np.flatnonzero(bad):
            # Never let a NaN reach the motors: go limp and report it.
            logger.error("robot %d: non-finite servo target, switching to damp", i)
            self._enter(i, Mode.DAMP)
            q_des[i], dq_des[i], tau[i] = obs.q[i], 0.0, 0.0
            q_des[i] = np.nan_to_num(q_des[i])
        damp = self.mode == Mode.DAMP
        cmd = ServoCommand(q=q_des, dq=dq_des, tau=tau, kp=kp, kd=kd)
        cmd.kp[damp] = 0.0
        cmd.kd[damp] = self.cfg.damp_kd
        cmd.tau[damp] = 0.0
        return cmd

    def _measure(self, obs: BodyObservation, rpy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Heading-frame horizontal velocity (N,2) m/s and world yaw rate (N,) rad/s."""
        c, s = np.cos(rpy[:, 2]), np.sin(rpy[:, 2])
        vx = c * obs.vel[:, 0] + s * obs.vel[:, 1]
        vy = -s * obs.vel[:, 0] + c * obs.vel[:, 1]
        wz = np.einsum("nj,nj->n", obs.rot[:, 2, :], obs.omega)
        return np.stack((vx, vy), axis=-1), wz

    def _detect_falls(self, obs: BodyObservation, rpy: np.ndarray, dt: float):
        """Flag robots whose trunk is tilted or low for ``fall_confirm_s`` (walk/stand only)."""
        cfg = self.cfg
        tilt = np.arccos(np.clip(obs.rot[:, 2, 2], -1.0, 1.0))
        low = obs.pos[:, 2] < cfg.fall_height_fraction * self.stand_height
        watching = (self.mode == Mode.WALK) | (self.mode == Mode.STAND)
        bad = watching & ((tilt > cfg.fall_tilt) | low)
        self.fall_timer = np.where(bad, self.fall_timer + dt, 0.0)
        for i in np.flatnonzero(self.fall_timer >= cfg.fall_confirm_s):
            logger.info("robot %d fell (tilt %.2f rad, height %.2f m)", i, tilt[i], obs.pos[i, 2])
            self.fallen[i] = True
            self.error[i] = ERROR_FALLEN
            self.fall_timer[i] = 0.0
            self._enter(i, Mode.RECOVERY if cfg.auto_recovery else Mode.DAMP)

    def _slew(self, dt: float):
        """Move the velocity reference toward the command at the acceleration limits."""
        lim = self.cfg.limits
        step = np.array([lim.accel_x, lim.accel_y, lim.accel_wz]) * dt
        target = np.where((self.mode == Mode.WALK)[:, None], self.cmd, 0.0)
        self.v_ref += np.clip(target - self.v_ref, -step, step)

    def _locomotion(self, loco, obs, rpy, dt, q_des, dq_des, tau):
        """Trot (or stand still) for the robots in ``loco``: writes q_des, dq_des, tau in place."""
        cfg = self.cfg
        self._slew(dt)
        walking = loco & (self.mode == Mode.WALK)
        # Compare like with like: the reference delayed by the same low-pass as the
        # measurement, so slewing does not wind the trim up (overshoot, oscillation).
        self.v_ref_filt += (self.v_ref - self.v_ref_filt) * min(1.0, dt / cfg.velocity_filter_s)
        err = self.v_ref_filt - self.v_filt
        moving = walking & self.stepping
        self.trim[moving] += cfg.trim_gain * err[moving] * dt
        self.trim = np.clip(self.trim, -np.asarray(cfg.trim_limit), np.asarray(cfg.trim_limit))
        self.trim[~walking] *= np.exp(-dt / cfg.trim_release_s)
        v_gait = self.v_ref + self.trim

        # Start stepping on walk; stop at a touchdown once a standing robot is still.
        start = walking & ~self.stepping
        self.phase[start] = cfg.duty
        self.stepping |= walking
        still = np.all(np.abs(self.v_ref) < cfg.stop_speed, axis=1) & np.all(
            np.abs(self.trim) < cfg.stop_trim, axis=1
        )
        old_phase = self.phase.copy()
        self.phase[self.stepping & loco] += dt / cfg.period_s
        crossed = np.floor(2.0 * self.phase) > np.floor(2.0 * old_phase)
        stop = loco & ~walking & self.stepping & still & crossed
        self.phase %= 1.0
        self.stepping &= ~stop
        self.in_swing[stop] = False

        offsets = np.array([0.0, 0.5, 0.5, 0.0])  # FL, FR, RL, RR: diagonal pairs
        psi = (self.phase[:, None] + offsets) % 1.0
        swing = (psi >= cfg.duty) & self.stepping[:, None] & loco[:, None]
        lift = swing & ~self.in_swing
        self.swing_start[lift] = self.foot_xy[lift]
        # Stance starts where the foot actually landed: pulling it to the planned spot
        # would push the body (a bias of tenths of m/s in the in-place trot).
        land = ~swing & self.in_swing
        if cfg.stance_from_measured and land.any():
            landed = kinematics.forward(obs.q, self.geom)[land][:, :2]
            if self.plan_prev is not None:  # no velocity spike from the re-anchoring
                self.plan_prev[land, :2] += landed - self.foot_xy[land]
            self.foot_xy[land] = landed
        self.in_swing = swing

        # Stance feet slide back under the body (and rotate against the yaw rate).
        wz = v_gait[:, 2:3]
        px, py = self.foot_xy[..., 0], self.foot_xy[..., 1]
        vel_x = -(v_gait[:, 0:1] - wz * py)
        vel_y = -(v_gait[:, 1:2] + wz * px)
        stance = loco[:, None] & ~swing & self.stepping[:, None]
        self.foot_xy[..., 0] += np.where(stance, vel_x * dt, 0.0)
        self.foot_xy[..., 1] += np.where(stance, vel_y * dt, 0.0)

        # Swing feet fly to the Raibert touchdown point.
        t_stance = cfg.duty * cfg.period_s
        ang = v_gait[:, 2] * t_stance / 2.0
        ca, sa = np.cos(ang)[:, None], np.sin(ang)[:, None]
        nx, ny = self.nominal_xy[..., 0], self.nominal_xy[..., 1]
        # Raibert: neutral point from the measured velocity, plus velocity-error feedback.
        v_neutral = self.v_fast[:, :2] if cfg.neutral_from_measured else v_gait[:, :2]
        v_err = self.v_fast[:, :2] - v_gait[:, :2]
        turn = cfg.centripetal_gain * (self.stand_height / GRAVITY)[:, None] * self.v_ref[:, 2:3]
        tx = (ca * nx - sa * ny + v_neutral[:, 0:1] * t_stance / 2.0
              + cfg.raibert_gain * v_err[:, 0:1] + turn * self.v_ref[:, 1:2])
        ty = (sa * nx + ca * ny + v_neutral[:, 1:2] * t_stance / 2.0
              + cfg.raibert_gain * v_err[:, 1:2] - turn * self.v_ref[:, 0:1])
        s = np.clip((psi - cfg.duty) / (1.0 - cfg.duty), 0.0, 1.0)
        blend = _smoothstep(np.clip(s / cfg.swing_arrive, 0.0, 1.0))  # over the spot early
        target = np.stack((tx, ty), axis=-1)
        flown = self.swing_start + (target - self.swing_start) * blend[..., None]
        self.foot_xy = np.where(swing[..., None], flown, self.foot_xy)
        bump = np.where(swing, cfg.swing_height * np.sin(np.pi * s), 0.0)

        # Heights with levelling and height feedback.
        lim = cfg.level_integral_limit
        self.att_int[loco] = np.clip(self.att_int[loco] + cfg.level_integral_gain * rpy[loco, :2] * dt, -lim, lim)
        self.att_int[~loco] = 0.0
        roll = cfg.level_gain * rpy[:, 0:1] + self.att_int[:, 0:1]
        pitch = cfg.level_gain * rpy[:, 1:2] + self.att_int[:, 1:2]
        x, y = self.foot_xy[..., 0], self.foot_xy[..., 1]
        level = (roll * y - pitch * x) + cfg.level_rate_gain * (
            obs.omega[:, 0:1] * y - obs.omega[:, 1:2] * x
        )
        h = self.stand_height[:, None]
        h_err = h - obs.pos[:, 2:3]
        z_plan = -(h - self.foot_radius[:, None]) + bump
        z = z_plan + level - cfg.height_gain * h_err
        feet = np.concatenate((self.foot_xy, z[..., None]), axis=-1)
        q_loco = kinematics.inverse(feet, self.geom)
        q_des[loco] = q_loco[loco]

        # Joint velocity targets from the *planned* foot motion only: differentiating the
        # feedback terms would turn measurement noise into torque chatter.
        plan = np.concatenate((self.foot_xy, z_plan[..., None]), axis=-1)
        jac = kinematics.jacobian(obs.q, self.geom)
        if self.plan_prev is not None:
            foot_vel = (plan - self.plan_prev) / dt
            jac_reg = jac + 1e-3 * np.eye(3)
            qd = np.linalg.solve(jac_reg, foot_vel[..., None])[..., 0]
            qd = np.clip(qd, -cfg.max_joint_speed, cfg.max_joint_speed)
            dq_des[loco] = qd[loco]
        self.plan_prev = plan

        # Gravity feed-forward on stance legs: τ = Jᵀ f, f = the foot's push on the floor.
        support = loco[:, None] & ~swing
        n_support = np.maximum(support.sum(axis=1, keepdims=True), 1)
        f_world = np.zeros((self.n, 4, 3))
        f_world[..., 2] = np.where(support, -self.mass[:, None] * GRAVITY / n_support, 0.0)
        f_body = np.einsum("nji,nkj->nki", obs.rot, f_world)
        tau_ff = np.einsum("nkji,nkj->nki", jac, f_body)
        tau[loco] = tau_ff[loco]

    def _sequences(self, obs, rpy, q_des, kp, kd):
        """Joint-space sequences: stand-up, stand-down, recovery (writes q_des in place)."""
        cfg = self.cfg
        tilt = np.arccos(np.clip(obs.rot[:, 2, 2], -1.0, 1.0))
        for i in np.flatnonzero(self.mode >= Mode.STAND_UP):
            mode = Mode(int(self.mode[i]))
            age = self.time - self.mode_t0[i]
            if mode == Mode.STAND_DOWN:
                a = _smoothstep(np.asarray(age / cfg.stand_down_s))
                q_des[i] = self.q_from[i] + (self.q_lie[i] - self.q_from[i]) * a
                continue
            if mode == Mode.RECOVERY and self.stage[i] == 0:
                # Go limp first (ride the fall out), then fold.
                kp[i] = 0.0
                kd[i] = cfg.damp_kd
                q_des[i] = obs.q[i]
                if age >= cfg.recovery_damp_s:
                    self._next_stage(i, obs)
                continue
            # stand-up: stage 0 fold, 1 rise; recovery: stage 1 fold, 2 rise.
            fold_stage = 0 if mode == Mode.STAND_UP else 1
            if self.stage[i] == fold_stage:
                a = _smoothstep(np.asarray(age / cfg.fold_s))
                q_des[i] = self.q_from[i] + (self.q_lie[i] - self.q_from[i]) * a
                if age >= cfg.fold_s:
                    if tilt[i] < cfg.upright_tilt:
                        self._next_stage(i, obs)
                    elif mode == Mode.RECOVERY:
                        # On its side or back: no self-righting; go limp and try again later.
                        self.error[i] = ERROR_NOT_UPRIGHT
                        self.stage[i] = 0
                        self.mode_t0[i] = self.time + cfg.recovery_retry_s - cfg.recovery_damp_s
                    else:
                        self._enter(i, Mode.DAMP)
            else:
                a = _smoothstep(np.asarray(age / cfg.stand_up_s))
                q_des[i] = self.q_lie[i] + (self.q_stand[i] - self.q_lie[i]) * a
                if age >= cfg.stand_up_s:
                    if tilt[i] < cfg.upright_tilt:
                        self.fallen[i] = False
                        self.error[i] = ERROR_NONE
                    self._enter(i, Mode.STAND)

    def _next_stage(self, i: int, obs: BodyObservation):
        """Advance robot i's sequence, starting the next stage from the measured joints."""
        self.stage[i] += 1
        self.mode_t0[i] = self.time
        self.q_from[i] = obs.q[i]

    # ------------------------------------------------------------------ queries
    def mode_name(self, i: int) -> str:
        return MODE_NAMES[Mode(int(self.mode[i]))]

    def standing_pose(self) -> np.ndarray:
        """Joint angles (N,4,3) rad of the standing pose."""
        return self.q_stand.copy()
