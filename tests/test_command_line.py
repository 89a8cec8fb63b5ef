"""Command lines built from typed values (``deploy/command_line.py``): ``--set`` values read
back to the identical value, and the agent and simulator argv parse to what was asked for."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from deploy.command_line import (
    AgentOptions, agent_argv, agent_options, format_override, link_args, parse_set_items, sim_argv,
)
from scenarios.registry import ScenarioRef
from scenarios.scoring import run_succeeded
from swarm.cli import build_parser

ROUND_TRIP = [
    0, 1, -7, 10**12,
    0.1, 0.6, 1e-4, 1e-5, 2.5e-7, 1e16, 3.0, -0.0, 1 / 3, math.pi, math.inf, -math.inf,
    True, False,
    "ipopt", "sqp-daqp", "", "1", "0.1", "true", "a b", " padded ", "x=y", "#hash", 'quote"d', "back\\slash",
    "[1]", "inf", "nan", "é", "line\nbreak",
]


@pytest.mark.parametrize("value", ROUND_TRIP, ids=repr)
def test_a_formatted_override_reads_back_to_the_identical_value(value):
    (back,) = parse_set_items([f"key={format_override(value)}"]).values()
    assert type(back) is type(value) and back == value
    if isinstance(value, float):
        assert math.copysign(1.0, back) == math.copysign(1.0, value)  # -0.0 stays -0.0


def test_nan_reads_back_as_nan():
    (back,) = parse_set_items([f"key={format_override(math.nan)}"]).values()
    assert isinstance(back, float) and math.isnan(back)


def test_only_scalar_overrides_have_a_text_form():
    with pytest.raises(TypeError, match="bool, int, float or str"):
        format_override([1, 2])


def test_set_items_type_their_values_and_need_a_key():
    assert parse_set_items(["v_max=0.6", " horizon = 14 ", "solver=ipopt", "deadlock_resolution=false"]) == {
        "v_max": 0.6, "horizon": 14, "solver": "ipopt", "deadlock_resolution": False}
    for bad in ("v_max", "=1"):
        with pytest.raises(ValueError, match="KEY=VALUE"):
            parse_set_items([bad])


def test_agent_argv_parses_back_to_every_value():
    ref = ScenarioRef.of("circle-swap", {"robots": 4, "radius": "3"}, 7)
    options = AgentOptions(controller="analytic", deadlock_resolution=False,
                           overrides={"v_max": 0.55, "horizon": 14, "solver": "ipopt"}, fleet_file=Path("f.toml"))
    link = link_args(connect=["tcp/127.0.0.1:1", "tcp/127.0.0.1:2"], listen=["tcp/127.0.0.1:3"],
                     config_file=Path("z.json5"), multicast=False, fleet="lab")
    argv = agent_argv(ref, "r2", options, lockstep=True, link=link)
    args = build_parser().parse_args(argv)
    assert (args.verb, args.scenario, args.param, args.seed, args.robot) == (
        "agent", "circle-swap", ["robots=4", "radius=3"], 7, ["r2"])
    assert args.controller == "analytic" and args.no_deadlock_resolution and args.lockstep
    assert args.fleet_file == Path("f.toml")
    assert parse_set_items(args.set) == options.overrides
    assert args.connect == ["tcp/127.0.0.1:1", "tcp/127.0.0.1:2"] and args.listen == ["tcp/127.0.0.1:3"]
    assert args.config == Path("z.json5") and args.no_multicast and args.fleet == "lab" and args.mode is None


def test_default_agent_options_add_no_flags():
    assert agent_options(AgentOptions(), lockstep=False) == []
    assert agent_argv(ScenarioRef("paper-scenario-1"), "r1") == ["agent", "paper-scenario-1", "--robot", "r1"]


def test_agent_argv_hosts_several_robots_and_parses_back():
    argv = agent_argv(ScenarioRef("paper-scenario-1"), ("r1", "r2", "r3"))
    assert argv == ["agent", "paper-scenario-1", "--robot", "r1", "--robot", "r2", "--robot", "r3"]
    assert build_parser().parse_args(argv).robot == ["r1", "r2", "r3"]


def test_sim_argv_parses_back_to_every_value(tmp_path):
    argv = sim_argv(ScenarioRef.of("crossing", {"groups": "4"}), lockstep=True, duration_s=4.0,
                    results=tmp_path / "sim.json", link=link_args(mode="peer", listen=["tcp/127.0.0.1:9"]))
    args = build_parser().parse_args(argv)
    assert (args.verb, args.scenario, args.param, args.seed) == ("sim", "crossing", ["groups=4"], None)
    assert args.lockstep and args.duration == 4.0 and args.results == tmp_path / "sim.json"
    assert args.mode == "peer" and args.listen == ["tcp/127.0.0.1:9"] and not args.no_multicast
    assert not args.protective_stop
    assert build_parser().parse_args(sim_argv(ScenarioRef("doorway"), protective_stop=True)).protective_stop
    assert not args.start_with_fleet  # lockstep waits for the fleet anyway
    assert build_parser().parse_args(sim_argv(ScenarioRef("doorway"), start_with_fleet=True)).start_with_fleet


def test_scenario_ref_label_and_args():
    ref = ScenarioRef.of("circle-swap", {"robots": "8", "radius": "3"}, 2)
    assert ref.label == "circle-swap:robots=8,radius=3" and ScenarioRef("paper-scenario-1").label == "paper-scenario-1"
    assert ref.args() == ("circle-swap", "-p", "robots=8", "-p", "radius=3", "--seed", "2")
    assert len(ref.load().robots) == 8 and ref.load().seed == 2


def test_a_run_succeeds_only_with_every_robot_home_and_nothing_hit():
    assert run_succeeded(robots=3, reached=3, collisions=0, falls=0)
    assert not run_succeeded(robots=3, reached=2, collisions=0, falls=0)
    assert not run_succeeded(robots=3, reached=3, collisions=1, falls=0)
    assert not run_succeeded(robots=3, reached=3, collisions=0, falls=1)
