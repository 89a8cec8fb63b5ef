"""Pictures of a recorded run (``swarm plot run.mcap -o DIR``): PNGs made with matplotlib (Agg).

- ``trajectories.png``: every robot's path (world frame, m), start and end marks, the
  formation's shape at a few instants, the contact events (an X where each began, from the
  simulator's ``ContactEvent`` messages, labelled with the parties, the robot's part and
  the time), and the scenario's arena, obstacles and goals when the scenario is known
  (``scenario`` argument, else the recording's ``swarm`` metadata).
- ``formation_error.png``: each robot's formation error ‖p − p̂‖ (m) vs sim time, from
  ``AgentStatus``.
- ``min_separation.png``: the smallest distance between robot centres vs sim time, from
  the recorded positions (and the simulator's running minimum from ``WorldStatus``), with
  the safety distance.
- ``safety_filter.png``: each robot's barrier value h vs sim time, and when its safety
  filter was active.

Time axes are the simulation clock (``sim_time_s``) of the messages, s.
"""

from __future__ import annotations

import json
import logging
import math
from collections import defaultdict
from dataclasses import dataclass, field, fields
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only: never open a window

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib import patches  # noqa: E402

from deploy.recorder import SCENARIO_KEY, read_recording, recording_metadata, scenario_from_json  # noqa: E402
from scenarios.model import Scenario  # noqa: E402
from swarmlink.messages import ContactEvent  # noqa: E402

log = logging.getLogger(__name__)

DEFAULT_SAFETY_DISTANCE_M = next(f.default for f in fields(Scenario) if f.name == "safety_distance_m")
"""Used for the separation plot when the scenario of the recording is unknown."""


@dataclass(frozen=True)
class PlotOptions:
    """snapshots: formation shapes drawn on the trajectory plot. contact_labels: labels of
    contact events on it (the earliest; every event is marked), one per group of events of
    the same parties within contact_group_m (m). grid_dt_s: time step (s) of the common
    grid the separation is computed on. dpi: image resolution."""

    snapshots: int = 5
    contact_labels: int = 20
    contact_group_m: float = 0.3
    grid_dt_s: float = 0.1
    dpi: int = 110


@dataclass
class RunData:
    """Per-robot time series from a recording (sim time s, world frame m)."""

    paths: dict[str, list[tuple[float, float, float]]] = field(default_factory=lambda: defaultdict(list))
    formation_error: dict[str, list[tuple[float, float]]] = field(default_factory=lambda: defaultdict(list))
    h: dict[str, list[tuple[float, float, bool]]] = field(default_factory=lambda: defaultdict(list))
    world_min_separation: list[tuple[float, float]] = field(default_factory=list)
    contacts: dict[int, ContactEvent] = field(default_factory=dict)  # by event index
    world_collisions: int = 0  # the simulator's count in its last WorldStatus
    leader: str | None = None  # the robot whose AgentState carries the formation reference
    _tracks: dict[str, np.ndarray] = field(default_factory=dict, repr=False)

    def track(self, robot_id: str) -> np.ndarray:
        """(n, 3) array of t, x, y sorted by t, duplicates of t dropped (cached: call
        after loading is complete)."""
        data = self._tracks.get(robot_id)
        if data is None:
            data = np.array(sorted(self.paths[robot_id]), dtype=float).reshape(-1, 3)
            if len(data):
                _, unique = np.unique(data[:, 0], return_index=True)
                data = data[unique]
            self._tracks[robot_id] = data
        return data


_SCHEMAS = {"swarm.RobotState", "swarm.AgentState", "swarm.AgentStatus", "swarm.WorldStatus", "swarm.ContactEvent"}


def load_run(mcap_path: Path) -> RunData:
    """Read the series the plots need. Positions come from the drivers' RobotState; a robot
    without any falls back to its agent's AgentState."""
    run = RunData()
    agent_paths: dict[str, list[tuple[float, float, float]]] = defaultdict(list)
    for record in read_recording(mcap_path, _SCHEMAS):
        m = record.message
        if record.schema == "swarm.RobotState":
            run.paths[m.robot_id].append((m.sim_time_s, m.position[0], m.position[1]))
        elif record.schema == "swarm.AgentState":
            agent_paths[m.robot_id].append((m.sim_time_s, m.state[0], m.state[1]))
            if m.reference is not None:
                run.leader = m.robot_id
        elif record.schema == "swarm.AgentStatus":
            run.formation_error[m.robot_id].append((m.sim_time_s, m.formation_error_m))
            run.h[m.robot_id].append((m.sim_time_s, m.h, m.filter_active))
        elif record.schema == "swarm.WorldStatus":
            run.world_min_separation.append((m.sim_time_s, m.min_separation_m))
            run.world_collisions = m.collisions
        elif record.schema == "swarm.ContactEvent":
            run.contacts[m.index] = m
    for robot_id, path in agent_paths.items():
        if robot_id not in run.paths:
            run.paths[robot_id] = path
    return run


def scenario_of(mcap_path: Path, spec: str | None) -> Scenario | None:
    """The scenario to draw: ``spec`` if given, else the Scenario stored in the recording,
    else the spec its metadata names; None if there is none or it does not load (the plots
    are then drawn without it)."""
    from scenarios.registry import load_scenario
    from scenarios.errors import ScenarioError

    meta = recording_metadata(mcap_path)
    if spec is None and meta.get(SCENARIO_KEY):
        try:
            return scenario_from_json(meta[SCENARIO_KEY])
        except (TypeError, ValueError, KeyError) as exc:
            log.warning("the scenario stored in %s does not load (%s); trying its name", mcap_path, exc)
    spec = spec or meta.get("scenario")
    if not spec:
        return None
    recorded = spec == meta.get("scenario")  # the recording's own parameters apply to it only
    try:
        params = json.loads(meta["scenario_params"]) if recorded and meta.get("scenario_params") else None
        seed = int(meta["seed"]) if recorded and meta.get("seed") else None
        return load_scenario(spec, params, seed)
    except (ScenarioError, ValueError, KeyError) as exc:
        log.warning("plotting without the scenario %r: %s", spec, exc)
        return None


def _order(ids) -> list[str]:
    def key(robot_id: str):
        head = robot_id.rstrip("0123456789")
        tail = robot_id[len(head):]
        return (head, int(tail) if tail else -1, robot_id)

    return sorted(ids, key=key)


def _colours(ids: list[str]) -> dict[str, tuple]:
    cmap = plt.get_cmap("tab10" if len(ids) <= 10 else "tab20")
    return {rid: cmap(k % cmap.N) for k, rid in enumerate(ids)}


def positions_at(run: RunData, t: float) -> dict[str, tuple[float, float]]:
    """Interpolated positions (m) of the robots whose track spans time ``t`` (s)."""
    out = {}
    for robot_id in run.paths:
        track = run.track(robot_id)
        if len(track) and track[0, 0] <= t <= track[-1, 0]:
            out[robot_id] = (float(np.interp(t, track[:, 0], track[:, 1])),
                             float(np.interp(t, track[:, 0], track[:, 2])))
    return out


def min_separation_series(run: RunData, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Smallest centre distance (m) among robots present, on a grid of step ``dt`` (s)."""
    tracks = {rid: run.track(rid) for rid in run.paths}
    tracks = {rid: tr for rid, tr in tracks.items() if len(tr) >= 2}
    if len(tracks) < 2:
        return np.empty(0), np.empty(0)
    t0 = min(tr[0, 0] for tr in tracks.values())
    t1 = max(tr[-1, 0] for tr in tracks.values())
    grid = np.arange(t0, t1 + dt / 2, dt)
    xs, present = [], []
    for tr in tracks.values():
        xs.append(np.stack([np.interp(grid, tr[:, 0], tr[:, 1]), np.interp(grid, tr[:, 0], tr[:, 2])], axis=1))
        present.append((grid >= tr[0, 0]) & (grid <= tr[-1, 0]))
    pos, mask = np.stack(xs), np.stack(present)  # (robots, T, 2), (robots, T)
    best = np.full(grid.shape, np.inf)
    for i in range(len(pos)):
        for j in range(i + 1, len(pos)):
            d = np.linalg.norm(pos[i] - pos[j], axis=1)
            best = np.where(mask[i] & mask[j], np.minimum(best, d), best)
    keep = np.isfinite(best)
    return grid[keep], best[keep]


# ----------------------------------------------------------------- figures
def _draw_world(ax, scenario: Scenario) -> None:
    from scenarios.geometry import goal_positions

    world = scenario.world
    if world.walls:
        (cx, cy), (sx, sy) = world.origin, world.size
        ax.add_patch(patches.Rectangle((cx - sx / 2, cy - sy / 2), sx, sy, fill=False, ls="--", lw=1, ec="0.5"))
    for b in world.boxes:
        (hx, hy), yaw = b.half_size, b.yaw
        corner = (b.centre[0] - hx, b.centre[1] - hy)
        ax.add_patch(patches.Rectangle(corner, 2 * hx, 2 * hy, angle=math.degrees(yaw), rotation_point="center",
                                       fc="0.6", ec="0.3"))
    for c in world.cylinders:
        ax.add_patch(patches.Circle(c.centre, c.radius, fc="0.6", ec="0.3"))
    for mo in world.moving:
        xs, ys = zip(*mo.waypoints)
        ax.plot(xs, ys, ls=":", color="tab:red", lw=1)
        ax.add_patch(patches.Circle(mo.waypoints[0], mo.radius, fc="none", ec="tab:red", ls=":"))
    for robot_id, goal in goal_positions(scenario).items():
        ax.plot(*goal, marker="x", color="k", ms=6)


def _shape_edges(scenario: Scenario | None, leader: str | None, ids: list[str]) -> list[tuple[str, str]]:
    """Edges that draw the formation: the scenario's topology if known; else, when the
    recording shows a leader (an agent publishing a formation reference), leader to each
    robot, since offsets are relative to it; else none (robots with separate goals)."""
    if scenario is not None:
        if scenario.formation is None:
            return []
        return sorted({tuple(sorted((i, j))) for i, nbrs in scenario.formation.topology.items() for j in nbrs})
    if leader is None:
        return []
    return [(leader, rid) for rid in ids if rid != leader]


def plot_trajectories(run: RunData, scenario: Scenario | None, path: Path, options: PlotOptions) -> Path:
    ids = _order(run.paths)
    colours = _colours(ids)
    fig, ax = plt.subplots(figsize=(8, 7))
    if scenario is not None:
        _draw_world(ax, scenario)
    times = [t for rid in ids for t in (run.track(rid)[[0, -1], 0] if len(run.track(rid)) else [])]
    if times and options.snapshots > 0:
        for t in np.linspace(min(times), max(times), options.snapshots):
            where = positions_at(run, float(t))
            for a, b in _shape_edges(scenario, run.leader, _order(where)):
                if a in where and b in where:
                    ax.plot(*zip(where[a], where[b]), color="0.4", lw=0.8, alpha=0.7)
            for p in where.values():
                ax.plot(*p, ".", color="0.3", ms=4)
            if where:
                top = max(where.values(), key=lambda p: p[1])
                ax.annotate(f"{t:.0f} s", top, textcoords="offset points", xytext=(0, 6), fontsize=7, color="0.3")
    for rid in ids:
        track = run.track(rid)
        if not len(track):
            continue
        ax.plot(track[:, 1], track[:, 2], color=colours[rid], lw=1.5, label=rid)
        ax.plot(track[0, 1], track[0, 2], "o", color=colours[rid], ms=5)
        ax.plot(track[-1, 1], track[-1, 2], "^", color=colours[rid], ms=6)
    _draw_contacts(ax, run, options)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (m, world)")
    ax.set_ylabel("y (m, world)")
    title = "Trajectories" + (f" — {scenario.name}" if scenario is not None else " (scenario unknown: no obstacles)")
    ax.set_title(title)
    ax.grid(True, alpha=0.3)
    if ids:
        ax.legend(loc="best", fontsize=8, ncol=2)
    return _save(fig, path, options)


def contact_groups(events: list[ContactEvent], radius_m: float) -> list[list[ContactEvent]]:
    """Events of the same parties and part within ``radius_m`` of a group's first event,
    grouped (in time order): one label each on the plot."""
    groups: list[list[ContactEvent]] = []
    for e in sorted(events, key=lambda e: e.sim_time_s):
        for group in groups:
            first = group[0]
            if (first.a, first.b, first.part) == (e.a, e.b, e.part) and math.dist(first.position, e.position) <= radius_m:
                group.append(e)
                break
        else:
            groups.append([e])
    return groups


def _draw_contacts(ax, run: RunData, options: PlotOptions) -> None:
    """An X where each contact event began; a label per group of nearby events of the same
    parties (the earliest ``contact_labels`` groups), stacked where groups are close."""
    events = [run.contacts[k] for k in sorted(run.contacts)]
    if not events:
        return
    xs, ys = zip(*(e.position for e in events))
    missing = max(run.world_collisions - len(events), 0)
    label = f"contact ({len(events)})" + (f", {missing} more not recorded" if missing else "")
    ax.plot(xs, ys, "x", color="tab:red", ms=9, mew=2.2, zorder=5, label=label)
    placed: list[tuple[float, float]] = []
    for group in contact_groups(events, options.contact_group_m)[: options.contact_labels]:
        e, t0, t1 = group[0], group[0].sim_time_s, group[-1].sim_time_s
        text = f"{e.a}–{e.b} {e.part}" + (f" ×{len(group)}, {t0:.1f}–{t1:.1f} s" if len(group) > 1 else f", {t0:.1f} s")
        stack = sum(1 for p in placed if math.dist(p, e.position) <= options.contact_group_m)
        placed.append(e.position)
        ax.annotate(text, e.position, textcoords="offset points", xytext=(6, -10 - 9 * stack), fontsize=6,
                    color="tab:red", zorder=6, bbox={"boxstyle": "square,pad=0.1", "fc": "white", "ec": "none",
                                                     "alpha": 0.7})


def plot_formation_error(run: RunData, scenario: Scenario | None, path: Path, options: PlotOptions) -> Path:
    ids = _order(run.formation_error)
    colours = _colours(ids)
    leader = scenario.formation.leader if scenario is not None and scenario.formation is not None else run.leader
    fig, ax = plt.subplots(figsize=(9, 4.5))
    for rid in ids:
        t, e = np.array(sorted(run.formation_error[rid])).T
        ax.plot(t, e, color=colours[rid], lw=1.2, label=rid + (" (leader)" if rid == leader else ""))
    ax.set_xlabel("sim time (s)")
    ax.set_ylabel("formation error ‖p − p̂‖ (m)")
    ax.set_title("Formation error per robot")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="upper right", fontsize=8, ncol=2)
    return _save(fig, path, options)


def plot_min_separation(run: RunData, scenario: Scenario | None, path: Path, options: PlotOptions) -> Path:
    fig, ax = plt.subplots(figsize=(9, 4.5))
    t, d = min_separation_series(run, options.grid_dt_s)
    if len(t):
        ax.plot(t, d, color="tab:blue", lw=1.5, label="min centre distance (recorded positions)")
    if run.world_min_separation:
        tw, dw = np.array(sorted(run.world_min_separation)).T
        ax.step(tw, dw, where="post", color="tab:green", ls="--", lw=1.2, label="simulator minimum so far")
    safety = scenario.safety_distance_m if scenario is not None else DEFAULT_SAFETY_DISTANCE_M
    note = "" if scenario is not None else " (default; scenario unknown)"
    ax.axhline(safety, color="tab:red", lw=1.2, label=f"safety distance {safety:.2f} m{note}")
    ax.set_xlabel("sim time (s)")
    ax.set_ylabel("separation (m)")
    ax.set_ylim(bottom=0)
    ax.set_title("Minimum separation between robots")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    return _save(fig, path, options)


def active_spans(t: np.ndarray, active: np.ndarray) -> list[tuple[float, float]]:
    """(start, duration) in s of the runs of consecutive active samples; a sample stands
    for the time until the next one (the last for the median step)."""
    if len(t) == 0:
        return []
    step = float(np.median(np.diff(t))) if len(t) > 1 else 0.0
    ends = np.append(t[1:], t[-1] + step)
    spans: list[tuple[float, float]] = []
    start = None
    for k in range(len(t)):
        if active[k] and start is None:
            start = t[k]
        if start is not None and (not active[k] or k == len(t) - 1):
            end = ends[k] if active[k] else t[k]
            spans.append((float(start), float(end - start)))
            start = None
    return spans


def plot_safety_filter(run: RunData, scenario: Scenario | None, path: Path, options: PlotOptions) -> Path:
    ids = _order(run.h)
    colours = _colours(ids)
    fig, (ax_h, ax_f) = plt.subplots(2, 1, figsize=(9, 6), sharex=True, gridspec_kw={"height_ratios": [2, 1]})
    for k, rid in enumerate(ids):
        rows = sorted(run.h[rid])
        t = np.array([r[0] for r in rows])
        h = np.array([r[1] for r in rows])
        active = np.array([r[2] for r in rows], dtype=bool)
        ax_h.plot(t, h, color=colours[rid], lw=1.2, label=rid)
        ax_f.broken_barh(active_spans(t, active), (k - 0.35, 0.7), color=colours[rid])
    ax_h.axhline(0.0, color="tab:red", lw=1, ls="--", label="h = 0 (safe set boundary)")
    ax_h.set_ylabel("barrier value h")
    ax_h.set_title("Safety filter: barrier value and activity")
    ax_h.grid(True, alpha=0.3)
    ax_h.legend(loc="upper right", fontsize=8, ncol=2)
    ax_f.set_yticks(range(len(ids)), ids)
    ax_f.set_ylim(-0.5, len(ids) - 0.5)
    ax_f.set_ylabel("filter active")
    ax_f.set_xlabel("sim time (s)")
    ax_f.grid(True, axis="x", alpha=0.3)
    return _save(fig, path, options)


def _save(fig, path: Path, options: PlotOptions) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=options.dpi)
    plt.close(fig)
    return path


def main(
    mcap_path: Path, out_dir: Path, scenario: str | None = None, options: PlotOptions = PlotOptions()
) -> list[Path]:
    """``swarm plot``: write the PNGs for a recording into ``out_dir``; returns their paths.

    A plot whose data is absent from the recording (no AgentStatus, fewer than two
    robots' positions) is skipped with a log line rather than drawn empty."""
    mcap_path, out_dir = Path(mcap_path), Path(out_dir)
    if not mcap_path.is_file():
        raise FileNotFoundError(f"no such recording: {mcap_path}")
    out_dir.mkdir(parents=True, exist_ok=True)
    run = load_run(mcap_path)
    world = scenario_of(mcap_path, scenario)
    made: list[Path] = []
    if run.paths:
        made.append(plot_trajectories(run, world, out_dir / "trajectories.png", options))
    else:
        log.warning("no robot positions in %s: no trajectory plot", mcap_path)
    if run.formation_error:
        made.append(plot_formation_error(run, world, out_dir / "formation_error.png", options))
        made.append(plot_safety_filter(run, world, out_dir / "safety_filter.png", options))
    else:
        log.warning("no AgentStatus in %s: no formation-error or safety-filter plot", mcap_path)
    if len(run.paths) >= 2 or run.world_min_separation:
        made.append(plot_min_separation(run, world, out_dir / "min_separation.png", options))
    else:
        log.warning("fewer than two robots in %s: no separation plot", mcap_path)
    for p in made:
        log.info("wrote %s", p)
    return made


def suite_summary_plot(summary: list[dict], path: Path, title: str = "suite") -> Path:
    """Safe rate and success rate per family (and all), one bar per controller."""
    controllers = list(dict.fromkeys(s["controller"] for s in summary))
    families = list(dict.fromkeys(s["family"] for s in summary if s["family"] != "all")) + ["all"]
    rows = {(s["controller"], s["family"]): s for s in summary}
    fig, axes = plt.subplots(2, 1, figsize=(max(6.0, 1.1 * len(families) * max(len(controllers), 1)), 6.5),
                             sharex=True)
    width = 0.8 / max(len(controllers), 1)
    x = np.arange(len(families))
    for ax, key, label in ((axes[0], "safe_rate", "safe rate (no contact)"), (axes[1], "success_rate", "success rate")):
        for k, controller in enumerate(controllers):
            values = [(rows.get((controller, f)) or {}).get(key) or 0.0 for f in families]
            ax.bar(x + (k - (len(controllers) - 1) / 2) * width, values, width, label=controller)
        ax.set_ylim(0, 1.05)
        ax.set_ylabel(label)
        ax.grid(axis="y", alpha=0.3)
    axes[0].legend(loc="lower left", fontsize=8)
    axes[0].set_title(title)
    axes[1].set_xticks(x, families, rotation=20, ha="right")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _contact_free(record: dict) -> bool:
    events = record.get("contact_events")
    return len(events) == 0 if events is not None else record.get("collisions") == 0


def size_sweep_plot(records: list[dict], path: Path, title: str = "suite") -> Path | None:
    """Safe and success rate against the number of robots, one line per controller and
    family (random-goals per density), from a suite's run records; None when no family
    ran at two sizes. A failed run counts as neither safe nor successful."""
    series: dict[tuple[str, str], dict[int, list[dict]]] = {}
    for r in records:
        robots = (r.get("params") or {}).get("robots")
        if robots is None:
            continue
        density = (r.get("params") or {}).get("density")
        family = r.get("family", "?") + (f" @{float(density):g}/100m²" if density is not None else "")
        series.setdefault((family, r["controller"]), {}).setdefault(int(robots), []).append(r)
    series = {k: v for k, v in series.items() if len(v) >= 2}
    if not series:
        return None
    families = list(dict.fromkeys(f for f, _ in series))
    controllers = list(dict.fromkeys(c for _, c in series))
    fig, axes = plt.subplots(2, len(families), figsize=(4.2 * len(families), 6.5), squeeze=False, sharey=True)
    for col, family in enumerate(families):
        for (fam, controller), by_size in series.items():
            if fam != family:
                continue
            sizes = sorted(by_size)
            done = [[r for r in by_size[n] if "error" not in r] for n in sizes]
            safe = [sum(_contact_free(r) for r in d) / len(by_size[n]) for n, d in zip(sizes, done)]
            success = [sum(bool(r.get("success")) for r in d) / len(by_size[n]) for n, d in zip(sizes, done)]
            # Equal rates would hide one controller's line under another's: each a marker
            # of its own and a small sideways shift (on the log axis).
            k = controllers.index(controller)
            shifted = [n * 2.0 ** (0.04 * (k - 0.5 * (len(controllers) - 1))) for n in sizes]
            style = dict(marker="osD^v<>"[k % 7], label=controller, alpha=0.85)
            axes[0][col].plot(shifted, safe, **style)
            axes[1][col].plot(shifted, success, **style)
        axes[0][col].set_title(family, fontsize=9)
        ticks = sorted({n for (fam, _), by_size in series.items() if fam == family for n in by_size})
        for row, label in ((0, "safe rate (no contact)"), (1, "success rate")):
            ax = axes[row][col]
            ax.set_xscale("log", base=2)
            ax.set_xticks(ticks, [str(n) for n in ticks])
            ax.minorticks_off()
            ax.set_ylim(-0.05, 1.05)
            ax.grid(alpha=0.3)
            if col == 0:
                ax.set_ylabel(label)
        axes[1][col].set_xlabel("robots")
    axes[0][0].legend(loc="lower left", fontsize=8)
    fig.suptitle(title)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
