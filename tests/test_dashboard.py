"""The console dashboard: the pure render function, the data collection against the fake
fleet over real Zenoh, and the whole thing in a real terminal (tmux), read off the screen."""

from __future__ import annotations

import io
import shlex
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest
from rich.console import Console

import fake_fleet
from conftest import free_port
from deploy import dashboard
from deploy.dashboard import (
    COLUMNS, OFFLINE, ONLINE, STALE, DashOptions, DashSnapshot, FleetRow, FleetStreams, RobotRow, render,
    select_columns, table_width,
)
from scenarios.registry import load_scenario
from swarmlink import Header, Received, Session, loopback

REPO = Path(__file__).resolve().parents[1]


def screen_of(snapshot: DashSnapshot, width: int) -> list[str]:
    console = Console(width=width, record=True, file=io.StringIO(), color_system=None)
    console.print(render(snapshot, width))
    return console.export_text().splitlines()


def _row(robot_id: str, link: str, **values) -> RobotRow:
    full = dict(
        mode="walk", error=0, position=(1.25, -2.5), heading=0.5, speed=0.42, formation_error_m=0.13,
        nearest_robot_m=1.31, nearest_obstacle_m=2.2, h=0.37, filter="analytic", filter_active=True,
        deadlock=False, deadlocks_detected=2, deadlocks_resolved=2, mpc_solve_ms=3.4, at_goal=False,
        age_s=0.02, latency_s=0.0012, state_rate_hz=50.0, agent_rate_hz=10.0, rejected=1, restarts=0,
    )
    full.update(values)
    return RobotRow(robot_id, link, **full)


SNAPSHOT = DashSnapshot(
    fleet_name="lab",
    robots=(
        _row("r1", ONLINE),
        _row("r2", STALE, h=-0.05, deadlock=True, deadlocks_detected=3, deadlocks_resolved=2, restarts=10,
             given_up=True),
        RobotRow("r10", OFFLINE),
    ),
    fleet=FleetRow(robots_online=1, robots_known=3, collisions=0, falls=1, min_separation_m=0.71,
                   min_clearance_m=0.44, protective_stops=3, mean_formation_error_m=0.125, sim_time_s=12.3,
                   real_time_factor=0.98, world_link=ONLINE, rejected_here=2),
    clock="21:00:00",
)


def line_of(lines: list[str], robot_id: str) -> str:
    found = [line for line in lines if line.split()[:1] == [robot_id]]
    assert len(found) == 1, f"no single row for {robot_id}:\n" + "\n".join(lines)
    return found[0]


# ----------------------------------------------------------------- render (pure)
def test_render_wide_shows_every_column_and_the_fleet_line():
    lines = screen_of(SNAPSHOT, 160)
    text = "\n".join(lines)
    for column in COLUMNS:
        assert column.header in text
    assert "fleet lab" in text and "online 1/3" in text and "falls 1" in text
    assert "min sep 0.71 m" in text and "clearance 0.44 m" in text and "sim 12.3 s" in text and "RTF 0.98" in text
    assert "form err 0.125 m" in text and "rejected here 2" in text and "prot stops 3" in text
    r1, r2, r10 = line_of(lines, "r1"), line_of(lines, "r2"), line_of(lines, "r10")
    assert "online" in r1 and "1.2, -2.5" in r1 and "1.31" in r1 and "ACT" in r1 and "ok 2/2" in r1
    assert r1.split()[-4:] == ["50/10", "1.2", "1", "0"]  # rates, latency (ms), rejected, restarts
    assert "stale" in r2 and "JAM 3/2" in r2 and "-0.05" in r2 and r2.endswith("10 X")  # given up after 10
    assert "offline" in r10
    assert "hidden" not in text


@pytest.mark.parametrize("width", [60, 80, 100])
def test_render_narrow_drops_columns_but_keeps_rows(width):
    lines = screen_of(SNAPSHOT, width)
    assert all(len(line) <= width for line in lines), "\n".join(lines)
    for robot_id, link in (("r1", "online"), ("r2", "stale"), ("r10", "offline")):
        assert link in line_of(lines, robot_id)
    text = "\n".join(lines)
    assert "hidden:" in text and "fleet lab" in text and "online 1/3" in text


def test_columns_drop_by_priority():
    widths = list(range(30, 200, 5))
    kept = [set(c.header for c in select_columns(w)) for w in widths]
    for narrow, wide in zip(kept, kept[1:]):
        assert narrow <= wide  # a wider terminal never loses a column
    for w, cols in zip(widths, kept):
        chosen = [c for c in COLUMNS if c.header in cols]
        dropped = [c for c in COLUMNS if c.header not in cols]
        assert table_width(chosen) <= w or all(c.priority == 0 for c in chosen)
        if dropped:
            assert max(c.priority for c in chosen) <= min(c.priority for c in dropped)
    assert {"robot", "link"} <= kept[0]


def test_no_robots_yet_says_so():
    text = "\n".join(screen_of(DashSnapshot("lab"), 80))
    assert "waiting for robots" in text and "online 0/0" in text


def test_refresh_below_4_hz_is_refused():
    with pytest.raises(ValueError, match="refresh_hz"):
        DashOptions(refresh_hz=2.0)


def test_rate_counts_arrivals_in_the_window():
    rates = dashboard._Rates(window_s=2.0)
    header = Header("swarm.AgentStatus", 1, 0, 0.0, "agent-r1", 7)
    for k in range(31):  # 10 Hz for 3 s
        rates.note(Received("k", None, header, 100.0 + 0.1 * k))
    assert rates.rate("k", 103.0) == pytest.approx(10.0, abs=0.6)
    assert rates.rate("k", 106.0) == 0.0  # it stopped
    assert rates.rate("other", 103.0) is None


def test_obstacle_distance_from_the_scenario_map():
    distance = dashboard.obstacle_distance("corridor")
    assert 0.0 < distance((0.0, 0.0)) < 2.0  # in the corridor, walls on both sides
    assert distance((0.0, 3.0)) < 0.0  # inside a wall block


# ----------------------------------------------------------------- collection (real Zenoh)
def wait_snapshot(watch: FleetStreams, predicate, timeout_s: float) -> DashSnapshot:
    deadline = time.monotonic() + timeout_s
    while True:
        snap = watch.snapshot()
        if predicate(snap) or time.monotonic() > deadline:
            return snap
        time.sleep(0.1)


def rows(snap: DashSnapshot) -> dict[str, RobotRow]:
    return {r.robot_id: r for r in snap.robots}


@pytest.mark.integration
def test_fleet_watch_follows_joins_and_leaves(workers, port, fleet):
    fake_fleet.start(workers, port, fleet, "--robots", "3", "--duration", "15", "--join", "r4@1.0", "--leave", "r2@2.0")
    with Session(loopback(free_port(), (port,), fleet=fleet), "test-dash") as session:
        with FleetStreams(session, DashOptions()) as watch:
            complete = lambda s: s.fleet.sim_time_s is not None and {"r1", "r3"} <= {  # noqa: E731
                r.robot_id for r in s.robots
                if r.link == ONLINE and r.mode is not None and r.h is not None and r.state_rate_hz > 0}
            snap = wait_snapshot(watch, complete, 10.0)
            r1 = rows(snap)["r1"]
            assert r1.link == ONLINE and r1.mode == "walk" and r1.position is not None
            assert r1.nearest_robot_m is not None and r1.nearest_robot_m > 1.0  # the wedge spacing is 1.2 m
            assert r1.h is not None and r1.deadlocks_detected is not None and r1.state_rate_hz > 0
            assert 0.0 <= r1.latency_s < 5.0  # one host, one clock: arrival after sending
            assert snap.fleet.collisions == 0 and snap.fleet.min_separation_m is not None
            snap = wait_snapshot(watch, lambda s: rows(s).get("r4", RobotRow("r4", OFFLINE)).link == ONLINE, 10.0)
            assert rows(snap)["r4"].link == ONLINE, snap
            snap = wait_snapshot(watch, lambda s: rows(s)["r2"].link == OFFLINE, 10.0)
            assert rows(snap)["r2"].link == OFFLINE and rows(snap)["r2"].nearest_robot_m is None
            assert snap.fleet.robots_online == 3 and snap.fleet.robots_known == 4


@pytest.mark.integration
def test_once_prints_one_frame(workers, port, fleet, capsys):
    fake_fleet.start(workers, port, fleet, "--robots", "2", "--duration", "15")
    link = loopback(free_port(), (port,), fleet=fleet)
    assert dashboard.main(link, DashOptions(once=True, settle_s=1.5, width=120)) == 0
    lines = capsys.readouterr().out.splitlines()
    assert "online" in line_of(lines, "r1") and "online" in line_of(lines, "r2")
    assert any(f"fleet {fleet}" in line for line in lines)


@pytest.mark.integration
def test_run_attached_on_an_open_session_stops_when_told(workers, port, fleet, capsys):
    fake_fleet.start(workers, port, fleet, "--robots", "2", "--duration", "15")
    end = time.monotonic() + 2.0
    with Session(loopback(free_port(), (port,), fleet=fleet), "launcher") as session:
        dashboard.run_attached(session, until=lambda: time.monotonic() > end, options=DashOptions(width=120),
                               scenario=load_scenario("corridor"))
        assert not session.closed  # the caller's session stays the caller's
    lines = capsys.readouterr().out.splitlines()  # not a terminal: rich prints the last frame
    assert "online" in line_of(lines, "r1") and any("obst: scenario map" in line for line in lines)


# ----------------------------------------------------------------- a real terminal
class Tmux:
    """A private tmux server (its own socket, in the test's folder) holding one detached
    session."""

    def __init__(self, name: str, folder: Path) -> None:
        self.base = ["tmux", "-S", str(folder / "tmux.sock")]
        self.target = name

    def run(self, *args: str) -> str:
        return subprocess.run(self.base + list(args), check=True, capture_output=True, text=True, timeout=10).stdout

    def start(self, command: str, width: int, height: int) -> None:
        self.run("new-session", "-d", "-s", self.target, "-x", str(width), "-y", str(height), command)

    def screen(self) -> list[str]:
        return self.run("capture-pane", "-p", "-t", self.target).splitlines()

    def wait(self, predicate, timeout_s: float) -> list[str]:
        deadline = time.monotonic() + timeout_s
        while True:
            lines = self.screen()
            if predicate(lines) or time.monotonic() > deadline:
                return lines
            time.sleep(0.2)

    def close(self) -> None:
        subprocess.run(self.base + ["kill-server"], capture_output=True, timeout=10)


def row_says(lines: list[str], robot_id: str, word: str) -> bool:
    return any(line.split()[:2] == [robot_id, word] for line in lines)


@pytest.mark.integration
@pytest.mark.skipif(shutil.which("tmux") is None, reason="tmux is not installed (apt-get install -y tmux)")
def test_dashboard_in_a_real_terminal(workers, port, fleet, tmp_path):
    fake_fleet.start(workers, port, fleet, "--robots", "3", "--duration", "20", "--join", "r4@2.0", "--leave", "r2@4.0")
    code = (
        "from swarmlink import loopback; from deploy.dashboard import main, DashOptions; "
        f"main(loopback({free_port()}, ({port},), fleet={fleet!r}), DashOptions(duration_s=15))"
    )
    command = f"cd {shlex.quote(str(REPO))} && {shlex.quote(sys.executable)} -c {shlex.quote(code)}; sleep 30"
    tmux = Tmux(fleet, tmp_path)
    try:
        tmux.start(command, 120, 30)
        # a person sees every robot come online, with its numbers, under a fleet line
        lines = tmux.wait(lambda ls: all(row_says(ls, r, "online") for r in ("r1", "r2", "r3")), 15.0)
        screen = "\n".join(lines)
        assert all(row_says(lines, r, "online") for r in ("r1", "r2", "r3")), screen
        assert f"fleet {fleet}" in screen and "collisions 0" in screen and "RTF" in screen
        assert "x,y m" in screen and "near m" in screen and "walk" in line_of(lines, "r1")
        # r4 joins
        lines = tmux.wait(lambda ls: row_says(ls, "r4", "online"), 10.0)
        assert row_says(lines, "r4", "online"), "\n".join(lines)
        # r2 leaves: it turns offline, the others stay online
        lines = tmux.wait(lambda ls: row_says(ls, "r2", "offline") and "online 3/4" in "\n".join(ls), 10.0)
        assert row_says(lines, "r2", "offline") and "online 3/4" in "\n".join(lines), "\n".join(lines)
        assert all(row_says(lines, r, "online") for r in ("r1", "r3", "r4"))
        # the terminal is made 60 columns wide: still one line per robot, fewer columns
        tmux.run("resize-window", "-t", fleet, "-x", "60")
        narrow = lambda ls: (any("hidden: mode" in line for line in ls)  # noqa: E731
                             and all(row_says(ls, r, "online") for r in ("r1", "r3", "r4")))
        lines = tmux.wait(narrow, 5.0)
        screen = "\n".join(lines)
        assert "hidden: mode" in screen, screen
        assert all(len(line) <= 60 for line in lines)
        assert all(row_says(lines, r, "online") for r in ("r1", "r3", "r4")), screen
        assert row_says(lines, "r2", "offline"), screen
        header = next(line for line in lines if line.split()[:2] == ["robot", "link"])
        assert "near m" in header and " h " in f"{header} "
    finally:
        tmux.close()
