"""Benchmark suites: the file format and its located errors, seeded draws, the summary's
rates, resuming, and a crashed run recorded as a failure with its log."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from deploy.suites import (SuiteConfig, SuiteError, expand, load_suite, main, parse_suite_text, summarise,
                           summary_row)
from scenarios import ROBOT_TYPES
from scenarios.families import FAMILIES
from simhost.robots import robot_type

OURS = ("sapie", "analytic", "nominal")  # the shipped suites' controllers (the peers run on request)

TINY = """version = 1
name = "tiny"
controllers = ["analytic"]

[[entries]]
name = "pair"
scenario = "crossing"
params = { groups = 2, arm_length = 2.0 }
seeds = [1]
"""


def test_shipped_suites_cover_what_they_promise():
    standard = expand(load_suite("standard"))
    assert len(standard) >= 60
    scenarios = [run.ref.load() for run in standard]
    assert {s.name for s in scenarios} == set(FAMILIES)
    # Every robot type whose model ships with swarm; the Go2's comes from an optional
    # package (pyproject.toml), so the shipped suites must run without it.
    shipped_types = {t for t in ROBOT_TYPES if robot_type(t).model is None}
    assert {r.type for s in scenarios for r in s.robots} == shipped_types == {"xg", "xg-black"}
    assert {run.controller for run in standard} == set(OURS)
    assert len({(run.ref, run.controller) for run in standard}) == len(standard)  # no run twice
    smoke = expand(load_suite("smoke"))
    assert 0 < len(smoke) <= 12 and {run.controller for run in smoke} == set(OURS)
    robustness = expand(load_suite("robustness"))
    steps = sorted(dict(run.entry.overrides).get("sapie_fd_step", 0.01) for run in robustness)
    assert steps[0] <= 0.005 and steps[-1] >= 0.04 and {run.controller for run in robustness} == {"sapie"}
    scale = expand(load_suite("scale"))
    sizes = {(run.ref.spec, int(dict(run.ref.params)["robots"]), float(dict(run.ref.params).get("density", 10.0)))
             for run in scale}
    assert {n for spec, n, _ in sizes if spec == "circle-swap"} == {8, 16, 32, 64, 128}
    assert {(n, d) for spec, n, d in sizes if spec == "random-goals"} == {(n, d) for n in (16, 32, 64, 128)
                                                                          for d in (10.0, 20.0)}
    assert {run.controller for run in scale} == {*OURS, "orca", "cbf-qp"}


def test_draws_are_seeded_and_within_their_ranges():
    text = TINY.replace('params = { groups = 2, arm_length = 2.0 }\nseeds = [1]',
                        'seeds = 6\ndraw.arm_length = { min = 3.0, max = 5.0 }\n'
                        'draw.groups = { min = 2, max = 5 }')
    runs = expand(parse_suite_text(text, "tiny.toml"))
    assert runs == expand(parse_suite_text(text, "tiny.toml"))  # the same runs every time
    values = [dict(run.ref.params) for run in runs]
    assert all(3.0 <= float(v["arm_length"]) <= 5.0 and 2 <= int(v["groups"]) <= 5 for v in values)
    assert len({v["arm_length"] for v in values}) > 1 and [run.ref.seed for run in runs] == list(range(6))


@pytest.mark.parametrize("change, line, words", [
    (('version = 1', 'version = 2'), 1, "unsupported suite version 2"),
    (('controllers = ["analytic"]', 'controllers = ["analytic", "magic"]'), 3, "unknown controller 'magic'"),
    (('seeds = [1]', 'seeds = [1]\nsedes = 3'), 10, "unknown key 'sedes'"),
    (('arm_length = 2.0', 'arm_length = 99.0'), 5, "out of range"),
    (('seeds = [1]', 'seeds = 0'), 9, "at least one seed"),
    (('seeds = [1]', 'seeds = [1]\nset = { v_maxx = 1 }'), 10, "v_maxx"),
    (('seeds = [1]', 'seeds = [1]\ndraw.groups = { min = 5, max = 3 }'), 10, "below min"),
    (('seeds = [1]', 'seeds = [1]\nchaos = "kill=often"'), 10, "chaos expects kill=RATE"),
    (('seeds = [1]', 'seeds = [1]\nkill = ["r1@2", "r1"]'), 10, "kill expects ID@T"),
    (('seeds = [1]', 'seeds = [1]\nkill = ["r9@2"]'), 10, "no robot 'r9'"),
])
def test_a_bad_suite_names_its_file_line_and_field(change, line, words):
    with pytest.raises(SuiteError) as err:
        parse_suite_text(TINY.replace(*change), "tiny.toml")
    assert str(err.value).startswith(f"tiny.toml:{line}:") and words in str(err.value)


def test_an_entry_with_chaos_passes_it_to_its_runs():
    text = TINY.replace('seeds = [1]', 'seeds = [1]\nchaos = "kill=0.05,seed=3"\nkill = ["r2@10", "sim@30"]')
    (run,) = expand(parse_suite_text(text, "tiny.toml"))
    argv = run.argv(Path("out.json"), Path("logs"))
    assert argv[argv.index("--chaos") + 1] == "kill=0.05,seed=3"
    assert [argv[k + 1] for k, a in enumerate(argv) if a == "--kill"] == ["r2@10", "sim@30"]
    (calm,) = expand(parse_suite_text(TINY, "tiny.toml"))
    assert "--chaos" not in calm.argv(Path("out.json"), Path("logs")) and run.key != calm.key
    assert calm.key == json.dumps([list(calm.ref.args()), "analytic", True, []])  # stored runs keep their key


def _record(controller, family, *, collisions=0, success=True, makespan=10.0, ideal=5.0, error=None):
    if error:
        return {"controller": controller, "family": family, "error": error, "log": "x"}
    return {"controller": controller, "family": family, "collisions": collisions,
            "contact_events": [{}] * collisions, "success": success, "makespan_s": makespan,
            "ideal_makespan_s": ideal, "deadlocks_detected": 2, "deadlocks_resolved": 1,
            "min_clearance_m": 0.4, "min_body_clearance_m": 0.1}


def test_summary_counts_failures_as_neither_safe_nor_successful():
    records = [_record("sapie", "doorway"), _record("sapie", "doorway", collisions=3, success=False, makespan=None),
               _record("sapie", "doorway", error="exit 1"), _record("sapie", "crossing", makespan=20.0)]
    rows = {(r["controller"], r["family"]): r for r in summarise(records)}
    door = rows[("sapie", "doorway")]
    assert (door["runs"], door["failed_runs"], door["finished_runs"]) == (3, 1, 1)
    assert door["safe_rate"] == pytest.approx(1 / 3) and door["success_rate"] == pytest.approx(1 / 3)
    assert door["median_makespan_ratio"] == door["worst_makespan_ratio"] == 2.0
    every = rows[("sapie", "all")]
    assert every["runs"] == 4 and every["worst_makespan_ratio"] == 4.0 and every["median_makespan_ratio"] == 3.0
    assert every["contacts"] == 3 and every["deadlocks_detected"] == 6
    assert summary_row("sapie", "x", [])["safe_rate"] is None


def test_the_protective_stop_is_one_flag_or_an_entry_option_and_summarised_apart():
    suite = parse_suite_text(TINY, "tiny.toml")
    (off,), (on,) = expand(suite), expand(suite, protective_stop=True)
    assert "--protective-stop" not in off.argv(Path("o.json"), Path("logs"))
    assert "--protective-stop" in on.argv(Path("o.json"), Path("logs"))
    assert on.key != off.key and on.slug == off.slug + "-pstop"
    (entry_on,) = expand(parse_suite_text(TINY + "protective_stop = true\n", "tiny.toml"))
    assert entry_on.protective_stop and entry_on.key == on.key
    records = [_record("sapie", "doorway"), {**_record("sapie", "doorway"), "protective_stop": True,
                                             "protective_stops": 3}]
    rows = {(r["controller"], r["protective_stop"], r["family"]): r for r in summarise(records)}
    assert rows[("sapie", False, "all")]["protective_stops"] == 0
    assert rows[("sapie", True, "all")]["protective_stops"] == 3 and rows[("sapie", True, "all")]["runs"] == 1


def test_suite_wide_settings_reach_every_run_and_a_bad_model_is_refused_before_any(tmp_path):
    import shutil

    from agent.sapie.metadata import SHIPPED_MODEL_PATH
    from deploy.suites import check_models, markdown

    suite = parse_suite_text(TINY.replace('["analytic"]', '["sapie"]') + 'set = { v_max = 0.5 }\n', "tiny.toml")
    model = tmp_path / "m" / "sapie_cbf.onnx"
    shutil.copytree(SHIPPED_MODEL_PATH.parent, model.parent)
    (plain,), (chosen,) = expand(suite), expand(suite, overrides=(("sapie_model", str(model)),))
    argv = chosen.argv(Path("o.json"), Path("logs"))
    assert argv[-4:] == ["--set", "v_max=0.5", "--set", f"sapie_model={model}"]
    assert chosen.key != plain.key and chosen.slug == plain.slug
    assert plain.key == expand(suite, overrides=())[0].key  # runs stored without --set stay valid
    check_models([chosen])
    with pytest.raises(SuiteError, match="not found"):
        check_models(expand(suite, overrides=(("sapie_model", str(tmp_path / "none.onnx")),)))
    meta = json.loads((model.parent / "sapie_cbf.json").read_text())
    meta["safety"]["safety_distance_m"] += 0.1
    (model.parent / "sapie_cbf.json").write_text(json.dumps(meta))
    with pytest.raises(SuiteError, match="'pair'.*safety_distance_m"):
        check_models([chosen])
    with pytest.raises(SuiteError, match="--set"):
        expand(suite, overrides=(("no_such_field", 1),))
    record = {**_record("sapie", "crossing"), "sapie_model": str(model), "sapie_model_sha256": "ab" * 32,
              "cell": "pair", "seed": 1, "params": {}, "reached": 2, "robots": 2}
    text = markdown(suite, [record], summarise([record]), 1.0)
    assert f"SAPIE-CBF model `m/sapie_cbf.onnx`, sha256 `{'ab' * 32}`" in text


@pytest.mark.integration
def test_a_suite_resumes_and_records_a_killed_run_with_its_log(tmp_path):
    suite = tmp_path / "tiny.toml"
    suite.write_text(TINY)
    out = tmp_path / "out"
    # a run cut off by its wall-clock limit is a failure with its log, and the suite carries on
    failed = main(SuiteConfig(str(suite), out, progress=False, run_timeout_s=2.0))
    (run,) = failed["runs"]
    assert "timed out" in run["error"] and Path(run["log"]).is_file()
    assert failed["summary"][-1]["failed_runs"] == 1
    # resuming keeps the stored failure; --retry-failed runs it again
    seen = []
    again = main(SuiteConfig(str(suite), out, progress=False), on_record=seen.append)
    assert seen == [] and again["runs"] == failed["runs"]
    done = main(SuiteConfig(str(suite), out, progress=False, retry_failed=True), on_record=seen.append)
    (run,) = done["runs"]
    assert len(seen) == 1 and "error" not in run and run["success"] and run["family"] == "crossing"
    stored = json.loads((out / "runs" / "pair-s1-analytic.json").read_text())
    assert stored["run_key"] == run["run_key"] and stored["reached"] == 2
    results = json.loads((out / "results.json").read_text())
    assert results["summary"][-1] == {**results["summary"][-1], "family": "all", "runs": 1, "safe_rate": 1.0}
    for name in ("results.md", "results.csv", "summary.png"):
        assert (out / name).stat().st_size > 0


@pytest.mark.integration
@pytest.mark.slow
def test_the_smoke_suite_runs_from_the_command_line(tmp_path):
    """CI runs the smoke suite as a user does; every run completes and reports truthfully."""
    import subprocess
    import sys

    out = tmp_path / "smoke"
    proc = subprocess.run([sys.executable, "-m", "swarm", "eval", "--suite", "smoke", "--jobs", "2", "--out", str(out)],
                          capture_output=True, text=True, timeout=1500)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    results = json.loads((out / "results.json").read_text())
    runs = results["runs"]
    assert len(runs) == len(expand(load_suite("smoke"))) and not [r for r in runs if "error" in r]
    for r in runs:
        assert len(r["contact_events"]) == r["collisions"] and "min_body_clearance_m" in r
        assert (out / "runs" / f"{r['cell']}-s{r['seed']}-{r['controller']}.json").is_file()
    families = {r["family"] for r in runs}
    rows = {(s["controller"], s["family"]): s for s in results["summary"]}
    assert set(rows) == {(c, f) for c in OURS for f in [*families, "all"]}
    assert rows[("sapie", "all")]["runs"] == len(runs) // len(OURS)
    assert rows[("sapie", "all")]["safe_rate"] == 1.0  # the learned filter keeps the smoke scenes contact-free
    assert "| sapie | **all** |" in (out / "results.md").read_text()


def test_a_run_s_wall_clock_limit_grows_with_its_robots_and_time_limit():
    from deploy.evaluate import default_wall_timeout_s
    from deploy.suites import EVAL_GRACE_S, RUN_TIMEOUT_S, run_limit_s
    runs = {r.slug: r for r in expand(load_suite("scale"), ("sapie",))}
    small, big = runs["circle-swap-8-s0-sapie"], runs["circle-swap-128-s0-sapie"]
    assert default_wall_timeout_s(small.ref.load()) == 1800.0 and run_limit_s(small) == RUN_TIMEOUT_S
    # 128 robots for 210 s of simulated time: hours of wall time in lockstep here, and the
    # suite waits for the run's own partial record before it kills it.
    limit = default_wall_timeout_s(big.ref.load())
    assert limit > RUN_TIMEOUT_S and run_limit_s(big) == limit + EVAL_GRACE_S


def test_a_sweep_can_run_its_small_sizes_first():
    from deploy.suites import up_to
    runs = expand(load_suite("scale"), ("sapie", "orca"))
    small = up_to(runs, 32)
    sizes = {len(r.ref.load().robots) for r in small}
    assert sizes == {8, 16, 32} and len(small) == 2 * 7  # circle-swap 8/16/32, random-goals 16/32 at two densities
    assert [r.key for r in small] == [r.key for r in runs if len(r.ref.load().robots) <= 32]  # same runs, same order
    with pytest.raises(SuiteError, match="at most 4 robots"):
        up_to(runs, 4)
    with pytest.raises(SuiteError, match="at least 1"):
        up_to(runs, 0)


def test_results_say_which_runs_a_bounded_sweep_left_out(tmp_path):
    from deploy.suites import markdown, write_results
    suite = load_suite("scale")
    assert "at most 32 robots" in markdown(suite, [], [], 0.0, 32)
    assert "at most" not in markdown(suite, [], [], 0.0)
    write_results(tmp_path, suite, [], [], 0.0, 32)
    assert json.loads((tmp_path / "results.json").read_text())["max_robots"] == 32
