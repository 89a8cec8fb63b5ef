"""Benchmark suites: ``swarm eval --suite NAME|FILE [--controllers A,B] [--jobs N] --out DIR``.

A suite is a versioned TOML file (format in ``docs/scenario-format.md``, "Suites") listing
entries: a family or scenario, fixed parameters, parameters drawn per seed from ranges or
choices, a number of seeds, controller overrides, and chaos: ``chaos = "kill=RATE[,seed=N]"``
and ``kill = ["ID@T", ...]`` (processes SIGKILLed mid-run, see :mod:`deploy.chaos`), passed
to the run's ``swarm eval`` as ``--chaos`` and ``--kill``. Every entry × seed × controller is one
lockstep ``swarm eval`` run in its own process (so a crash is that run's failure, recorded
with its log, never the suite's end). Each run's eval JSON lands in ``DIR/runs/`` as soon
as it ends, so an interrupted suite resumes where it stopped; ``DIR/results.{json,md,csv}``
and ``DIR/summary.png`` hold every run and the rates per controller and family;
``DIR/by_size.png`` the rates against the number of robots where a family ran at several sizes.

Drawn parameters come from ``random.Random("<suite>/<entry>/<seed>")`` (only
``Random.random()``, which Python reproduces across versions), so a suite names the same
runs on every machine.
"""

from __future__ import annotations

import csv
import json
import logging
import math
import random
import statistics
import sys
import time
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any, Callable

from agent.config import ControllerConfig
from agent.filters import FILTER_NAMES
from agent.sapie.metadata import ModelMetadataError, check_model
from deploy.chaos import kill_plan, parse_chaos, parse_kill
from deploy.command_line import format_override
from deploy.evaluate import default_wall_timeout_s
from deploy.processes import POLL_S, ProcessGroup
from scenarios.errors import ScenarioError, read_toml
from scenarios.registry import ScenarioRef
from scenarios.tables import Table

log = logging.getLogger(__name__)

SUITE_FORMAT_VERSION = 1
_SHIPPED_DIR = "suites"
RUN_TIMEOUT_S = 7200.0  # wall-clock limit of one run by default, s, at least (see run_limit_s)
# A run's own wall-clock limit ends it with a partial record; the suite kills it this much later.
EVAL_GRACE_S = 300.0


class SuiteError(ScenarioError):
    """A suite file that cannot be used; ``str(err)`` is ``file:line: field: reason``."""


# ------------------------------------------------------------------- the suite file


@dataclass(frozen=True)
class Draw:
    """A parameter drawn per seed: uniform in [minimum, maximum] (whole numbers if both
    are integers; floats rounded to ``digits``), or one of ``choices``."""

    name: str
    minimum: float | None = None
    maximum: float | None = None
    choices: tuple[str, ...] = ()
    digits: int = 2

    def value(self, rng: random.Random) -> str:
        u = rng.random()
        if self.choices:
            return self.choices[min(int(u * len(self.choices)), len(self.choices) - 1)]
        lo, hi = self.minimum, self.maximum
        if isinstance(lo, int) and isinstance(hi, int):
            return str(min(lo + int(u * (hi - lo + 1)), hi))
        return format(round(lo + (hi - lo) * u, self.digits), "g")


@dataclass(frozen=True)
class Entry:
    """One suite entry; ``path`` locates it in the file for errors. ``protective_stop``:
    its runs with the drivers' protective stop on."""

    label: str
    scenario: str
    params: tuple[tuple[str, str], ...] = ()
    draws: tuple[Draw, ...] = ()
    seeds: tuple[int, ...] = (0,)
    deadlock_resolution: bool = True
    overrides: tuple[tuple[str, Any], ...] = ()
    chaos: str | None = None
    kills: tuple[str, ...] = ()
    protective_stop: bool = False
    path: tuple = ()


@dataclass(frozen=True)
class Suite:
    name: str
    description: str
    controllers: tuple[str, ...]
    entries: tuple[Entry, ...]
    source: str = ""


def _param_text(value: Any, path: tuple) -> str:
    if isinstance(value, bool) or not isinstance(value, (int, float, str)):
        raise SuiteError("expected a number or a string", path=path)
    return str(value)


def _read_draw(name: str, t: Table) -> Draw:
    if t.has("choices"):
        choices = t.strings("choices")
        if not choices:
            raise SuiteError("needs at least one choice", path=t.path + ("choices",))
        t.finish()
        return Draw(name, choices=choices)
    lo, hi = t.number("min"), t.number("max")
    if hi < lo:
        raise SuiteError(f"max ({hi}) is below min ({lo})", path=t.path + ("max",))
    digits = t.integer("digits", 2, minimum=0)
    t.finish()
    whole = all(isinstance(t.data[k], int) for k in ("min", "max"))
    return Draw(name, int(lo) if whole else float(lo), int(hi) if whole else float(hi), digits=digits)


def _read_seeds(t: Table) -> tuple[int, ...]:
    raw = t.data.get("seeds", 1)
    t.seen.add("seeds")
    path = t.path + ("seeds",)
    if isinstance(raw, int) and not isinstance(raw, bool):
        if raw < 1:
            raise SuiteError(f"needs at least one seed, got {raw}", path=path)
        return tuple(range(raw))
    if (isinstance(raw, list) and raw
            and all(isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in raw)):
        return tuple(raw)
    raise SuiteError("expected a count of seeds (0..N-1) or a list of seeds >= 0", path=path)


def _read_entry(t: Table, base_dir: Path) -> Entry:
    scenario = t.string("scenario")
    if scenario.endswith(".toml") and not Path(scenario).is_absolute():
        scenario = str((base_dir / scenario).resolve())
    params_t = t.table("params", {})
    params = tuple((k, _param_text(v, params_t.path + (k,))) for k, v in params_t.data.items())
    draw_t = t.table("draw", {})
    draws = tuple(_read_draw(k, draw_t.table(k)) for k in draw_t.data)
    both = {k for k, _ in params} & {d.name for d in draws}
    if both:
        raise SuiteError(f"{sorted(both)[0]!r} is both fixed and drawn", path=t.path + ("draw", sorted(both)[0]))
    overrides = tuple(t.table("set", {}).data.items())
    try:
        ControllerConfig.from_overrides(dict(overrides))
    except (TypeError, ValueError) as exc:
        raise SuiteError(str(exc), path=t.path + ("set",)) from None
    entry = Entry(
        label=t.string("name", scenario if not params else
                       scenario + ":" + ",".join(f"{k}={v}" for k, v in params)),
        scenario=scenario, params=params, draws=draws, seeds=_read_seeds(t),
        deadlock_resolution=t.boolean("deadlock_resolution", True), overrides=overrides,
        chaos=_read_chaos(t), kills=_read_kills(t),
        protective_stop=t.boolean("protective_stop", False), path=t.path,
    )
    t.finish()
    return entry


def _read_chaos(t: Table) -> str | None:
    if not t.has("chaos"):
        return None
    chaos = t.string("chaos")
    try:
        parse_chaos(chaos)
    except ValueError as exc:
        raise SuiteError(str(exc).replace("--chaos", "chaos"), path=t.path + ("chaos",)) from None
    return chaos


def _read_kills(t: Table) -> tuple[str, ...]:
    kills = t.strings("kill", [])
    for k, text in enumerate(kills):
        try:
            parse_kill(text)
        except ValueError as exc:
            raise SuiteError(str(exc).replace("--kill", "kill"), path=t.path + ("kill", k)) from None
    return kills


def _read_controllers(t: Table) -> tuple[str, ...]:
    names = t.strings("controllers", list(FILTER_NAMES))
    for k, name in enumerate(names):
        if name not in FILTER_NAMES:
            raise SuiteError(f"unknown controller {name!r} (valid: {', '.join(FILTER_NAMES)})",
                             path=("controllers", k))
    return names


def parse_suite_text(text: str, source: str = "suite.toml") -> Suite:
    """Parse and check suite TOML ``text``: every run it names must load."""
    data, locator = read_toml(text, source, SuiteError)
    try:
        top = Table(data, ())
        version = top.integer("version")
        if version != SUITE_FORMAT_VERSION:
            raise SuiteError(f"unsupported suite version {version} (this build reads {SUITE_FORMAT_VERSION})",
                             path=("version",))
        base_dir = Path(source).resolve().parent
        suite = Suite(
            name=top.string("name", Path(source).stem),
            description=top.string("description", ""),
            controllers=_read_controllers(top),
            entries=tuple(_read_entry(t, base_dir) for t in top.tables("entries")),
            source=source,
        )
        top.finish()
        if not suite.entries:
            raise SuiteError("needs at least one [[entries]]", path=("entries",))
        labels = [e.label for e in suite.entries]
        for k, label in enumerate(labels):
            if labels.index(label) != k:
                raise SuiteError(f"entry name {label!r} is used twice", path=("entries", k, "name"))
        for entry in suite.entries:
            _check_loads(suite, entry)
    except ScenarioError as err:
        raise SuiteError(err.reason, path=err.path, source=source, line=locator.line_of(err.path) or 1) from None
    return suite


def _check_loads(suite: Suite, entry: Entry) -> None:
    """Every seed's scenario loads, and has the robots the entry kills."""
    for seed in entry.seeds:
        try:
            scenario = scenario_ref(suite, entry, seed).load()
        except ScenarioError as err:
            raise SuiteError(f"seed {seed}: {err}", path=entry.path) from None
        try:
            kill_plan([parse_kill(text) for text in entry.kills], None, scenario.robot_ids, scenario.time_limit_s)
        except ValueError as exc:
            raise SuiteError(f"seed {seed}: {exc}", path=entry.path + ("kill",)) from None


def shipped_suites() -> dict[str, Path]:
    folder = resources.files("deploy").joinpath(_SHIPPED_DIR)
    return {p.name[:-5]: Path(str(p)) for p in folder.iterdir() if p.name.endswith(".toml")}


def load_suite(spec: str) -> Suite:
    """A shipped suite by name (``smoke``, ``standard``, ``robustness``) or a suite file's path."""
    shipped = shipped_suites()
    path = shipped.get(spec) or Path(spec)
    if spec not in shipped and not path.is_file():
        raise SuiteError(f"unknown suite {spec!r}: not a file or a shipped suite ({', '.join(sorted(shipped))})")
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as err:
        raise SuiteError(f"cannot read suite file: {err}", source=str(path)) from None
    return parse_suite_text(text, str(path))


# ------------------------------------------------------------------------ the runs


def scenario_ref(suite: Suite, entry: Entry, seed: int) -> ScenarioRef:
    """The scenario of one entry at one seed: fixed parameters, then the drawn ones."""
    rng = random.Random(f"{suite.name}/{entry.label}/{seed}")
    drawn = tuple((d.name, d.value(rng)) for d in entry.draws)
    return ScenarioRef(entry.scenario, entry.params + drawn, seed)


@dataclass(frozen=True)
class Run:
    """One entry at one seed with one controller; ``protective_stop``: the drivers' own
    protective stop on; ``overrides``: controller settings for the whole suite (``--set``),
    applied after the entry's own."""

    entry: Entry
    ref: ScenarioRef
    controller: str
    protective_stop: bool = False
    overrides: tuple[tuple[str, Any], ...] = ()

    @property
    def key(self) -> str:
        """What the run is; a stored result is reused only for the identical key."""
        parts: list = [list(self.ref.args()), self.controller, self.entry.deadlock_resolution,
                       [[k, v] for k, v in self.entry.overrides]]
        if self.protective_stop:  # only when on, so results stored before the option stay valid
            parts.append("protective_stop")
        if self.entry.chaos or self.entry.kills:  # the same: only with chaos
            parts.append([self.entry.chaos, list(self.entry.kills)])
        if self.overrides:  # the same: only with suite-wide overrides
            parts.append(["set", [[k, v] for k, v in self.overrides]])
        return json.dumps(parts, default=str)

    @property
    def slug(self) -> str:
        text = f"{self.entry.label}-s{self.ref.seed}-{self.controller}" + ("-pstop" if self.protective_stop else "")
        return "".join(c if c.isalnum() or c in "-_." else "_" for c in text)

    def argv(self, json_out: Path, log_dir: Path) -> list[str]:
        argv = [sys.executable, "-m", "swarm", "eval", *self.ref.args(), "--controller", self.controller,
                "--json", str(json_out), "--logs", str(log_dir)]
        for key, value in (*self.entry.overrides, *self.overrides):
            argv += ["--set", f"{key}={format_override(value)}"]
        if not self.entry.deadlock_resolution:
            argv.append("--no-deadlock-resolution")
        if self.entry.chaos:
            argv += ["--chaos", self.entry.chaos]
        for kill in self.entry.kills:
            argv += ["--kill", kill]
        if self.protective_stop:
            argv.append("--protective-stop")
        return argv


def expand(suite: Suite, controllers: tuple[str, ...] | None = None, protective_stop: bool = False,
           overrides: tuple[tuple[str, Any], ...] = ()) -> list[Run]:
    """Every run of ``suite``, entry by entry, seed by seed, controller by controller.
    ``protective_stop``: every run with the drivers' protective stop on (else the entry's).
    ``overrides``: controller settings for every run (checked here, before anything runs)."""
    chosen = controllers or suite.controllers
    for name in chosen:
        if name not in FILTER_NAMES:
            raise SuiteError(f"unknown controller {name!r} (valid: {', '.join(FILTER_NAMES)})")
    try:
        ControllerConfig.from_overrides(dict(overrides))
    except (TypeError, ValueError) as err:
        raise SuiteError(f"--set: {err}") from None
    return [Run(entry, scenario_ref(suite, entry, seed), c, protective_stop or entry.protective_stop, overrides)
            for entry in suite.entries for seed in entry.seeds for c in chosen]


def up_to(runs: list[Run], max_robots: int) -> list[Run]:
    """The runs of at most ``max_robots`` robots (SuiteError if that leaves none)."""
    if max_robots < 1:
        raise SuiteError(f"--max-robots must be at least 1, got {max_robots}")
    kept = [run for run in runs if len(run.ref.load().robots) <= max_robots]
    if not kept:
        raise SuiteError(f"no run of the suite has at most {max_robots} robots")
    if len(kept) < len(runs):
        log.info("--max-robots %d: %d of %d runs (the larger ones left out)", max_robots, len(kept), len(runs))
    return kept


def check_models(runs: list[Run]) -> None:
    """Every SAPIE-CBF model the ``sapie`` runs name exists and fits their settings, before
    any of them starts (SuiteError otherwise, naming the entry)."""
    seen: set[ControllerConfig] = set()
    for run in runs:
        if run.controller != "sapie":
            continue
        config = ControllerConfig.from_overrides(dict((*run.entry.overrides, *run.overrides)))
        if config in seen:
            continue
        seen.add(config)
        try:
            check_model(config)
        except ModelMetadataError as err:
            raise SuiteError(f"entry {run.entry.label!r}: {err}", path=run.entry.path) from None


def _stored(path: Path, run: Run) -> dict | None:
    try:
        record = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return record if isinstance(record, dict) and record.get("run_key") == run.key else None


def _tail(path: Path, chars: int = 600) -> str:
    try:
        return path.read_text(errors="replace")[-chars:].strip()
    except OSError:
        return ""


def _base_record(run: Run) -> dict:
    return {"run_key": run.key, "cell": run.entry.label, "controller": run.controller,
            "protective_stop": run.protective_stop, "seed": run.ref.seed, "params": dict(run.ref.params)}


class _Running:
    """One run's ``swarm eval`` process and where it writes."""

    def __init__(self, run: Run, out: Path, group: ProcessGroup, limit_s: float) -> None:
        self.run, self.out, self.limit_s = run, out, limit_s
        self.json_out = out / "runs" / f"{run.slug}.eval.json"
        self.log_dir = out / "logs" / run.slug
        self.log_path = self.log_dir / "eval.log"
        self.json_out.unlink(missing_ok=True)
        self.started = time.monotonic()
        self.proc = group.start(run.slug, run.argv(self.json_out, self.log_dir), log_file=self.log_path)

    def record(self, code: int, timed_out: bool) -> dict:
        """The run's record (its eval JSON, or its failure with the log; a partial run is a
        failure with its JSON), stored in ``runs/``."""
        record = _base_record(self.run)
        if self.json_out.exists():
            report = json.loads(self.json_out.read_text())
            record.update({k: v for k, v in report.items() if k not in ("formation_series", "final_poses")})
            record["family"] = report["scenario"]
            if report.get("partial"):
                record.update(error=f"partial: {report['partial_reason']}", log=str(self.log_path))
        else:
            why = "timed out" if timed_out else f"exit {code}"
            record.update(family=self.run.ref.load().name, error=f"{why}: {_tail(self.log_path)}",
                          log=str(self.log_path), wall_time_s=time.monotonic() - self.started)
        self.json_out.unlink(missing_ok=True)
        (self.out / "runs" / f"{self.run.slug}.json").write_text(json.dumps(record, indent=2) + "\n")
        return record


def run_limit_s(run: Run) -> float:
    """How long the suite lets ``run`` go by default, s: ``RUN_TIMEOUT_S``, or the run's own
    wall-clock limit (deploy.evaluate.default_wall_timeout_s: it grows with the robots and
    the scenario's time limit) plus ``EVAL_GRACE_S`` for its partial record if that is
    longer."""
    return max(RUN_TIMEOUT_S, default_wall_timeout_s(run.ref.load()) + EVAL_GRACE_S)


def run_all(runs: list[Run], out: Path, jobs: int, timeout_s: float | None,
            on_record: Callable[[Run, dict], None]) -> None:
    """Run ``runs``, ``jobs`` at a time, each in its own ``swarm eval`` process, each for
    at most ``timeout_s`` (None: ``run_limit_s``); every record goes to ``on_record`` as its
    run ends. Ctrl-C stops every run in progress
    (none of them is recorded) and re-raises."""
    pending = list(runs)
    running: dict[str, _Running] = {}
    with ProcessGroup() as group:
        while pending or running:
            while pending and len(running) < jobs:
                run = pending.pop(0)
                running[run.slug] = _Running(run, out, group, run_limit_s(run) if timeout_s is None else timeout_s)
            for slug, current in list(running.items()):
                code = current.proc.poll()
                timed_out = code is None and time.monotonic() - current.started > current.limit_s
                if timed_out:
                    code = group.kill(slug)
                if code is not None:
                    del running[slug]
                    on_record(current.run, current.record(code, timed_out))
            time.sleep(POLL_S)


# --------------------------------------------------------------------- the summary


def _ratio(record: dict) -> float | None:
    makespan, ideal = record.get("makespan_s"), record.get("ideal_makespan_s")
    return makespan / ideal if makespan is not None and ideal else None


def _contact_free(record: dict) -> bool:
    events = record.get("contact_events")
    return "error" not in record and (len(events) == 0 if events is not None else record.get("collisions") == 0)


def _minimum(values: list) -> float | None:
    present = [v for v in values if v is not None]
    return min(present) if present else None


def summary_row(controller: str, family: str, records: list[dict], protective_stop: bool = False) -> dict:
    """Rates over ``records`` (a failed run counts as neither safe nor successful);
    makespan ratios (makespan / ideal) over the runs where every robot reached its goal.
    ``protective_stop``: whether these runs had the drivers' protective stop on."""
    done = [r for r in records if "error" not in r]
    ratios = [x for x in map(_ratio, done) if x is not None]
    n = len(records)
    return {
        "controller": controller,
        "protective_stop": protective_stop,
        "family": family,
        "runs": n,
        "safe_rate": sum(map(_contact_free, records)) / n if n else None,
        "success_rate": sum(bool(r.get("success")) for r in done) / n if n else None,
        "median_makespan_ratio": statistics.median(ratios) if ratios else None,
        "worst_makespan_ratio": max(ratios) if ratios else None,
        "finished_runs": len(ratios),
        "failed_runs": n - len(done),
        "contacts": sum(int(r.get("collisions", 0)) for r in done),
        "deadlocks_detected": sum(int(r.get("deadlocks_detected", 0)) for r in done),
        "deadlocks_resolved": sum(int(r.get("deadlocks_resolved", 0)) for r in done),
        "protective_stops": sum(int(r.get("protective_stops", 0)) for r in done),
        "min_clearance_m": _minimum([r.get("min_clearance_m") for r in done]),
        "min_body_clearance_m": _minimum([r.get("min_body_clearance_m") for r in done]),
    }


def summarise(records: list[dict]) -> list[dict]:
    """One row per controller (with the protective stop off, then on, where both ran) and
    family, in the order first run, and ``family: "all"``."""
    rows = []
    groups = dict.fromkeys((r["controller"], bool(r.get("protective_stop"))) for r in records)
    for controller, stop in groups:
        mine = [r for r in records if (r["controller"], bool(r.get("protective_stop"))) == (controller, stop)]
        for family in dict.fromkeys(r["family"] for r in mine):
            rows.append(summary_row(controller, family, [r for r in mine if r["family"] == family], stop))
        rows.append(summary_row(controller, "all", mine, stop))
    return rows


def controller_label(row: dict) -> str:
    """The controller's name, marked when the protective stop was on."""
    return row["controller"] + (" + p-stop" if row.get("protective_stop") else "")


# ------------------------------------------------------------------------- writing


def _fmt(value: Any, spec: str = ".2f") -> str:
    if value is None:
        return "-"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float):
        return "inf" if math.isinf(value) else format(value, spec)
    return str(value)


def _runs_wall_s(records: list[dict]) -> float:
    """Wall time of every run, s (a resumed suite's own wall time leaves out the stored ones)."""
    return sum(float(r.get("wall_time_s") or 0.0) for r in records)


def _model_lines(records: list[dict]) -> list[str]:
    """Which SAPIE-CBF model(s) the ``sapie`` runs ran, by sha256 (the path is this machine's)."""
    models = dict.fromkeys((r.get("sapie_model_sha256"), r.get("sapie_model")) for r in records
                           if r.get("controller") == "sapie" and "error" not in r)
    return [f"SAPIE-CBF model `{Path(path).parent.name}/{Path(path).name}`, sha256 `{digest}`." if digest
            else "SAPIE-CBF model not recorded." for digest, path in models] + ([""] if models else [])


def markdown(suite: Suite, records: list[dict], summary: list[dict], wall_s: float,
             max_robots: int | None = None) -> str:
    bound = ([f"Only the runs of at most {max_robots} robots (`--max-robots {max_robots}`): the suite's "
              "larger runs are not in these tables.", ""] if max_robots is not None else [])
    lines = [f"# Suite `{suite.name}`", "", suite.description, "", *bound,
             f"{len(records)} runs, {wall_s / 60:.1f} min of wall time in this invocation "
             f"({_runs_wall_s(records) / 60:.1f} min summed over the runs, stored ones included).", "",
             *_model_lines(records),
             "| controller | family | runs | safe rate | success rate | makespan / ideal (median, worst) "
             "| contacts | deadlocks det/res | protective stops | min clearance m | min body clearance m | failed |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for s in summary:
        family = f"**{s['family']}**" if s["family"] == "all" else s["family"]
        lines.append(
            f"| {controller_label(s)} | {family} | {s['runs']} | {_fmt(s['safe_rate'])} "
            f"| {_fmt(s['success_rate'])} "
            f"| {_fmt(s['median_makespan_ratio'])}, {_fmt(s['worst_makespan_ratio'])} | {s['contacts']} "
            f"| {s['deadlocks_detected']}/{s['deadlocks_resolved']} | {s['protective_stops']} "
            f"| {_fmt(s['min_clearance_m'])} | {_fmt(s['min_body_clearance_m'])} | {s['failed_runs']} |")
    lines += ["", "## Runs", "",
              "| entry | seed | params | controller | contacts | reached | success | makespan / ideal "
              "| min clearance m | min body clearance m | deadlocks det/res | protective stops |",
              "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in records:
        params = ", ".join(f"{k}={v}" for k, v in r["params"].items()) or "-"
        if "error" in r:
            lines.append(f"| {r['cell']} | {r['seed']} | {params} | {controller_label(r)} "
                         f"| failed: see `{r['log']}` | | | | | | | |")
            continue
        lines.append(
            f"| {r['cell']} | {r['seed']} | {params} | {controller_label(r)} | {r['collisions']} "
            f"| {r['reached']}/{r['robots']} | {_fmt(r['success'])} | {_fmt(_ratio(r))} "
            f"| {_fmt(r.get('min_clearance_m'))} | {_fmt(r.get('min_body_clearance_m'))} "
            f"| {r['deadlocks_detected']}/{r['deadlocks_resolved']} | {r.get('protective_stops', 0)} |")
    return "\n".join(lines) + "\n"


CSV_KEYS = ("cell", "family", "seed", "controller", "protective_stop", "protective_stops", "robots", "collisions", "falls", "reached", "success",
            "makespan_s", "ideal_makespan_s", "min_separation_m", "min_clearance_m", "min_body_clearance_m",
            "formation_rmse_m", "deadlocks_detected", "deadlocks_resolved", "wall_time_s", "error", "log")


def write_results(out: Path, suite: Suite, records: list[dict], summary: list[dict], wall_s: float,
                  max_robots: int | None = None) -> None:
    """results.{json,md,csv} and the plots; ``max_robots``: the bound the runs were chosen
    by (None: every run of the suite)."""
    (out / "results.json").write_text(json.dumps({
        "suite": suite.name, "version": SUITE_FORMAT_VERSION, "description": suite.description,
        "max_robots": max_robots,
        "wall_time_s": wall_s, "runs_wall_time_s": _runs_wall_s(records), "runs": records, "summary": summary,
    }, indent=2) + "\n")
    (out / "results.md").write_text(markdown(suite, records, summary, wall_s, max_robots))
    with open(out / "results.csv", "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow([*CSV_KEYS, "params"])
        for r in records:
            writer.writerow([*(r.get(k) for k in CSV_KEYS), json.dumps(r["params"])])
    try:
        from deploy.plots import size_sweep_plot, suite_summary_plot

        suite_summary_plot(summary, out / "summary.png", title=f"suite {suite.name}")
        size_sweep_plot(records, out / "by_size.png", title=f"suite {suite.name}: rates against fleet size")
    except Exception as exc:  # a plot must not lose the tables
        log.warning("summary plot failed: %s", exc)


# --------------------------------------------------------------------------- main


@dataclass(frozen=True)
class SuiteConfig:
    """``suite``: a shipped suite's name or a file. ``controllers`` None: the suite's own.
    ``jobs``: runs at once. ``retry_failed``: rerun stored failures when resuming.
    ``protective_stop``: every run with the drivers' protective stop on. ``overrides``:
    controller settings for every run (``--set``, for example another ``sapie_model``).
    ``run_timeout_s``: wall-clock limit of every run, s (None: ``run_limit_s`` of each).
    ``max_robots``: only the runs of at most this many robots (a sweep's small sizes
    first: the rest stay to run, and a later call with a larger bound resumes them)."""

    suite: str
    out_dir: Path
    controllers: tuple[str, ...] | None = None
    jobs: int = 1
    retry_failed: bool = False
    protective_stop: bool = False
    overrides: tuple[tuple[str, Any], ...] = ()
    progress: bool = True
    run_timeout_s: float | None = None
    max_robots: int | None = None


def _progress(enabled: bool, total: int):
    from rich.progress import (BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn,
                               TimeRemainingColumn)

    return Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                    TextColumn("ETA"), TimeRemainingColumn(), disable=not enabled, transient=False)


def main(config: SuiteConfig, on_record: Callable[[dict], None] | None = None) -> dict:
    """Run the suite (resuming stored runs), write the results, return them."""
    if config.jobs < 1:
        raise ValueError(f"--jobs must be at least 1, got {config.jobs}")
    suite = load_suite(config.suite)
    runs = expand(suite, config.controllers, config.protective_stop, config.overrides)
    if config.max_robots is not None:
        runs = up_to(runs, config.max_robots)
    check_models(runs)
    out = Path(config.out_dir)
    (out / "runs").mkdir(parents=True, exist_ok=True)
    records: dict[int, dict] = {}
    todo = []
    for k, run in enumerate(runs):
        stored = _stored(out / "runs" / f"{run.slug}.json", run)
        if stored is not None and not (config.retry_failed and "error" in stored):
            records[k] = stored
        else:
            todo.append(k)
    log.info("suite %s: %d runs, %d stored, %d to run", suite.name, len(runs), len(records), len(todo))
    started = time.monotonic()
    index = {id(run): k for k, run in enumerate(runs)}
    with _progress(config.progress, len(runs)) as progress:
        task = progress.add_task(f"suite {suite.name}", total=len(runs), completed=len(records))

        def stored(run: Run, record: dict) -> None:
            records[index[id(run)]] = record
            if "error" in record:
                log.error("run %s failed (%s)", run.slug, record["log"])
            if on_record is not None:
                on_record(record)
            progress.advance(task)

        try:
            run_all([runs[k] for k in todo], out, config.jobs, config.run_timeout_s, stored)
        except KeyboardInterrupt:
            log.warning("interrupted: %d of %d runs stored in %s; run the same command to resume",
                        len(records), len(runs), out / "runs")
            raise
    ordered = [records[k] for k in sorted(records)]
    summary = summarise(ordered)
    write_results(out, suite, ordered, summary, time.monotonic() - started, config.max_robots)
    return {"suite": suite.name, "runs": ordered, "summary": summary}


def print_summary(results: dict) -> None:
    """The summary rows as a rich table on the terminal."""
    from rich.console import Console
    from rich.table import Table

    table = Table(title=f"suite {results['suite']}")
    for head in ("controller", "family", "runs", "safe", "success", "makespan/ideal", "contacts", "p-stops",
                 "failed"):
        table.add_column(head)
    for s in results["summary"]:
        table.add_row(controller_label(s), s["family"], str(s["runs"]), _fmt(s["safe_rate"]),
                      _fmt(s["success_rate"]), f"{_fmt(s['median_makespan_ratio'])} / {_fmt(s['worst_makespan_ratio'])}",
                      str(s["contacts"]), str(s["protective_stops"]), str(s["failed_runs"]))
    Console().print(table)
