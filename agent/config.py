"""Controller parameters: one frozen dataclass with documented defaults and units.

Scenario files carry a ``controller`` table whose keys override these defaults
(:meth:`ControllerConfig.from_overrides`). Frames: world frame; units m, rad, s.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, Mapping

from scenarios.model import ROBOT_FOOTPRINTS


@dataclass(frozen=True)
class ControllerConfig:
    """All parameters of one robot's controller (nominal state, MPC-CLF, filter, deadlock)."""

    # --- timing / horizon ------------------------------------------------------------
    dt: float = 0.1
    """Control period and MPC discretisation step, s."""
    horizon: int = 12
    """MPC horizon, steps (>= 10)."""

    # --- limits of the planning model (paper eq. 1) ------------------------------------
    v_min: float = 0.0
    """Lowest forward speed, m/s (0: the planner never reverses)."""
    v_max: float = 0.8
    """Highest forward speed, m/s."""
    a_min: float = -1.0
    """Strongest deceleration, m/s^2 (negative). The legged robot's locomotion slews its
    forward-speed reference at 1.0 m/s^2 (simhost.gait.CommandLimits.accel_x): a plan
    braking harder is not what the robot does, and the filter's braking barrier would
    promise stops the robot cannot make."""
    a_max: float = 1.0
    """Strongest acceleration, m/s^2 (the locomotion's slew limit, as a_min)."""
    omega_max: float = 1.5
    """Yaw-rate bound |omega| <= omega_max, rad/s (the locomotion's max_wz)."""
    yaw_accel_max: float = 0.0
    """When > 0, the yaw-rate command changes by at most yaw_accel_max*dt per tick, rad/s^2
    (in the MPC, the filter's box and the command), like the locomotion's own yaw slew
    (CommandLimits.accel_wz = 2.5). 0 (default) leaves the slew to the robot: limited here
    too, it leaves the filter too little steering to get round obstacles and the formation
    jams (measurements in the README, "The controller, as built")."""

    # --- planning state from the robot --------------------------------------------------
    speed_feedback_gain: float = 0.2
    """The planning speed is v_cmd_prev + gain*(v_meas - v_cmd_prev): the locomotion tracks
    the previous forward command, and the measured speed (a displacement-window estimate,
    lagging ~0.1 s and noisy on a trotting trunk) only corrects it slowly. 1 plans from
    the measurement alone (command = v_meas + a*dt, which random-walks with the noise)."""
    speed_reset_error_m_s: float = 0.3
    """When |v_meas - v_cmd_prev| exceeds this, the locomotion is not tracking (blocked,
    standing, recovering): plan from the measurement, m/s."""

    # --- MPC-CLF (paper eq. 3) ---------------------------------------------------------
    beta: float = 0.8
    """CLF decay rate: V(e_{k+1}) <= (1 - beta*dt) V(e_k), 1/s."""
    weight_a: float = 1.0
    """Control-effort weight on a^2, s^4/m^2."""
    weight_omega: float = 0.3
    """Control-effort weight on omega^2, s^2/rad^2."""
    clf_weight_pos: float = 1.0
    """CLF weight on the squared position error (V = e^T P e, in m^2 for weight 1)."""
    clf_weight_heading: float = 0.1
    """CLF weight on the squared (wrapped) heading error, m^2/rad^2."""
    clf_weight_speed: float = 0.2
    """CLF weight on the squared speed error, s^2."""
    clf_lookahead_m: float = 0.3
    """The CLF position error is taken at a point this far ahead of the robot centre
    (and of the nominal one), so a unicycle can decrease a lateral error by steering, m.
    0 gives the paper's plain V = e^T P e."""
    clf_speed_gain: float = 1.0
    """The CLF's speed error is v - v̂ - clf_speed_gain * (along-track position error):
    the speed that closes the gap, 1/s. 0 gives the plain (v - v̂)^2."""
    clf_speed_margin: float = 0.3
    """Saturation c of that speed correction: v̂ ± c at most, m/s."""
    slack_penalty: float = 1.0e4
    """Penalty on the CLF slack, per unit of V (quadratic and linear)."""
    slack_active_tol: float = 1.0e-4
    """Slack above this counts as "slack active" (units of V)."""
    terminal_weight: float = 1.0
    """Weight on V(e_N) at the end of the horizon, added to the paper's control-effort
    cost: the per-step CLF decrease alone is myopic (robots arriving fast overshoot and
    circle back when the slack is active); 0 gives the paper's pure effort cost."""
    mpc_avoid_weight: float = 1.0e4
    """Weight of the MPC's soft avoidance penalty on the squared intrusion (m^2) into the
    avoidance radius of obstacle points and neighbours' predicted positions (agent.mpc);
    0 disables it (the paper's obstacle-blind MPC: only the filter avoids)."""
    mpc_avoid_points: int = 8
    """Obstacle-point slots of the avoidance penalty (nearest, at least
    mpc_avoid_spacing_m apart)."""
    mpc_avoid_neighbours: int = 6
    """Neighbour slots of the avoidance penalty (nearest)."""
    mpc_avoid_spacing_m: float = 0.3
    """Obstacle points chosen for the penalty are at least this far apart, m (the scan
    has one every voxel: the nearest few would all be one obstacle's near side)."""
    mpc_avoid_buffer_m: float = 0.15
    """The avoidance radius is the filter's distance (robot or obstacle, margins
    included) plus this, m: the plan passes a little wider than the filter allows, so
    the filter does not brake on every pass."""
    mpc_avoid_pass_bias_m: float = 0.1
    """Right-hand rule of the avoidance penalty: neighbours are seen this far to the left
    of the line to them, so every robot swerves right and symmetric encounters break the
    same way on every robot, m (0: off; also off without deadlock_resolution)."""
    mpc_avoid_range_m: float = 2.0
    """Only obstacle points and neighbours within this distance enter the penalty, m."""
    rotary: bool = True
    """Robots with their own goals whose straight routes conflict are routed round a shared
    roundabout, counter-clockwise (agent.rotary): a symmetric swap then flows round the
    centre instead of jamming in it. A deadlock-avoidance device: off without
    deadlock_resolution, like the pass bias."""
    rotary_cruise_speed: float = 0.7
    """Reference speed of a robot routed round a roundabout, m/s (instead of cruise_speed:
    its route is conflict-free by construction). Near v_max (a swap is timed against
    v_max) but below it, so a robot that fell behind can catch up (at v_max the swap jams;
    measurements in the README, "The controller, as built")."""
    rotary_spacing_m: float = 1.2
    """Centre distance of robots on a full roundabout ring, m: it sets the ring radius
    (spacing / (2 sin(pi/n)) for n robots) and, as the closest approach of two straight
    routes, what counts as a conflict. Well above the avoidance radius of neighbours (0.85 m
    with the default margins and buffer): closer, the filter's braking barrier slows the
    whole ring, since a follower must stop short of a braking leader (measurements in the
    README, "The controller, as built")."""
    solver: str = "sqp-daqp"
    """MPC solver: "sqp-daqp" (CasADi sqpmethod + DAQP, default), "sqp-qrqp",
    "sqp-osqp", "ipopt" (warm-started IPOPT), "rti-daqp" (real-time iteration: one
    Gauss-Newton QP per tick, warm-started, solved with DAQP; agent.rti). See agent.mpc
    for measurements."""
    mpc_jit: bool = False
    """Compile the MPC's CasADi functions to C at start: faster solves for seconds of
    compiling per agent at start (needs a C compiler; agent.mpc has the measurements).
    Off by default."""
    sqp_max_iter: int = 6
    """SQP iterations per control step (real-time iteration style; warm-started)."""
    ipopt_max_iter: int = 60
    """IPOPT iteration cap."""
    plan_speed_tol: float = 1.0e-3
    """A returned plan whose speeds leave [v_min, v_max] by more than this is rejected
    (braking instead), m/s."""
    solve_deadline_s: float = 0.1
    """A solve slower than this is 'late': its result is replaced by braking, s. One control
    period: until then the plan's first input is still the one to apply (the robot goes on
    with the last command meanwhile); a slower solve has been overtaken by the next tick."""

    # --- nominal state / reference -------------------------------------------------------
    neighbour_weight: float = 1.0
    """Weight c_ij of every neighbour j in the nominal-state mean (paper c_ij)."""
    leader_weight: float = 1.0
    """Weight s_i of the leader's reference for robots that hear it."""
    cruise_speed: float = 0.5
    """Reference speed along waypoints for per-robot-goal scenarios, m/s (formations use
    the formation's own cruise speed)."""
    goal_slowdown_m: float = 1.0
    """The reference speed ramps to zero over this distance before the goal, m."""
    reference_max_lead_m: float = 1.5
    """The leader's reference stops advancing when it is this far ahead of the leader
    (full speed up to half of it), so it never runs away from a blocked formation, m."""
    follower_frame: str = "path"
    """Formation-frame heading psi of followers that do not hear the leader: "path" (the
    heading of the formation's route segment nearest the leader position estimated from
    the neighbours, the same piecewise-constant heading the leader's reference carries),
    or "neighbours" (the circular mean of the neighbours' measured headings: a follower
    2-3 m out on the wedge then moves by lever x heading noise, and two such followers
    that are each other's neighbours chase each other's turns)."""
    nominal_heading: str = "formation"
    """Nominal heading thetâ: "formation" (the formation frame's heading psi: the leader
    reference's for robots that hear it, else the route's, see follower_frame) or "mean"
    (the paper's weighted circular mean of the neighbours' and reference headings: it has
    no anchor, followers that are each other's neighbours drift together, and the CLF's
    look-ahead turns a heading error into a position error; measurements in the README,
    "The controller, as built")."""
    settle_tolerance_m: float = 0.1
    """A robot counts as at its goal (and may stand) only within the smaller of this and
    the scenario's goal tolerance of its nominal position, m: standing freezes any
    remaining error."""
    settle_radius_m: float = 0.5
    """Settling (agent.settle): once the task's reference has ended (or while it waits at
    a passage's hold point), within this distance of its nominal point and farther than
    settle_enter_m, the robot aims at the point instead of holding the formation heading,
    and is not checked for deadlock, m (0: off)."""
    settle_on_goal: bool = True
    """While settling at the task's end, the nominal point is the robot's goal (its slot at
    the formation's last waypoint, known from the task) instead of the point built from
    its neighbours, whose residuals add up along the topology (agent.settle)."""
    settle_goal_radius_m: float = 1.0
    """Settling only where the nominal point is this close to where the robot ends (its
    goal, or its slot at the formation's last waypoint), m."""
    settle_enter_m: float = 0.05
    """Settling aims at the point from this distance on, m: below the goal tolerance, since
    in a formation the neighbours' settling moves the point after the robot has stopped."""
    settle_exit_m: float = 0.02
    """Closer than this to the point, settling gives the formation heading back, m."""
    yield_to_stuck: bool = True
    """A robot parked on its goal steps aside for a neighbour that is stuck near it with
    the parked robot in its straight way to its own goal (agent.yielding)."""
    yield_stuck_s: float = 3.0
    """A neighbour counts as stuck after covering less than deadlock_progress_m_s x this
    over this long, s."""
    yield_radius_m: float = 1.5
    """Only neighbours this near the parked robot's goal are yielded to, m."""
    yield_margin_m: float = 0.25
    """The yielding robot stands this much beyond the neighbour safety distance from the
    stuck neighbour's straight way, m."""
    yield_hysteresis_m: float = 0.1
    """The yielding robot changes sides of the stuck neighbour's way only once its goal
    lies this far on the other side, m."""
    yield_max_s: float = 20.0
    """One yielding episode lasts at most this long; a jam that outlasts it is not yielded
    to again for as long, s."""
    plan_max_age_s: float = 0.5
    """A neighbour's published plan older than this is ignored (constant velocity used), s."""

    safety_filter: str = "analytic"
    """Safety filter by name, one of agent.filters.FILTER_NAMES ("nominal": none)."""
    sapie_model: str = ""
    """The SAPIE-CBF model the ``sapie`` filter runs: the path of its ``.onnx`` (its metadata
    ``.json`` and run-time graph beside it, as ``swarm train --out DIR`` writes them),
    relative to the process's working directory; empty: the shipped model
    (``agent/sapie/trained/sapie_cbf.onnx``). A model trained for another safety geometry
    is refused."""

    formation_free_slots: bool = True
    """A follower whose slot lies within the obstacle clearance (plus
    ``map_margin_m``) of a static obstacle of the map tracks the nearest free point
    on the way to the formation's route instead (agent.slots): the formation narrows
    through a corridor instead of pressing its wings into the walls."""
    map_margin_m: float = 0.05
    """Clearance beyond the filter's obstacle distance that the plans made on the map
    (free slots, routes, passages) keep from its static obstacles, m."""
    map_routes: bool = True
    """A robot with its own goal whose straight line to it is blocked by the map's static
    obstacles walks a planned route round them (agent.routes) instead, and its bottlenecks
    are taken in turn (``passage_order``)."""
    formation_routes: bool = True
    """A formation's leader walks its path round the map's static obstacles too (each leg
    planned as a robot's own route, agent.routes.formation_route), and the followers take
    that route as the formation's. False: the straight legs between the waypoints, into
    any cylinder on them (measurements in the README, "The controller, as built")."""
    route_prefer_clearance_m: float = 1.0
    """Planned routes keep up to this clearance from the static obstacles where the map
    allows (passing closer costs extra), so a route runs through the middle of a door, m."""
    passage_order: bool = True
    """Robots take a bottleneck of their routes in waves, one direction at a time
    (agent.passage)."""
    passage_min_band_m: float = 1.0
    """A route is narrow where the band of free centre positions across it is narrower, m
    (two robots abreast need the safety distance plus room to pass)."""
    passage_join_m: float = 1.0
    """Narrow stretches of different routes this close (middle to middle) are one passage, m."""
    passage_headway_s: float = 3.0
    """Robots of the first direction due at most this long after the first one of the other
    direction still join its wave, s."""
    passage_hold_m: float = 1.5
    """A robot waiting for a passage stops this far (along its route) before it, m."""
    passage_side_m: float = 0.6
    """... and this far to the right of its route, out of the lane of those coming out, m."""
    passage_follow_m: float = 0.8
    """A robot follows one going the same way into a passage once that one is this far
    (along its route) into it, m: single file."""
    passage_exit_m: float = 0.6
    """A robot has left a passage this far (along its route) past its narrow end, m."""
    passage_unheard_s: float = 10.0
    """A robot of an earlier wave never heard is waited for this long at most, s."""

    # --- radii / safety -------------------------------------------------------------------
    sensing_radius_m: float = 3.0
    """Neighbours and scan points beyond this distance are ignored, m."""
    safety_distance_m: float = 0.6
    """Minimum centre-to-centre distance between robots, m."""
    obstacle_clearance_m: float = 0.35
    """Minimum distance from a robot centre to an obstacle surface, m."""
    cbf_margin_m: float = 0.05
    """Extra distance the filter keeps to cover the sampled-data (zero-order hold) gap, m."""
    cbf_alpha: float = 1.0
    """CBF gain: the discrete condition is h(x_{k+1}) >= (1 - cbf_alpha*dt) h(x_k), i.e.
    the sampled form of h_dot + cbf_alpha*h >= 0, 1/s (cbf_alpha*dt in (0, 1])."""
    cbf_brake_decel: float = 1.0
    """Deceleration assumed in the braking-distance barrier, m/s^2 (<= -a_min)."""
    cbf_lookahead_s: float = 2.0
    """Prediction time of the backup barrier (robot braking, obstacles moving), s;
    at least v_max / cbf_brake_decel so the robot's whole stop is covered."""
    turn_sweep_accel_rad_s2: float = 0.0
    """When > 0, the robot's yaw slew (the locomotion's CommandLimits.accel_wz = 2.5),
    rad/s^2: a robot told to stop turning at omega still turns by omega|omega|/(2 x this)
    (0.45 rad from 1.5 rad/s at 2.5), so the footprint barriers to obstacle points follow
    its heading through that turn during the backup manoeuvre (agent.safety.turn_profile),
    from the rate it reaches towards the candidate omega in one step; the controller
    follows its robot's yaw rate from its commands at this slew. 0 (default): the heading
    is held, the robot taken to stop turning at once. At 2.5 (with
    ``fallback_keeps_bodies``) the standard suite had no contact with any of the three
    models, but jams cost success (README, "The controller, as built")."""
    cbf_neighbour_braking: bool = False
    """Backup barrier: assume neighbouring robots brake too (True) or keep their velocity
    (False). Braking neighbours are less conservative head-on but make cyclic jams
    (circle swap) unbreakable: no robot may start to move before the one ahead has."""
    cbf_neighbour_either: bool = True
    """Backup barrier: keep the distance both if a neighbour keeps its velocity and if it
    brakes (the smaller barrier of the two, overriding cbf_neighbour_braking). Keeping
    velocity alone lets a robot follow one that walks away at just over the distance;
    when that one brakes (the legged robot stops within ~0.1 m of its command) the
    follower runs into its rear (measurements in the README, "The controller, as
    built")."""
    neighbour_margin_m: float = 0.05
    """Extra distance kept to other robots beyond safety_distance_m + cbf_margin_m, m:
    the legs reach ~0.3 m ahead of and behind the trunk centre, so two robots nose to
    tail touch at ~0.6 m centre distance (the scenario's safety distance itself)."""
    obstacle_margin_m: float = 0.0
    """Extra distance kept to obstacle points beyond obstacle_clearance_m + cbf_margin_m,
    m. The XG Black's feet reach ~0.37 m from its centre diagonally (hips 0.21 m ahead,
    0.165 m aside), beyond the clearance, so a robot spinning in place next to an obstacle
    can touch it; but 0.05 here narrows the 1 m gaps of paper-scenario-1 to 0.1 m of play
    and the formation jams, so it is off by default (measurements in the README, "The
    controller, as built")."""
    footprint_barrier: bool = True
    """The barrier to obstacle points also keeps ``footprint_margin_m + cbf_margin_m`` from
    the robot's footprint (an oriented rectangle, ``footprint_*``), on top of the centre
    distance: the trunk and legs are ~0.5 x 0.3 m with the rear knees ~0.40 m behind the
    centre, beyond the centre clearance, so a robot turning in place next to a wall swings
    its knees into it. The learned SAPIE-CBF keeps the centre clearance it was trained for;
    this barrier guards it (``sapie_guard``)."""
    footprint_front_m: float = 0.23
    """Footprint ahead of the trunk centre, body frame, m (legs included, standing; set
    from the robot type by ``config_for_scenario``)."""
    footprint_rear_m: float = 0.40
    """Footprint behind the trunk centre, m (the rear knees)."""
    footprint_half_width_m: float = 0.155
    """Footprint to each side of the trunk centre, m."""
    footprint_margin_m: float = 0.03
    """Distance kept from the footprint to obstacle points beyond ``cbf_margin_m``, m: the
    trot swings the rear knees ~3 cm beyond the standing footprint. Small enough that a
    robot stopped at the centre clearance can still turn in place: the footprint's front
    corners (0.28 m from the centre, 0.31 m on the XG Black) plus this plus cbf_margin_m
    stay within obstacle_clearance_m + cbf_margin_m."""
    neighbour_footprint_barrier: bool = True
    """The barrier to other robots also keeps ``footprint_clearance`` between the two
    footprints (this robot's ``footprint_*`` and the neighbour's ``neighbour_footprint_*``,
    each at its own heading), on top of the centre distance: nose to tail, two XG Black
    footprints touch at 0.69 m centre distance, inside the centre barrier's 0.70 m plus
    tracking error. The learned SAPIE-CBF keeps the centre distance it was trained for;
    this barrier guards it (``sapie_guard``)."""
    neighbour_footprint_front_m: float = 0.23
    """A neighbour's footprint ahead of its trunk centre, its body frame, m (set to the
    envelope of the scenario's robot types by ``config_for_scenario``)."""
    neighbour_footprint_rear_m: float = 0.40
    """A neighbour's footprint behind its trunk centre, m."""
    neighbour_footprint_half_width_m: float = 0.155
    """A neighbour's footprint to each side of its trunk centre, m."""
    sapie_fd_step: float = 0.01
    """Forward-difference step of the learned filter's input gradient, both inputs
    (m/s^2 and rad/s); see agent.sapie.runtime."""
    sapie_guard: bool = True
    """After the learned filter, the analytic footprint barriers (to obstacle points, and
    footprint to footprint to other robots) check its input and, where they would not
    hold, change it as little as they must (the analytic filter's QP, with the learned
    filter's input as its nominal). The SAPIE-CBF decides;
    the geometric barrier is the recovery and the last word on the robot's own body."""
    cbf_samples: int = 21
    """Time samples of the backup barrier over the lookahead."""
    filter_tolerance_m: float = 1.0e-5
    """Largest accepted shortfall of the discrete CBF condition per step, m (it adds up
    over steps, so keep it far below the margin)."""
    filter_tie_m: float = 1.0e-3
    """In the filter's fallback, braking is preferred unless another candidate keeps a
    larger margin by more than this, m."""
    fallback_keeps_bodies: bool = False
    """In the analytic filter's fallback (no input meets every barrier), only candidates
    that keep every footprint barrier at zero or above (or no lower than now, one already
    below) compete on the worst margin: a violated centre spacing is never traded for a
    body clearance. False (default): the worst margin over all barriers decides
    (measurements in the README, "The controller, as built")."""
    reverse_speed_m_s: float = 0.0
    """Speed, m/s, at which the analytic filter's fallback may back the robot away (a
    straight reverse, one more fallback candidate, chosen only where it keeps the worst
    margin clearly larger than braking). The planner and the learned filter still never
    reverse (v >= v_min). 0 (default): the fallback only brakes, so a robot that cannot
    turn without its body coming nearer something stays pinned (README, "The controller,
    as built")."""
    filter_max_constraints: int = 12
    """Most binding CBF constraints kept in the filter QP (nearest first)."""
    filter_iterations: int = 3
    """Re-linearisations of the discrete CBF condition per filter call."""
    filter_weight_omega: float = 0.25
    """Relative weight of omega vs a in the filter's ||u - u_nom||^2 (s^2/rad^2 per s^4/m^2)."""

    # --- the peer baselines (agent.cbf_qp, agent.orca) --------------------------------------
    cbf_qp_gain: float = 2.0
    """``cbf-qp``: both gains k1 = k2 of its high-order distance barrier, 1/s."""
    orca_time_horizon_s: float = 2.0
    """``orca``: how far ahead ORCA keeps velocities collision-free from other robots, s."""
    orca_time_horizon_obstacle_s: float = 1.0
    """``orca``: the same for static scan points, s."""
    orca_max_neighbours: int = 16
    """``orca``: the most other agents ORCA considers."""
    orca_turn_time_s: float = 0.3
    """``orca``: the yaw rate closes the heading error to ORCA's velocity in this time, s."""

    # --- perception ------------------------------------------------------------------------
    neighbour_removal_radius_m: float = 0.45
    """Scan points within this distance of a known neighbour centre are that neighbour, m."""
    scan_voxel_m: float = 0.1
    """Scan down-sampling grid size, m."""
    max_obstacle_points: int = 64
    """Most obstacle points handed to the filter (nearest kept)."""
    cluster_gap_m: float = 0.3
    """Points closer than this belong to one cluster, m."""
    cluster_max_extent_m: float = 1.2
    """Clusters larger than this (walls) are not tracked and count as static, m."""
    cluster_match_m: float = 0.5
    """Largest centroid jump between scans for a cluster to be the same object, m."""
    obstacle_speed_max: float = 2.0
    """Cluster velocity estimates above this are rejected as mismatches, m/s."""
    velocity_smoothing: float = 0.5
    """Exponential smoothing factor of cluster velocities (0: none, ->1: slow)."""
    static_speed_m_s: float = 0.08
    """Cluster speeds below this are reported as zero (static), m/s."""
    map_static_tolerance_m: float = 0.1
    """Scan points this close to the surface of one of the known map's static obstacles
    are that obstacle: static, never tracked (agent.perception), m."""

    # --- deadlock (paper III.D) -------------------------------------------------------------
    deadlock_resolution: bool = True
    """Enable event-triggered deadlock resolution."""
    deadlock_speed_m_s: float = 0.05
    """The robot counts as 'not moving' below this speed, m/s."""
    deadlock_progress_m_s: float = 0.1
    """The robot also counts as 'not moving' when it covered less than this times
    deadlock_detect_s over the last deadlock_detect_s, m/s: a robot hemmed in by its
    filter creeps (its commands alternate between 0 and a small speed) and never stays
    below deadlock_speed_m_s. 0 disables it."""
    deadlock_clf_min: float = 0.05
    """The robot 'wants to move' when V exceeds this (units of V)."""
    deadlock_detect_s: float = 1.5
    """'Wants to move, cannot' must last this long to count as a deadlock, s."""
    deadlock_hold_s: float = 4.0
    """The rotated nominal state is held this long, s."""
    deadlock_rotation_rad: float = 2.0 * math.pi / 3.0
    """Rotation angle of T (positive: counter-clockwise, the same on every robot), rad."""
    deadlock_alternate: bool = True
    """A jam that outlasts its perturbation (detected again right after the hold) is
    rotated by -deadlock_rotation_rad, then the first hand again: some jams only the other
    hand opens (robots that passed counter-clockwise into a square where each faces the
    next, as in paper-scenario-2). A new jam starts with the first."""
    deadlock_resolve_speed_m_s: float = 0.15
    """Moving again faster than this counts as resolved, m/s."""
    deadlock_resolve_drop: float = 0.2
    """A relative drop of V by this fraction since detection also counts as resolved."""

    def __post_init__(self) -> None:
        problems = []
        if self.dt <= 0:
            problems.append("dt must be > 0")
        if self.horizon < 2:
            problems.append("horizon must be >= 2")
        if not (math.isfinite(self.reverse_speed_m_s) and self.reverse_speed_m_s >= 0.0):
            problems.append("reverse_speed_m_s must be finite and >= 0")
        if not self.v_min <= self.v_max:
            problems.append("v_min must be <= v_max")
        if not self.a_min < 0 < self.a_max:
            problems.append("need a_min < 0 < a_max")
        if self.omega_max <= 0:
            problems.append("omega_max must be > 0")
        if self.turn_sweep_accel_rad_s2 < 0:
            problems.append("turn_sweep_accel_rad_s2 must be >= 0")
        if self.yaw_accel_max < 0:
            problems.append("yaw_accel_max must be >= 0")
        if not 0 <= self.speed_feedback_gain <= 1:
            problems.append("need 0 <= speed_feedback_gain <= 1")
        if self.speed_reset_error_m_s <= 0:
            problems.append("speed_reset_error_m_s must be > 0")
        if not 0 < self.beta * self.dt < 1:
            problems.append("need 0 < beta*dt < 1")
        if not 0 < self.cbf_alpha * self.dt <= 1:
            problems.append("need 0 < cbf_alpha*dt <= 1")
        if self.cbf_lookahead_s * self.cbf_brake_decel < self.v_max - 1e-9 or self.cbf_samples < 2:
            problems.append("need cbf_lookahead_s >= v_max / cbf_brake_decel and cbf_samples >= 2")
        if self.cbf_brake_decel <= 0 or self.cbf_brake_decel > -self.a_min + 1e-9:
            problems.append("need 0 < cbf_brake_decel <= -a_min")
        if self.nominal_heading not in ("formation", "mean"):
            problems.append('nominal_heading must be "formation" or "mean"')
        if self.yield_stuck_s <= 0 or self.yield_max_s <= 0 or self.yield_radius_m < 0 or self.yield_margin_m < 0:
            problems.append("yield_stuck_s and yield_max_s must be > 0, yield_radius_m and yield_margin_m >= 0")
        if self.settle_tolerance_m <= 0:
            problems.append("settle_tolerance_m must be > 0")
        if self.settle_radius_m > 0 and not 0 < self.settle_exit_m < self.settle_enter_m <= self.settle_radius_m:
            problems.append("need 0 < settle_exit_m < settle_enter_m <= settle_radius_m")
        if self.obstacle_margin_m < 0:
            problems.append("obstacle_margin_m must be >= 0")
        if self.neighbour_margin_m < 0:
            problems.append("neighbour_margin_m must be >= 0")
        if not 0 < self.sapie_fd_step <= 0.5:
            problems.append("need 0 < sapie_fd_step <= 0.5")
        if self.footprint_margin_m < 0:
            problems.append("footprint_margin_m must be >= 0")
        for key in ("cbf_qp_gain", "orca_time_horizon_s", "orca_time_horizon_obstacle_s", "orca_turn_time_s",
                    "orca_max_neighbours"):
            if not getattr(self, key) > 0:
                problems.append(f"{key} must be > 0")
        if self.map_static_tolerance_m < 0:
            problems.append("map_static_tolerance_m must be >= 0")
        if self.route_prefer_clearance_m < 0:
            problems.append("route_prefer_clearance_m must be >= 0")
        for key in ("footprint_front_m", "footprint_rear_m", "footprint_half_width_m",
                    "neighbour_footprint_front_m", "neighbour_footprint_rear_m",
                    "neighbour_footprint_half_width_m"):
            if not getattr(self, key) > 0:
                problems.append(f"{key} must be > 0")
        if self.follower_frame not in ("path", "neighbours"):
            problems.append('follower_frame must be "path" or "neighbours"')
        from agent.filters import FILTER_NAMES  # the registry imports this module

        if self.safety_filter not in FILTER_NAMES:
            problems.append(f"safety_filter must be one of {', '.join(FILTER_NAMES)}")
        if self.rotary_spacing_m <= 0 or self.rotary_cruise_speed <= 0:
            problems.append("rotary_spacing_m and rotary_cruise_speed must be > 0")
        if self.solver not in SOLVERS:
            problems.append(f"solver must be one of {SOLVERS}")
        if problems:
            raise ValueError("invalid ControllerConfig: " + "; ".join(problems))

    @classmethod
    def from_overrides(cls, overrides: Mapping[str, Any] | None = None) -> "ControllerConfig":
        """Defaults with ``overrides`` applied; unknown keys raise ``ValueError``.

        Values are coerced to the field's type (int/float/bool/str) so TOML ``1`` works for
        a float field; a bool is not accepted for a numeric field.
        """
        overrides = dict(overrides or {})
        fields = {f.name: f for f in dataclasses.fields(cls)}
        unknown = sorted(set(overrides) - set(fields))
        if unknown:
            raise ValueError(
                f"unknown controller key(s) {unknown}; valid keys: {sorted(fields)}"
            )
        defaults = cls()
        coerced = {k: _coerce(k, v, type(getattr(defaults, k))) for k, v in overrides.items()}
        return dataclasses.replace(defaults, **coerced)

    def replace(self, **changes: Any) -> "ControllerConfig":
        """A copy with ``changes`` applied (same validation as :meth:`from_overrides`)."""
        return self.__class__.from_overrides({**dataclasses.asdict(self), **changes})


SOLVERS = ("sqp-daqp", "sqp-qrqp", "sqp-osqp", "ipopt", "rti-daqp")


def _coerce(key: str, value: Any, kind: type) -> Any:
    if kind is bool:
        if not isinstance(value, bool):
            raise ValueError(f"controller key {key!r} needs a bool, got {value!r}")
        return value
    if kind in (int, float):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ValueError(f"controller key {key!r} needs a number, got {value!r}")
        if kind is int and float(value) != int(value):
            raise ValueError(f"controller key {key!r} needs an integer, got {value!r}")
        return kind(value)
    if kind is str:
        if not isinstance(value, str):
            raise ValueError(f"controller key {key!r} needs a string, got {value!r}")
        return value
    return value


def config_for_scenario(
    scenario: Any, overrides: Mapping[str, Any] | None = None, robot_id: str | None = None
) -> ControllerConfig:
    """The controller configuration of a run (of robot ``robot_id``'s agent, if given).

    Defaults, then the scenario's safety radii (``safety_distance_m``,
    ``obstacle_clearance_m``), the robot type's footprint (with no ``robot_id``, the
    envelope of the scenario's types) and the envelope as the neighbours' footprint, then
    its ``controller`` table, then ``overrides`` (e.g. command-line flags). Unknown keys
    raise ``ValueError``.
    """
    merged: dict[str, Any] = {
        "safety_distance_m": float(scenario.safety_distance_m),
        "obstacle_clearance_m": float(scenario.obstacle_clearance_m),
    }
    merged.update(_footprint_fields(scenario, robot_id))
    merged.update({f"neighbour_{k}": v for k, v in _footprint_fields(scenario, None).items()})
    merged.update(dict(scenario.controller or {}))
    merged.update(dict(overrides or {}))
    return ControllerConfig.from_overrides(merged)


def _footprint_fields(scenario: Any, robot_id: str | None) -> dict[str, float]:
    """footprint_* of the robot's type, or the largest of the scenario's types, m."""
    types = [scenario.robot(robot_id).type] if robot_id is not None else [r.type for r in scenario.robots]
    prints = [ROBOT_FOOTPRINTS[t] for t in types if t in ROBOT_FOOTPRINTS]
    if not prints:
        return {}
    return {
        "footprint_front_m": max(p.front for p in prints),
        "footprint_rear_m": max(p.rear for p in prints),
        "footprint_half_width_m": max(p.half_width for p in prints),
    }
