"""The ``swarm`` command line. It only parses arguments and calls each part's ``main``."""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import time
from pathlib import Path
from typing import Callable, Sequence

from agent.filters import FILTER_NAMES
from scenarios.model import ROBOT_TYPES, RobotSpec, default_of

DEFAULT_FOXGLOVE_PORT = 8765  # deploy.view.DEFAULT_PORT, not imported here: the SDK loads slowly

log = logging.getLogger("swarm")


# ---------------------------------------------------------------- shared flags
def add_connection_flags(parser: argparse.ArgumentParser) -> None:
    """The connection flags every networked verb takes (precedence: file < env < flags)."""
    group = parser.add_argument_group("connection")
    group.add_argument("--mode", choices=("peer", "client", "router"), help="Zenoh mode (default peer)")
    group.add_argument("--connect", action="append", metavar="ENDPOINT", help="endpoint to connect to, e.g. tcp/10.0.0.2:7447 (repeatable)")
    group.add_argument("--listen", action="append", metavar="ENDPOINT", help="endpoint to listen on (repeatable)")
    group.add_argument("--config", type=Path, metavar="FILE", help="Zenoh json5 config file (env SWARM_ZENOH_CONFIG)")
    group.add_argument("--no-multicast", action="store_true", help="disable multicast scouting")
    group.add_argument("--fleet", help="fleet namespace (env SWARM_FLEET, default 'default')")
    group.add_argument("--cell-m", type=float, metavar="M",
                       help="side of the cells neighbour data is published into, m (env SWARM_CELL_M, default 4; "
                            "0: every agent hears the whole fleet); the same for every process of a fleet")


def link_config_from(args: argparse.Namespace, base=None):
    """defaults (or ``base``, e.g. from a fleet file) < environment < command line."""
    from swarmlink.config import LinkConfig

    config = base if base is not None else LinkConfig.from_env()
    return config.with_overrides(
        mode=args.mode,
        connect=tuple(args.connect) if args.connect else None,
        listen=tuple(args.listen) if args.listen else None,
        config_file=args.config,
        multicast=False if args.no_multicast else None,
        fleet=args.fleet,
        cell_m=args.cell_m,
    )


def add_protective_stop_flag(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--protective-stop", action="store_true",
                        help="every simulated robot driver's own scan-based protective stop on (default off)")


def add_via_flag(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--via", choices=("ros2",),
                        help="robots through ROS 2: swarm sim --ros2 plus one swarm driver ros2 per robot "
                             "(real time; needs the ros2 extra)")


def add_layout_flags(parser: argparse.ArgumentParser) -> None:
    """How a local fleet is laid out in processes (deploy.launch.fleet_layout)."""
    parser.add_argument("--agents-per-process", type=int, metavar="K",
                        help="host K robots' agents per process (default 1; 8 past 32 robots): "
                             "each still its own agent")
    parser.add_argument("--network", choices=("mesh", "router"),
                        help="mesh: every process a peer of the others (default, at any size); router: clients of "
                             "one swarm router")


def add_scenario_args(parser: argparse.ArgumentParser, optional: bool = False) -> None:
    parser.add_argument("scenario", metavar="SCENARIO", nargs="?" if optional else None,
                        help="a TOML file, a shipped scenario or a family name")
    parser.add_argument("-p", "--param", action="append", default=[], metavar="KEY=VALUE",
                        help="family parameter (repeatable)")
    parser.add_argument("--seed", type=int, help="random seed (obstacle fields, noise)")


def parse_params(items: list[str]) -> dict[str, str]:
    params = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ValueError(f"-p expects KEY=VALUE, got {item!r}")
        params[key.strip()] = value.strip()
    return params


def scenario_ref_from(args: argparse.Namespace):
    """The ScenarioRef that SCENARIO, ``-p`` and ``--seed`` name."""
    from scenarios.registry import ScenarioRef

    return ScenarioRef.of(args.scenario, parse_params(args.param), args.seed)


def load_scenario_from(args: argparse.Namespace):
    return scenario_ref_from(args).load()


def _print_json(report: dict) -> None:
    print(json.dumps(report, indent=2))


def add_chaos_flags(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("chaos (SIGKILL processes mid-run; crashed agents are restarted)")
    group.add_argument("--kill", action="append", default=[], metavar="ID@T",
                       help="SIGKILL robot ID's agent (or 'sim', the simulator) at simulated time T s (repeatable)")
    group.add_argument("--chaos", metavar="kill=RATE[,seed=N]",
                       help="SIGKILL random agents, RATE per simulated second over the fleet (seed: the scenario's)")


def chaos_from(args: argparse.Namespace) -> dict:
    """``kills`` and ``chaos`` of a LaunchConfig/EvalConfig from ``--kill`` and ``--chaos``."""
    from deploy.chaos import parse_chaos, parse_kill

    return {"kills": tuple(parse_kill(text) for text in args.kill),
            "chaos": parse_chaos(args.chaos) if args.chaos else None}


# ---------------------------------------------------------------- verbs
def _bench_link(args: argparse.Namespace) -> int:
    from swarmlink.bench import LinkBenchConfig, main

    report = main(LinkBenchConfig(pings=args.pings, messages=args.messages, rounds=args.rounds, json_out=args.json))
    _print_json({k: v for k, v in report.items() if k != "config"})
    return 0


def _bench_mesh(args: argparse.Namespace) -> int:
    from swarmlink.bench import MeshBenchConfig, mesh_main

    if args.sizes:
        from swarmlink.cells_bench import CellsBenchConfig, main as cells_main

        sizes = tuple(int(n) for n in args.sizes.split(",") if n.strip())
        _print_json(cells_main(CellsBenchConfig(
            sizes=sizes, density=args.density, range_m=args.range_m, cell_m=args.cell_m, rate_hz=args.rate or 10.0,
            duration_s=args.duration, peer_mesh=args.peer_mesh, baseline=not args.no_baseline, json_out=args.json)))
        return 0
    report = mesh_main(
        MeshBenchConfig(peers=args.peers, rate_hz=args.rate or 50.0, duration_s=args.duration, aligned=args.aligned,
                        json_out=args.json)
    )
    _print_json(report)
    return 0


def _bench_sim(args: argparse.Namespace) -> int:
    from simhost.bench import BenchConfig, main
    from simhost.gait import GaitConfig
    from simhost.mjcf import PhysicsConfig
    from simhost.world import WorldConfig

    world = WorldConfig(
        physics=PhysicsConfig(timestep=args.physics_dt),
        gait=GaitConfig(rate_hz=args.control_rate),
        locomotion="kinematic" if args.kinematic else "legged",
    )
    report = main(BenchConfig(
        robots=args.robots, robot_type=args.type, duration_s=args.duration, seed=args.seed,
        json_out=str(args.json) if args.json else None, world=world,
    ))
    _print_json(report)
    return 0


def _bench_control(args: argparse.Namespace) -> int:
    from agent.bench import main
    from agent.config import ControllerConfig

    overrides = {"safety_filter": args.controller} if args.controller else {}
    if args.solver:
        overrides["solver"] = args.solver
    report = main(ControllerConfig.from_overrides(overrides), filters=tuple(args.filters.split(",")),
                  solvers=tuple(args.solvers.split(",")) if args.solvers else None, duration_s=args.duration,
                  peer=args.peer)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(report, indent=2) + "\n")
    _print_json(report)
    return 0


def _parse_sizes(text: str) -> tuple[int, ...]:
    try:
        sizes = tuple(int(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise ValueError(f"--sizes expects N,N,..., got {text!r}") from None
    if not sizes:
        raise ValueError("--sizes needs at least one fleet size")
    return sizes


def _bench_fleet(args: argparse.Namespace) -> int:
    from deploy.bench_fleet import Connection, FleetBenchConfig, main
    from deploy.command_line import parse_set_items

    report = main(FleetBenchConfig(
        sizes=_parse_sizes(args.sizes), scenario=args.scenario, params=parse_params(args.param), seed=args.seed,
        duration_s=args.duration, warmup_s=args.warmup, controller=args.controller,
        overrides=parse_set_items(args.set), max_late_fraction=args.max_late, keep_going=args.keep_going,
        connection=Connection(mode=args.mode, connect=tuple(args.connect or ()), listen=tuple(args.listen or ()),
                              config_file=args.config, fleet=args.fleet),
        agents_per_process=args.agents_per_process, network=args.network,
        log_dir=args.logs, json_out=args.json,
    ))
    _print_json({**report, "sizes": [{k: v for k, v in row.items() if k not in ("per_agent", "per_process")}
                                     for row in report["sizes"]]})
    return 0 if report["sizes"] and all("error" not in r for r in report["sizes"]) else 1


def _bench_filter(args: argparse.Namespace) -> int:
    from models.bench import BenchConfig, main

    _print_json(main(BenchConfig(ticks=args.ticks, model_path=args.model, json_out=args.json)))
    return 0


def _bench_faults(args: argparse.Namespace) -> int:
    from deploy.faults import main, markdown_table, matrix_config

    report = main(matrix_config(args.quick, controller=args.controller, json_out=args.json,
                                markdown_out=args.markdown, log_dir=args.logs))
    print(markdown_table(report), end="")
    return 0 if all("error" not in c for c in report["cells"]) else 1


def _router(args: argparse.Namespace) -> int:
    from swarmlink.router import main

    config = link_config_from(args).with_overrides(mode="router")
    return main(config)


def _sim(args: argparse.Namespace) -> int:
    from simhost.driver import DriverConfig
    from simhost.host import SimConfig, main
    from simhost.protective_stop import ProtectiveStop

    config = SimConfig(
        scenario=load_scenario_from(args),
        link=link_config_from(args),
        lockstep=args.lockstep,
        start_with_fleet=args.start_with_fleet,
        duration_s=args.duration,
        results_path=args.results,
        stop_when_done=not args.no_stop_when_done,
        driver=DriverConfig(protective_stop=ProtectiveStop(enabled=args.protective_stop)),
    )
    if args.ros2:  # ROS 2 is an extra: imported only when asked for
        from ros2bridge.sim import main
    results = main(config)
    gt = results["ground_truth"]
    log.info("sim done: %.1f s, %d collisions, %d falls, %d/%d at goal, %d protective stops", results["sim_time_s"],
             gt["collisions"], gt["falls"], results["reached"], results["robots"], results["protective_stops"])
    return 0


def _agent(args: argparse.Namespace) -> int:
    import dataclasses

    from agent.config import config_for_scenario
    from agent.process import AgentConfig, main
    from deploy.command_line import parse_set_items
    from deploy.fleet import agent_config, link_config, load_fleet
    from swarmlink.config import LinkConfig

    overrides = parse_set_items(args.set)
    if args.controller:
        overrides["safety_filter"] = args.controller
    if args.no_deadlock_resolution:
        overrides["deadlock_resolution"] = False
    robots = list(dict.fromkeys(args.robot))
    if args.fleet_file:  # fleet file < environment < flags
        if len(robots) > 1:
            raise ValueError("swarm agent --fleet-file runs one robot's agent: give one --robot")
        fleet = load_fleet(args.fleet_file)
        link = link_config_from(args, LinkConfig.from_env(link_config(fleet, robots[0])))
        config = agent_config(fleet, robots[0], link)
        if overrides:
            config = dataclasses.replace(config, controller=config.controller.replace(**overrides))
        if args.lockstep:
            config = dataclasses.replace(config, lockstep=True)
        return main(config)
    if not args.scenario:
        raise ValueError("swarm agent needs a SCENARIO or --fleet-file")
    scenario = load_scenario_from(args)
    for rid in robots:
        scenario.robot(rid)  # a clear error for an unknown robot id
    configs = [AgentConfig(
        scenario=scenario,
        robot_id=rid,
        link=link_config_from(args),
        controller=config_for_scenario(scenario, overrides, rid),
        lockstep=args.lockstep,
    ) for rid in robots]
    if len(configs) == 1:
        return main(configs[0])
    from agent.host import main as host_main

    return host_main(configs)


def _eval(args: argparse.Namespace) -> int:
    from deploy.command_line import parse_set_items
    from deploy.evaluate import EvalConfig, main
    from deploy.matrix import parse_entry
    from scenarios.registry import ScenarioRef

    if args.suite:
        return _eval_suite(args)
    if not args.scenario:
        raise ValueError("give a SCENARIO (or --suite NAME|FILE)")
    if args.matrix or len(args.scenario) > 1:
        return _eval_matrix(args)
    if args.param and ":" in args.scenario[0]:
        raise ValueError("give family parameters either with -p or as SPEC:key=value, not both")
    spec, inline, resolution = parse_entry(args.scenario[0])  # the matrix's SPEC[:k=v,...][!nodl]
    report = main(EvalConfig(
        scenario=ScenarioRef.of(spec, inline or parse_params(args.param), args.seed),
        controller=args.controller,
        deadlock_resolution=resolution and not args.no_deadlock_resolution,
        overrides=parse_set_items(args.set),
        json_out=args.json,
        log_dir=args.logs,
        record=args.record,
        **chaos_from(args),
        protective_stop=args.protective_stop,
        via=args.via,
        agents_per_process=args.agents_per_process,
        network=args.network,
    ))
    _print_json({k: v for k, v in report.items() if k not in ("formation_series", "final_poses")})
    return _run_exit_code(report["partial"], report["partial_reason"])


def _run_exit_code(partial: bool, reason: str | None) -> int:
    """0 for a complete run; 130 when Ctrl-C cut it short, 1 when anything else did."""
    from deploy.launch import INTERRUPTED

    if not partial:
        return 0
    log.error("partial run: %s", reason)
    return 130 if reason == INTERRUPTED else 1


def _eval_suite(args: argparse.Namespace) -> int:
    from deploy.command_line import parse_set_items
    from deploy.suites import SuiteConfig, main, print_summary

    single_run = (("SCENARIO", args.scenario), ("-p", args.param), ("--seed", args.seed is not None),
                  ("--controller", args.controller), ("--json", args.json),
                  ("--logs", args.logs), ("--record", args.record), ("--matrix", args.matrix),
                  ("--repeat", args.repeat), ("--plots", args.plots), ("--kill", args.kill), ("--chaos", args.chaos),
                  ("--no-deadlock-resolution", args.no_deadlock_resolution), ("--via", args.via),
                  ("--agents-per-process", args.agents_per_process), ("--network", args.network))
    for flag, given in single_run:
        if given:
            raise ValueError(f"{flag} does not apply to a suite: the suite file names its runs")
    if args.out is None:
        raise ValueError("a suite needs --out DIR (where its runs and results go)")
    results = main(SuiteConfig(
        suite=args.suite, out_dir=args.out, jobs=args.jobs, retry_failed=args.retry_failed,
        controllers=tuple(args.controllers.split(",")) if args.controllers else None,
        protective_stop=args.protective_stop, overrides=tuple(parse_set_items(args.set).items()),
        max_robots=args.max_robots,
    ))
    print_summary(results)
    return 0 if all("error" not in r for r in results["runs"]) else 1


def _eval_matrix(args: argparse.Namespace) -> int:
    from deploy.command_line import parse_set_items
    from deploy.matrix import MatrixConfig, main, print_table

    if args.param:
        raise ValueError("in matrix mode give parameters per scenario as SPEC:key=value,key=value")
    for flag, given in (("--json", args.json), ("--logs", args.logs), ("--record", args.record),
                        ("--kill", args.kill), ("--chaos", args.chaos), ("--via", args.via),
                        ("--no-deadlock-resolution", args.no_deadlock_resolution),
                        ("--agents-per-process", args.agents_per_process), ("--network", args.network)):
        if given:
            raise ValueError(f"{flag} is for one run; in matrix mode use --out "
                             "(and SPEC!nodl for no deadlock resolution)")
    seeds: tuple = tuple(range(args.repeat)) if args.repeat else (args.seed,)
    controllers = tuple(args.controllers.split(",")) if args.controllers else (args.controller or "sapie",)
    rows = main(MatrixConfig(
        scenarios=tuple(args.scenario), controllers=controllers, seeds=seeds,
        out_dir=args.out or Path("out/matrix"), plots=args.plots, overrides=parse_set_items(args.set),
        protective_stop=args.protective_stop,
    ))
    print_table(rows)
    return 0 if all("error" not in r for r in rows) else 1


def _launch_config(args: argparse.Namespace, scenario, out: Path | None, fleet_file: Path | None = None):
    """``scenario``: a ScenarioRef; ``fleet_file``: the agents' settings come from it."""
    from deploy.launch import LaunchConfig

    record = args.record if args.record is not None else (out / "run.mcap" if out else None)
    if args.video and record is None:
        raise ValueError("--video needs a recording: give --out DIR or --record OUT.mcap")
    return LaunchConfig(
        scenario=scenario,
        controller=args.controller,
        deadlock_resolution=not args.no_deadlock_resolution,
        lockstep=args.lockstep,
        dashboard=not args.headless,
        record=record,
        plots_dir=(out / "plots") if out else None,
        video=(record.with_suffix(".mp4") if args.video else None),
        log_dir=(out / "logs") if out else None,
        fleet_file=fleet_file,
        **chaos_from(args),
        protective_stop=args.protective_stop,
        foxglove_port=args.foxglove,
        via=args.via,
    )


def _fleet_file(spec: str):
    """The parsed fleet file if SPEC is one (a TOML with a top-level ``fleet`` key), else None."""
    import tomllib

    path = Path(spec)
    if path.suffix != ".toml" or not path.is_file():
        return None
    try:
        table = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError:
        return None  # the scenario parser reports the syntax error with its line
    if "fleet" not in table or "robots" in table:
        return None
    from deploy.fleet import load_fleet

    return load_fleet(path)


def _print_summary(summary: dict) -> None:
    from rich.console import Console
    from rich.table import Table

    table = Table(title=f"swarm: {summary['scenario']}", show_header=False)
    for key, value in summary.items():
        if key == "plots":
            value = f"{len(value)} PNGs in {Path(value[0]).parent}" if value else "-"
        elif isinstance(value, float):
            value = f"{value:.3f}"
        table.add_row(key.replace("_", " "), str(value))
    Console().print(table)


def _headless_rendering(args: argparse.Namespace) -> None:
    """MuJoCo renders off-screen through EGL unless told otherwise (set before it loads)."""
    if getattr(args, "video", False):
        os.environ.setdefault("MUJOCO_GL", "egl")


def _launch(args: argparse.Namespace) -> int:
    import dataclasses

    _headless_rendering(args)
    from deploy.launch import main

    fleet = _fleet_file(args.scenario)
    if fleet is not None:  # every robot of the fleet file, here, on loopback
        config = _launch_config(args, fleet.scenario_ref, args.out, fleet_file=Path(args.scenario))
        if fleet.sim is not None and fleet.sim.protective_stop:
            config = dataclasses.replace(config, protective_stop=True)
    else:
        config = _launch_config(args, scenario_ref_from(args), args.out)
    summary = main(config)
    _print_summary(summary)
    return _run_exit_code(summary["partial"], summary["partial_reason"])


def _demo(args: argparse.Namespace) -> int:
    from deploy.launch import main
    from scenarios.registry import ScenarioRef

    _headless_rendering(args)
    out = args.out or Path("runs") / time.strftime("demo-%Y%m%d-%H%M%S")
    summary = main(_launch_config(args, ScenarioRef(args.scenario), out))
    _print_summary(summary)
    return _run_exit_code(summary["partial"], summary["partial_reason"])


def _add_launch_flags(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--controller", choices=FILTER_NAMES, help="safety filter")
    parser.add_argument("--no-deadlock-resolution", action="store_true")
    parser.add_argument("--lockstep", action="store_true", help="lockstep instead of real time")
    parser.add_argument("--headless", action="store_true", help="plain status lines instead of the dashboard")
    parser.add_argument("--record", type=Path, metavar="OUT.mcap", help="record every message to MCAP")
    parser.add_argument("--out", type=Path, metavar="DIR", help="recording, plots and logs go here")
    parser.add_argument("--video", action="store_true", help="an MP4 of the recording at the end (swarm render)")
    parser.add_argument("--foxglove", nargs="?", type=int, const=DEFAULT_FOXGLOVE_PORT, metavar="PORT",
                        help=f"a live Foxglove view on ws://127.0.0.1:PORT (default {DEFAULT_FOXGLOVE_PORT})")
    add_chaos_flags(parser)
    add_protective_stop_flag(parser)
    add_via_flag(parser)


def _add_run_verbs(sub: argparse._SubParsersAction) -> None:
    sim = sub.add_parser("sim", help="run the MuJoCo world behind the robot-driver interface")
    add_scenario_args(sim)
    sim.add_argument("--lockstep", action="store_true", help="advance only when every agent answered a tick")
    sim.add_argument("--start-with-fleet", action="store_true",
                     help="real time: hold the clock at 0 until every agent of the scenario is up")
    sim.add_argument("--duration", type=float, help="sim seconds to run (default: the scenario's time limit)")
    sim.add_argument("--results", type=Path, metavar="OUT", help="write ground truth and scores as JSON")
    sim.add_argument("--no-stop-when-done", action="store_true",
                     help="run the whole duration even once every robot is at its goal")
    sim.add_argument("--ros2", action="store_true",
                     help="present every robot as a ROS 2 robot (/ID/cmd_vel, /ID/odom, /ID/scan; real time; "
                          "needs the ros2 extra); bridge each with swarm driver ros2")
    add_protective_stop_flag(sim)
    add_connection_flags(sim)
    sim.set_defaults(run=_sim)

    agent = sub.add_parser("agent", help="run one robot's controller")
    add_scenario_args(agent, optional=True)
    agent.add_argument("--robot", required=True, action="append", metavar="ID",
                       help="the robot (repeat to host several robots' agents in this process, each its own "
                            "agent and thread, sharing one session: for large simulated fleets)")
    agent.add_argument("--fleet-file", type=Path, metavar="FLEET.toml", help="take scenario, controller and connection from a fleet file")
    agent.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="controller override (repeatable)")
    agent.add_argument("--controller", choices=FILTER_NAMES, help="safety filter")
    agent.add_argument("--no-deadlock-resolution", action="store_true")
    agent.add_argument("--lockstep", action="store_true", help="follow the simulator's ticks")
    add_connection_flags(agent)
    agent.set_defaults(run=_agent)

    demo = sub.add_parser("demo", help="the main job: paper scenario 1, one agent per robot, dashboard")
    demo.add_argument("--scenario", default="paper-scenario-1", help=argparse.SUPPRESS)
    _add_launch_flags(demo)
    demo.set_defaults(run=_demo, controller="sapie")  # the main job shows the paper's method

    launch = sub.add_parser("launch", help="run any scenario: simulator + one agent process per robot")
    add_scenario_args(launch)
    _add_launch_flags(launch)
    launch.set_defaults(run=_launch)

    ev = sub.add_parser("eval", help="headless lockstep run with real agent processes; JSON out")
    ev.add_argument("scenario", nargs="*", metavar="SCENARIO",
                    help="a TOML file, a shipped scenario or a family; several (SPEC[:k=v,...]) make a matrix")
    ev.add_argument("-p", "--param", action="append", default=[], metavar="KEY=VALUE", help="family parameter")
    ev.add_argument("--seed", type=int)
    ev.add_argument("--controller", choices=FILTER_NAMES)
    ev.add_argument("--no-deadlock-resolution", action="store_true")
    ev.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="controller override for every agent")
    ev.add_argument("--json", type=Path, metavar="OUT")
    ev.add_argument("--logs", type=Path, metavar="DIR", help="keep every process's log here")
    ev.add_argument("--record", type=Path, metavar="OUT.mcap", help="record the run to MCAP")
    add_layout_flags(ev)
    add_chaos_flags(ev)
    add_protective_stop_flag(ev)
    add_via_flag(ev)
    matrix = ev.add_argument_group("matrix mode (controllers x scenarios x seeds)")
    matrix.add_argument("--matrix", action="store_true", help="matrix mode even for one scenario")
    matrix.add_argument("--controllers", metavar="A,B", help="comma-separated controllers")
    matrix.add_argument("--repeat", type=int, metavar="N", help="seeds 0..N-1")
    matrix.add_argument("--out", type=Path, metavar="DIR", help="results.json/.csv/.md (default out/matrix)")
    matrix.add_argument("--plots", action="store_true", help="record each cell and write its PNGs")
    suite = ev.add_argument_group("suite mode (--controllers, --out, --set and --protective-stop apply too)")
    suite.add_argument("--suite", metavar="NAME|FILE", help="a shipped suite (smoke, standard, robustness) or a suite file")
    suite.add_argument("--jobs", type=int, default=1, metavar="N", help="runs at once (default 1)")
    suite.add_argument("--retry-failed", action="store_true", help="rerun the stored runs that failed")
    suite.add_argument("--max-robots", type=int, metavar="N",
                       help="only the runs of at most N robots (a later call with a larger N resumes the rest)")
    ev.set_defaults(run=_eval)


def _driver_ros2(args: argparse.Namespace) -> int:
    from ros2bridge.convert import FrameOffset
    from ros2bridge.driver import main, parse_footprint, resolve_config
    from simhost.driver import DriverConfig
    from simhost.protective_stop import ProtectiveStop
    from swarmlink.config import LinkConfig

    file_settings: dict = {}
    base_link = None
    if args.fleet_file:  # fleet file < environment < flags
        from deploy.fleet import driver_link_config, load_fleet, resolve

        fleet = load_fleet(args.fleet_file)
        deployment = resolve(fleet, args.robot)
        base_link = LinkConfig.from_env(driver_link_config(fleet, args.robot))
        file_settings = {"file_namespace": deployment.ros2.namespace, "file_frame_offset": deployment.ros2.offset()}
    config = resolve_config(
        args.robot, link_config_from(args, base_link), **file_settings,
        namespace=args.namespace,
        frame_offset=FrameOffset.parse(args.frame_offset) if args.frame_offset is not None else None,
        domain_id=args.ros_domain_id,
        results_path=args.results,
        driver=DriverConfig(protective_stop=ProtectiveStop(enabled=args.protective_stop)),
        footprint=parse_footprint(args.footprint) if args.footprint else None,
    )
    main(config)
    return 0


def _add_driver(sub: argparse._SubParsersAction) -> None:
    driver = sub.add_parser("driver", help="a hardware driver: one real robot behind the robot interface")
    kinds = driver.add_subparsers(dest="driver", required=True, metavar="KIND")
    ros2 = kinds.add_parser("ros2", help="bridge one ROS 2 robot (cmd_vel, odom, scan); needs the ros2 extra")
    ros2.add_argument("--robot", required=True, metavar="ID")
    ros2.add_argument("--namespace", metavar="NS",
                      help="the robot's ROS namespace (env SWARM_ROS2_NAMESPACE; default /ID; '/' for bare topics)")
    ros2.add_argument("--frame-offset", metavar="X,Y,YAW",
                      help="the robot's odom frame in the fleet's world frame, m, m, rad "
                           "(env SWARM_ROS2_FRAME_OFFSET; default 0,0,0)")
    ros2.add_argument("--fleet-file", type=Path, metavar="FLEET.toml",
                      help="take connection, namespace and frame offset from a fleet file")
    ros2.add_argument("--ros-domain-id", type=int, metavar="N", help="ROS domain (default: env ROS_DOMAIN_ID)")
    ros2.add_argument("--results", type=Path, metavar="OUT", help="write the driver's counts as JSON at exit")
    ros2.add_argument("--protective-stop", action="store_true",
                      help="the driver's own scan-based protective stop on (needs --footprint)")
    ros2.add_argument("--footprint", metavar="FRONT,REAR,HALF_WIDTH",
                      help="the robot's plan-view extent about the scan origin, m, legs included")
    add_connection_flags(ros2)
    ros2.set_defaults(run=_driver_ros2)


def _dash(args: argparse.Namespace) -> int:
    from deploy.dashboard import DashOptions, main

    return main(link_config_from(args), DashOptions(
        refresh_hz=args.refresh, duration_s=args.duration, once=args.once, screen=args.screen,
        width=args.width, scenario=args.scenario,
    ))


def _record(args: argparse.Namespace) -> int:
    from deploy.recorder import main

    scenario = load_scenario_from(args) if args.scenario else None
    return main(link_config_from(args), args.output, args.duration, scenario=scenario)


def _plot(args: argparse.Namespace) -> int:
    from deploy.plots import main

    for path in main(args.recording, args.output, args.scenario):
        print(path)
    return 0


def _render(args: argparse.Namespace) -> int:
    os.environ.setdefault("MUJOCO_GL", "egl")  # before anything imports mujoco: headless
    from deploy.render import RenderConfig, main

    _print_json(main(RenderConfig(recording=args.recording, output=args.output, fps=args.fps, speed=args.speed,
                                  width=args.width, height=args.height, scenario=args.scenario,
                                  max_frames=args.max_frames)))
    return 0


def _view(args: argparse.Namespace) -> int:
    from deploy.view import main

    scenario = load_scenario_from(args) if args.scenario else None
    return main(link_config_from(args), args.port, args.host, scenario, args.duration)


def _add_tool_verbs(sub: argparse._SubParsersAction) -> None:
    dash = sub.add_parser("dash", help="console dashboard of a running fleet")
    dash.add_argument("--refresh", type=float, default=5.0, metavar="HZ")
    dash.add_argument("--duration", type=float, metavar="S", help="exit after S seconds")
    dash.add_argument("--once", action="store_true", help="print one frame and exit")
    dash.add_argument("--screen", action="store_true", help="use the alternate screen")
    dash.add_argument("--width", type=int, metavar="COLS")
    dash.add_argument("--scenario", metavar="SPEC", help="scenario whose map gives obstacle distances")
    add_connection_flags(dash)
    dash.set_defaults(run=_dash)

    view = sub.add_parser("view", help="a live 3D view of a running fleet in Foxglove (WebSocket server)")
    view.add_argument("--port", type=int, default=DEFAULT_FOXGLOVE_PORT, help="0: any free port")
    view.add_argument("--host", default="127.0.0.1", help="the address to serve on")
    view.add_argument("--duration", type=float, metavar="S", help="exit after S seconds")
    view.add_argument("--scenario", metavar="SPEC", help="draw this scenario's world, goals and safety rings")
    view.add_argument("-p", "--param", action="append", default=[], metavar="KEY=VALUE")
    view.add_argument("--seed", type=int)
    add_connection_flags(view)
    view.set_defaults(run=_view)

    record = sub.add_parser("record", help="record every fleet message to MCAP")
    record.add_argument("-o", "--output", type=Path, required=True, metavar="OUT.mcap")
    record.add_argument("--duration", type=float, metavar="S")
    record.add_argument("--scenario", metavar="SPEC", help="store this scenario in the file (for plots)")
    record.add_argument("-p", "--param", action="append", default=[], metavar="KEY=VALUE")
    record.add_argument("--seed", type=int)
    add_connection_flags(record)
    record.set_defaults(run=_record)

    plot = sub.add_parser("plot", help="PNGs from an MCAP recording")
    plot.add_argument("recording", type=Path, metavar="RUN.mcap")
    plot.add_argument("-o", "--output", type=Path, required=True, metavar="DIR")
    plot.add_argument("--scenario", metavar="SPEC", help="scenario for obstacles (default: from the file)")
    plot.set_defaults(run=_plot)

    render = sub.add_parser("render", help="an MP4 of a recording, replayed in the MuJoCo world")
    render.add_argument("recording", type=Path, metavar="RUN.mcap")
    render.add_argument("-o", "--output", type=Path, required=True, metavar="OUT.mp4")
    render.add_argument("--fps", type=float, default=10.0, help="frames per video second (default 10)")
    render.add_argument("--speed", type=float, default=1.0, help="simulated seconds per video second (default 1)")
    render.add_argument("--width", type=int, default=640)
    render.add_argument("--height", type=int, default=480)
    render.add_argument("--max-frames", type=int, metavar="N")
    render.add_argument("--scenario", metavar="SPEC", help="scenario to draw (default: from the file)")
    render.set_defaults(run=_render)


def _train(args: argparse.Namespace) -> int:
    import dataclasses

    from models.train import TrainConfig, main  # imports torch: only here

    d = TrainConfig()
    given = lambda value, default: default if value is None else value  # noqa: E731
    config = dataclasses.replace(
        d, seed=given(args.seed, d.seed), steps=given(args.steps, d.steps), out_dir=given(args.out, d.out_dir),
        threads=given(args.threads, d.threads), time_limit_s=given(args.time_limit, d.time_limit_s),
        progress=not args.no_progress,
        data=dataclasses.replace(d.data, n_train=given(args.n_train, d.data.n_train)),
    )
    report = main(config)
    _print_json({k: report.get(k) for k in ("test", "derivative_test", "generalisation_test", "timing_s")})
    return 0


def _add_train(sub: argparse._SubParsersAction) -> None:
    train = sub.add_parser("train", help="train the SAPIE-CBF and export it to ONNX (needs the train extra)")
    train.add_argument("--seed", type=int, help="random seed (default 0)")
    train.add_argument("--steps", type=int, help="optimiser steps (default 6000)")
    train.add_argument("--out", type=Path, help="model, metadata and report folder (default agent/sapie/trained)")
    train.add_argument("--n-train", type=int, help="training scenes (default 60000)")
    train.add_argument("--threads", type=int, help="torch CPU threads, fixed for determinism (default 2)")
    train.add_argument("--time-limit", type=float, metavar="S", help="hard stop (default 840 s)")
    train.add_argument("--no-progress", action="store_true")
    train.set_defaults(run=_train)


def _acl(args: argparse.Namespace) -> int:
    from deploy.fleet import load_fleet, profile_path
    from swarmlink.security import FleetIdentities, write_acl_profile

    fleet = load_fleet(args.fleet_file)
    write_acl_profile(FleetIdentities(fleet.name, tuple(fleet.scenario.robot_ids)), args.output, profile_path(args.base))
    print(args.output)
    return 0


def _add_acl(sub: argparse._SubParsersAction) -> None:
    acl = sub.add_parser("acl", help="write a mutual-TLS Zenoh profile with the fleet's access control")
    acl.add_argument("fleet_file", type=Path, metavar="FLEET.toml")
    acl.add_argument("-o", "--output", type=Path, required=True, metavar="OUT.json5")
    acl.add_argument("--base", default="tls-mutual", help="profile to add the access control to")
    acl.set_defaults(run=_acl)


def _add_bench(sub: argparse._SubParsersAction) -> None:
    bench = sub.add_parser("bench", help="benchmarks that write JSON")
    kinds = bench.add_subparsers(dest="bench", required=True, metavar="KIND")
    link = kinds.add_parser("link", help="swarmlink vs raw zenoh: RTT and throughput ratios")
    link.add_argument("--pings", type=int, default=4000, help="round trips per path")
    link.add_argument("--messages", type=int, default=20000, help="samples per throughput block")
    link.add_argument("--rounds", type=int, default=6, help="throughput blocks per path")
    link.add_argument("--json", type=Path, metavar="OUT")
    link.set_defaults(run=_bench_link)
    sim = kinds.add_parser("sim", help="MuJoCo world: real-time factor and velocity tracking error")
    sim.add_argument("--robots", type=int, default=20)
    sim.add_argument("--robot-type", "--type", dest="type", choices=ROBOT_TYPES,
                     default=default_of(RobotSpec, "type"), help="robot type of every robot")
    sim.add_argument("--duration", type=float, default=120.0, help="simulated s")
    sim.add_argument("--seed", type=int, default=0)
    sim.add_argument("--physics-dt", type=float, default=0.002, metavar="S")
    sim.add_argument("--control-rate", type=float, default=100.0, metavar="HZ", help="gait controller rate")
    sim.add_argument("--kinematic", action="store_true", help="kinematic mode (base driven directly), not the default")
    sim.add_argument("--json", type=Path, metavar="OUT")
    sim.set_defaults(run=_bench_sim)
    control = kinds.add_parser("control", help="the full control step: nominal state + MPC + filter")
    control.add_argument("--controller", choices=FILTER_NAMES, help="filter of the headline figures")
    control.add_argument("--filters", default=",".join(FILTER_NAMES), help="filters to time")
    control.add_argument("--solvers", metavar="A,B", help="MPC solvers to compare (sqp-daqp,sqp-qrqp,sqp-osqp,ipopt,rti-daqp)")
    control.add_argument("--solver", help="solver of the headline figures (default: the controller's, sqp-daqp)")
    control.add_argument("--peer", choices=("do-mpc",),
                         help="also solve each solver's recorded MPC problems with this peer (needs do-mpc)")
    control.add_argument("--duration", type=float, default=20.0, help="simulated s per filter")
    control.add_argument("--json", type=Path, metavar="OUT")
    control.set_defaults(run=_bench_control)
    filt = kinds.add_parser("filter", help="the SAPIE-CBF filter alone: inference + QP per tick")
    filt.add_argument("--ticks", type=int, default=5000)
    filt.add_argument("--model", type=Path, help="ONNX model (default: the shipped one)")
    filt.add_argument("--json", type=Path, metavar="OUT")
    filt.set_defaults(run=_bench_filter)
    faults = kinds.add_parser("faults", help="loss and delay between agents: collisions, success, min separation (root)")
    faults.add_argument("--quick", action="store_true", help="two cells instead of the whole grid")
    faults.add_argument("--controller", choices=FILTER_NAMES)
    faults.add_argument("--json", type=Path, metavar="OUT")
    faults.add_argument("--markdown", type=Path, metavar="OUT.md")
    faults.add_argument("--logs", type=Path, metavar="DIR")
    faults.set_defaults(run=_bench_faults)
    fleet = kinds.add_parser("fleet", help="the largest fleet (simulator + one agent process per robot, or K per "
                                           "process) that runs in real time here: late ticks, command latency, "
                                           "CPU per agent")
    fleet.add_argument("scenario", metavar="SCENARIO", nargs="?", default="random-goals",
                       help="a family sized by -p robots=N (default random-goals; circle-swap also fits)")
    fleet.add_argument("-p", "--param", action="append", default=[], metavar="KEY=VALUE",
                       help="family parameter (repeatable; robots is set to each size)")
    fleet.add_argument("--seed", type=int, help="the family's seed")
    fleet.add_argument("--sizes", default="4,8,16,24,32", metavar="N,N,...",
                       help="fleet sizes, ramped in order (stops after the first that is not real time)")
    fleet.add_argument("--duration", type=float, default=20.0, help="measured wall s per size")
    fleet.add_argument("--warmup", type=float, default=5.0, help="simulated s after the world starts before measuring")
    fleet.add_argument("--max-late", type=float, default=0.01, metavar="FRACTION",
                       help="real time: at most this fraction of late ticks (default 0.01)")
    fleet.add_argument("--keep-going", action="store_true", help="try every size, even after one fails")
    fleet.add_argument("--controller", choices=FILTER_NAMES, help="safety filter of every agent")
    fleet.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                       help="controller override for every agent (e.g. solver=rti-daqp)")
    fleet.add_argument("--logs", type=Path, metavar="DIR", help="one log per process, per size")
    fleet.add_argument("--json", type=Path, metavar="OUT")
    add_layout_flags(fleet)
    add_connection_flags(fleet)
    fleet.set_defaults(run=_bench_fleet)
    mesh = kinds.add_parser("mesh", help="N peers all-to-all publishing state: delivery and latency")
    mesh.add_argument("--peers", type=int, default=20)
    mesh.add_argument("--rate", type=float, help="Hz per peer (default 50; 10 with --sizes)")
    mesh.add_argument("--duration", type=float, default=10.0, help="s")
    mesh.add_argument("--aligned", action="store_true",
                      help="all peers publish at the same instant (worst case) instead of each at its own phase")
    scale = mesh.add_argument_group("scaling (--sizes): walking peers at a constant density, each hearing its cells")
    scale.add_argument("--sizes", metavar="N,N,...", help="fleet sizes to run, e.g. 8,16,32,64")
    scale.add_argument("--density", type=float, default=10.0, help="peers per 100 m² (default 10)")
    scale.add_argument("--range-m", type=float, default=5.0, help="neighbour range, m (default 5)")
    scale.add_argument("--cell-m", type=float, default=4.0, help="cell side, m (default 4)")
    scale.add_argument("--peer-mesh", action="store_true", help="peers connect to each other, not to one router")
    scale.add_argument("--no-baseline", action="store_true", help="skip the runs without cells")
    mesh.add_argument("--json", type=Path, metavar="OUT")
    mesh.set_defaults(run=_bench_mesh)


def _add_router(sub: argparse._SubParsersAction) -> None:
    router = sub.add_parser("router", help="run a Zenoh router (for routed / cross-subnet fleets)")
    add_connection_flags(router)
    router.set_defaults(run=_router)


VERB_BUILDERS: list[Callable[[argparse._SubParsersAction], None]] = [_add_run_verbs, _add_driver, _add_tool_verbs, _add_train, _add_bench, _add_router, _add_acl]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="swarm", description=__doc__)
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more logging (-vv for debug)")
    sub = parser.add_subparsers(dest="verb", required=True, metavar="VERB")
    for add in VERB_BUILDERS:
        add(sub)
    return parser


def setup_logging(verbosity: int) -> None:
    from rich.logging import RichHandler

    level = logging.WARNING - 10 * min(verbosity, 2) if verbosity else logging.INFO
    logging.basicConfig(level=level, format="%(message)s", datefmt="[%X]", handlers=[RichHandler(show_path=False)])


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    setup_logging(args.verbose)
    try:
        return int(args.run(args) or 0)
    except KeyboardInterrupt:
        log.warning("interrupted")
        return 130
    except (ValueError, FileNotFoundError) as exc:  # configuration errors: say what, not a traceback
        log.error("%s", exc)
        return 2


if __name__ == "__main__":
    sys.exit(main())
