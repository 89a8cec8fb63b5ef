"""``swarm plot``: PNGs from a real recording of the fake fleet, and the separation series."""

from __future__ import annotations

import matplotlib.image
import numpy as np
import pytest

import fake_fleet
from conftest import free_port
from deploy import plots, recorder
from scenarios.registry import load_scenario
from swarmlink import Session, loopback
from swarmlink.messages import ContactEvent

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
EXPECTED = {"trajectories.png", "formation_error.png", "safety_filter.png", "min_separation.png"}


def _check_png(path) -> None:
    assert path.read_bytes()[:8] == PNG_MAGIC
    image = matplotlib.image.imread(path)
    assert image.ndim == 3 and image.shape[0] > 200 and image.shape[1] > 200
    assert float(np.std(image[..., :3])) > 0.01, f"{path.name} is blank"


@pytest.mark.integration
def test_plots_from_a_recording(workers, port, fleet, tmp_path):
    fake_fleet.start(workers, port, fleet, "--robots", "3", "--duration", "15", "--leave", "r3@1.0",
                     "--contact", "r1@1.2")
    path = tmp_path / "run.mcap"
    recorder.main(loopback(free_port(), (port,), fleet=fleet), path, duration_s=2.0)
    assert plots.scenario_of(path, None) is None  # nothing in the metadata names one
    run = plots.load_run(path)
    assert list(run.contacts) == [0] and run.contacts[0].a == "r1" and run.world_collisions == 1

    for scenario, out in ((None, tmp_path / "bare"), ("corridor", tmp_path / "corridor")):
        made = plots.main(path, out, scenario=scenario)
        assert {p.name for p in made} == EXPECTED and len(made) == len(EXPECTED)
        for png in made:
            assert png.parent == out
            _check_png(png)
    # the scenario adds the arena and obstacles to the picture
    bare = matplotlib.image.imread(tmp_path / "bare" / "trajectories.png")
    drawn = matplotlib.image.imread(tmp_path / "corridor" / "trajectories.png")
    assert bare.shape != drawn.shape or not np.allclose(bare, drawn)


def test_scenario_comes_from_the_recording(port, fleet, tmp_path):
    stored = load_scenario("obstacle-field", {"robots": "3"}, seed=4)
    with Session(loopback(port, fleet=fleet), "test") as session:
        recorder.Recorder(session, tmp_path / "named.mcap", metadata={"scenario": "corridor"}).close()
        recorder.Recorder(session, tmp_path / "stored.mcap", scenario=stored).close()
    named = plots.scenario_of(tmp_path / "named.mcap", None)
    assert named is not None and named.name.startswith("corridor")
    assert plots.scenario_of(tmp_path / "stored.mcap", None) == stored  # the resolved scenario, exactly
    assert plots.scenario_of(tmp_path / "stored.mcap", "corridor").name.startswith("corridor")  # argument wins


def test_min_separation_series_is_the_closest_pair():
    run = plots.RunData()
    for k in range(11):
        t = 0.1 * k
        run.paths["a"].append((t, 0.0, 0.0))
        run.paths["b"].append((t, 1.0 + t, 0.0))  # drifts away from a
        run.paths["c"].append((t, 0.0, 2.0 - t))  # comes closer to a
    t, d = plots.min_separation_series(run, 0.1)
    expected = np.minimum(1.0 + t, 2.0 - t)
    assert np.allclose(d, expected)


def test_a_robot_only_counts_while_it_is_recorded():
    run = plots.RunData()
    for k in range(11):
        run.paths["a"].append((0.1 * k, 0.0, 0.0))
        run.paths["b"].append((0.1 * k, 3.0, 0.0))
    for k in range(3):  # c is close to a, but only for the first 0.2 s
        run.paths["c"].append((0.1 * k, 0.5, 0.0))
    t, d = plots.min_separation_series(run, 0.1)
    assert np.allclose(d[t <= 0.2 + 1e-9], 0.5) and np.allclose(d[t > 0.2 + 1e-9], 3.0)


def test_active_spans_merge_consecutive_samples():
    t = np.arange(8) * 0.1
    active = np.array([False, True, True, False, False, True, True, True])
    spans = plots.active_spans(t, active)
    assert len(spans) == 2
    assert spans[0] == pytest.approx((0.1, 0.2)) and spans[1] == pytest.approx((0.5, 0.3))
    assert plots.active_spans(t, np.zeros(8, dtype=bool)) == []


def test_formation_shape_edges():
    ids = ["r1", "r2", "r3"]
    assert plots._shape_edges(None, None, ids) == []  # separate goals: nothing to connect
    assert plots._shape_edges(None, "r1", ids) == [("r1", "r2"), ("r1", "r3")]
    corridor = load_scenario("corridor")
    topology = {tuple(sorted((i, j))) for i, nbrs in corridor.formation.topology.items() for j in nbrs}
    assert set(plots._shape_edges(corridor, None, ids)) == topology and topology
    assert plots._shape_edges(load_scenario("circle-swap"), "r1", ids) == []


def test_contact_events_are_marked_on_the_trajectories(tmp_path):
    run = plots.RunData()
    for k in range(21):
        run.paths["r1"].append((0.1 * k, 0.2 * k, 0.0))
        run.paths["r2"].append((0.1 * k, 0.2 * k, 1.0))
    plots.plot_trajectories(run, None, tmp_path / "without.png", plots.PlotOptions())
    run.contacts[0] = ContactEvent(1.0, 0, "r1", "r2", "robot-robot", (2.0, 0.5), "leg", "r1/FL_calf", "r2/trunk")
    run.world_collisions = 2  # one the recording missed
    plots.plot_trajectories(run, None, tmp_path / "with.png", plots.PlotOptions())
    without = matplotlib.image.imread(tmp_path / "without.png")[..., :3]
    marked = matplotlib.image.imread(tmp_path / "with.png")[..., :3]
    assert without.shape == marked.shape
    red = lambda image: np.sum((image[..., 0] > 0.75) & (image[..., 1] < 0.3) & (image[..., 2] < 0.3))  # tab:red
    assert red(marked) > red(without) + 50


def test_contact_groups_gather_nearby_events_of_the_same_parties():
    def event(k, t, a, b, x, part="leg"):
        return ContactEvent(t, k, a, b, "robot-obstacle", (x, 0.0), part)

    events = [event(0, 1.0, "r1", "box/0", 0.0), event(1, 2.0, "r1", "box/0", 0.2), event(2, 3.0, "r2", "box/0", 0.1),
              event(3, 4.0, "r1", "box/0", 1.0), event(4, 5.0, "r1", "box/0", 0.1, "trunk")]
    groups = plots.contact_groups(events, 0.3)
    assert [[e.index for e in g] for g in groups] == [[0, 1], [2], [3], [4]]


def test_missing_recording_is_a_clear_error(tmp_path):
    with pytest.raises(FileNotFoundError, match="no such recording"):
        plots.main(tmp_path / "nope.mcap", tmp_path / "out")


def test_size_sweep_plot_draws_rates_against_fleet_size(tmp_path):
    from deploy.plots import size_sweep_plot

    def record(family, robots, controller, contacts, success, density=None, error=None):
        params = {"robots": robots, **({"density": density} if density is not None else {})}
        r = {"family": family, "controller": controller, "params": params, "contact_events": [{}] * contacts,
             "collisions": contacts, "success": success}
        return {**r, "error": error} if error else r

    records = [record("circle-swap", n, c, 0 if n < 64 else 3, n < 64) for n in (8, 16, 64) for c in ("sapie", "orca")]
    records += [record("random-goals", n, "sapie", 0, True, density=10.0) for n in (16, 32)]
    records.append(record("random-goals", 64, "sapie", 0, False, density=10.0, error="timed out"))
    path = size_sweep_plot(records, tmp_path / "by_size.png")
    assert path is not None and path.stat().st_size > 10_000
    assert size_sweep_plot([record("crossing", 4, "sapie", 0, True)], tmp_path / "none.png") is None
