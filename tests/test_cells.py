"""Spatial scope: cell keys, cell publishers and multi-expression subscriptions (real
Zenoh sessions, the publisher in its own process), and what an agent hears."""

from __future__ import annotations

import math
import random
import time

import pytest

from swarmlink import STATE, LinkConfigError, Session, loopback
from swarmlink.config import LinkConfig
from swarmlink.keys import Keys
from swarmlink.messages import AgentState
from test_link import wait_ready


def test_cells_within_is_exactly_the_cells_the_disk_touches():
    keys = Keys("f", 4.0)
    rng = random.Random(3)
    for _ in range(200):
        x, y, r = rng.uniform(-20, 20), rng.uniform(-20, 20), rng.uniform(0.5, 9.0)
        cells = keys.cells_within(x, y, r)
        for _ in range(50):  # every point of the disk lies in a listed cell
            a, d = rng.uniform(0, 2 * math.pi), r * math.sqrt(rng.random())
            assert keys.cell_of(x + d * math.cos(a), y + d * math.sin(a)) in cells
        for i, j in cells:  # and every listed cell comes within r
            dx = max(i * 4.0 - x, 0.0, x - (i + 1) * 4.0)
            dy = max(j * 4.0 - y, 0.0, y - (j + 1) * 4.0)
            assert math.hypot(dx, dy) <= r + 1e-9


def test_cell_keys_and_entities():
    keys = Keys("f", 4.0)
    assert keys.cell_of(-0.1, 3.99) == (-1, 0) and keys.cell_of(math.nan, 0.0) == (0, 0)
    key = keys.agent_in_cell("r1", "state", (-1, 2))
    assert key == "swarm/f/agents/r1/state/cell/-1_2"
    assert keys.parse_cell(key) == (-1, 2) and keys.parse_id(key) == "r1"
    assert Keys.entity(key) == keys.agent("r1", "state")
    with pytest.raises(ValueError, match="status"):
        keys.agent_in_cell("r1", "status", (0, 0))
    plain = Keys("f", 0.0)
    assert plain.agent_in_cell("r1", "state", (3, 3)) == plain.agent("r1", "state")
    assert plain.cells_within(100.0, -50.0, 8.0) == {(0, 0)}


def test_cell_size_is_checked_and_read_from_the_environment():
    with pytest.raises(LinkConfigError, match="cell_m"):
        LinkConfig(cell_m=-1.0)
    assert LinkConfig.from_env(env={"SWARM_CELL_M": "0"}).cell_m == 0.0
    with pytest.raises(LinkConfigError, match="SWARM_CELL_M"):
        LinkConfig.from_env(env={"SWARM_CELL_M": "wide"})


@pytest.mark.integration
def test_a_walking_publisher_is_heard_only_in_its_cells_and_once_everywhere(workers, port, fleet):
    """r1 walks from x 0.25 to 9.75 m (cells 0, 1, 2 of 4 m) in another process. A
    subscriber of cell (0, 0) hears it there plus the one sample that says it left; one of
    the whole fleet hears every sample once; one of cell (1, 0) and of r1 by id (the
    expressions overlap) also once each; none of them counts a rejection; a late joiner
    gets no old sample."""
    samples = 20
    with Session(loopback(port, fleet=fleet, cell_m=4.0), "test") as session:
        keys = session.keys
        heard: dict[str, list[AgentState]] = {"cell0": [], "all": [], "overlap": []}
        cell0 = session.subscribe(keys.agents_in_cell("state", (0, 0)), AgentState,
                                  lambda r: heard["cell0"].append(r.message))
        fleet_wide = session.subscribe(keys.all_agents("state"), AgentState, lambda r: heard["all"].append(r.message))
        overlap = session.subscribe([keys.agents_in_cell("state", (1, 0)), keys.agent_anywhere("r1", "state")],
                                    AgentState, lambda r: heard["overlap"].append(r.message))
        proc = workers.start("link_worker.py", "walk", 0, port, fleet, samples, 3.0)
        wait_ready(proc)
        assert fleet_wide.wait_for(lambda latest: any(r.message.sim_time_s >= samples - 1 for r in latest.values()), 10.0)
        assert overlap.wait_for(lambda latest: any(r.message.sim_time_s >= samples - 1 for r in latest.values()), 5.0)
        time.sleep(0.3)  # any duplicate would be in by now
        xs = {name: [m.state[0] for m in msgs] for name, msgs in heard.items()}
        assert xs["all"] == [0.25 + 0.5 * k for k in range(samples)]
        assert xs["overlap"] == xs["all"]  # each sample once, though two expressions match some
        assert xs["cell0"] == [x for x in xs["all"] if x < 4.0] + [4.25]  # the last one says it left
        for sub in (cell0, fleet_wide, overlap):
            assert sub.stats.snapshot() == {}
        assert fleet_wide.latest(keys.agent("r1", "state")).message.state[0] == 9.75  # one entity
        assert list(fleet_wide.all_latest()) == [keys.agent("r1", "state")]
        # No keep-last cache with cells: a late joiner hears r1's next sample, never one
        # from a cell it has left.
        late = session.subscribe(keys.agents_in_cell("state", (0, 0)), AgentState, history=True)
        time.sleep(0.5)
        assert late.latest() is None
