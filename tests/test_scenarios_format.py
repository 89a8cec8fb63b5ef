"""The TOML scenario format: parsing, strictness, located errors, semantic checks."""

from __future__ import annotations

import math
import textwrap

import pytest

from scenarios.model import Box, Cylinder
from scenarios.errors import ScenarioError, Locator
from scenarios.geometry import clearance_to, goal_positions
from scenarios.reader import load_scenario_file, parse_scenario_text

GOALS = textwrap.dedent(
    """\
    version = 1
    name = "two"
    time_limit_s = 60.0

    [world]
    size = [10.0, 8.0]

    [[robots]]
    id = "a"
    start = [-3.0, 0.0]
    goal = [3.0, 0.0]

    [[robots]]
    id = "b"
    type = "xg-black"
    start = [3.0, 1.0]
    yaw_deg = 180.0
    goal = [-3.0, 1.0]
    """
)

FORMATION = textwrap.dedent(
    """\
    version = 1

    [world]
    size = [16.0, 10.0]

    [[world.cylinders]]
    centre = [0.0, 2.5]
    radius = 0.4

    [[robots]]
    id = "r1"
    start = [-5.0, 0.0]

    [[robots]]
    id = "r2"
    start = [-6.0, 1.0]

    [[robots]]
    id = "r3"
    start = [-6.0, -1.0]

    [formation]
    leader = "r1"
    hears_leader = ["r2"]
    waypoints = [[0.0, 0.0],
                 [5.0, 0.0]]

    [formation.offsets]
    r2 = [-1.0, 1.0]
    r3 = [-1.0, -1.0]

    [formation.topology]
    r3 = ["r2"]
    """
)


def _error(text: str) -> ScenarioError:
    with pytest.raises(ScenarioError) as info:
        parse_scenario_text(text, "scenario.toml")
    return info.value


def _line_of(text: str, needle: str, occurrence: int = 1) -> int:
    seen = 0
    for number, line in enumerate(text.splitlines(), start=1):
        if needle in line:
            seen += 1
            if seen == occurrence:
                return number
    raise AssertionError(f"{needle!r} not in text")


# ------------------------------------------------------------------ good files


def test_goals_file_resolves_units_and_defaults():
    s = parse_scenario_text(GOALS, "two.toml")
    assert s.name == "two" and s.version == 1 and s.formation is None
    assert s.robots[0].type == "xg" and s.robots[1].type == "xg-black"
    assert s.robots[1].start == (3.0, 1.0, pytest.approx(math.pi))
    assert s.robots[0].goal == (3.0, 0.0)
    assert s.world.size == (10.0, 8.0) and s.world.walls
    assert s.safety_distance_m == 0.6 and s.time_limit_s == 60.0
    assert all(isinstance(v, float) for v in s.robots[0].start)


def test_formation_file_fills_topology_and_leader_offset():
    s = parse_scenario_text(FORMATION, "f.toml")
    f = s.formation
    assert f is not None and f.leader == "r1"
    assert f.offsets == {"r1": (0.0, 0.0), "r2": (-1.0, 1.0), "r3": (-1.0, -1.0)}
    assert f.topology == {"r1": (), "r2": (), "r3": ("r2",)}
    assert f.waypoints == ((0.0, 0.0), (5.0, 0.0))
    assert f.cruise_speed == 0.5
    assert s.name == "f"  # the file stem when no name is given
    # Goal slots: the leader at the last waypoint facing along the last segment (+x).
    slots = goal_positions(s)
    assert slots["r2"] == pytest.approx((4.0, 1.0)) and slots["r3"] == pytest.approx((4.0, -1.0))


def test_controller_table_is_passed_through():
    s = parse_scenario_text(GOALS + '\n[controller]\nhorizon = 20\nweights = { q = 1.5 }\n', "c.toml")
    assert s.controller == {"horizon": 20, "weights": {"q": 1.5}}


def test_moving_obstacles_and_boxes():
    text = GOALS.replace(
        "[[robots]]",
        textwrap.dedent(
            """\
            [[world.boxes]]
            centre = [0.0, -2.5]
            size = [1.0, 0.6]
            yaw_deg = 90.0

            [[world.moving]]
            shape = "box"
            size = [0.5, 0.5]
            waypoints = [[0.0, 3.0], [0.0, -1.5]]
            speed = 1.0
            loop = true
            start_time_s = 4.0

            [[robots]]"""
        ),
        1,
    )
    s = parse_scenario_text(text, "m.toml")
    box = s.world.boxes[0]
    assert box.half_size == (0.5, 0.3) and box.yaw == pytest.approx(math.pi / 2)
    mover = s.world.moving[0]
    assert mover.shape == "box" and mover.half_size == (0.25, 0.25) and mover.loop
    assert mover.waypoints == ((0.0, 3.0), (0.0, -1.5)) and mover.start_time_s == 4.0


def test_seed_argument_overrides_file_seed(tmp_path):
    path = tmp_path / "s.toml"
    path.write_text(GOALS.replace("time_limit_s", "seed = 5\ntime_limit_s"))
    assert load_scenario_file(path).seed == 5
    assert load_scenario_file(path, seed=9).seed == 9


# ------------------------------------------------------------- located errors


def _replace(text: str, old: str, new: str) -> str:
    assert old in text
    return text.replace(old, new, 1)


BAD_CASES = [
    # (modified text, text on the line the error must name [, which occurrence], field,
    #  words in the reason)
    (_replace(GOALS, 'type = "xg-black"', 'type = "xg-blu"'), 'type = "xg-blu"', "robots[1].type",
     "unknown robot type 'xg-blu' (valid: xg, xg-black, go2)"),
    (_replace(GOALS, 'yaw_deg = 180.0', 'yaw = 180.0'), "yaw = 180.0", "robots[1].yaw",
     "did you mean 'yaw_deg'"),
    (_replace(GOALS, "start = [3.0, 1.0]", "start = [3.0, 1.0, 0.5]"), "start = [3.0, 1.0, 0.5]",
     "robots[1].start", "expected [x, y]"),
    (_replace(GOALS, "size = [10.0, 8.0]", 'size = [10.0, 8.0]\nwalls = "yes"'), 'walls = "yes"',
     "world.walls", "true or false"),
    (_replace(GOALS, "version = 1", "version = 2"), "version = 2", "version", "unsupported format version 2"),
    (_replace(GOALS, "version = 1\n", ""), None, "version", "missing required key 'version'"),
    (_replace(GOALS, 'id = "b"', 'id = "a"'), ('id = "a"', 2), "robots[1].id", "duplicate robot id 'a'"),
    (_replace(GOALS, 'id = "b"', 'id = "B 2"'), 'id = "B 2"', "robots[1].id", "bad robot id"),
    (_replace(GOALS, "start = [3.0, 1.0]", "start = [30.0, 1.0]"), "start = [30.0, 1.0]", "robots[1].start",
     "outside the world"),
    (_replace(GOALS, "start = [3.0, 1.0]", "start = [-2.8, 0.2]"), "start = [-2.8, 0.2]", "robots[1].start",
     "closer than safety_distance_m"),
    (_replace(GOALS, "goal = [-3.0, 1.0]", "goal = [3.0, 0.2]"), "goal = [3.0, 0.2]", "robots[1].goal",
     "closer than safety_distance_m"),
    (_replace(GOALS, "goal = [-3.0, 1.0]\n", ""), ("[[robots]]", 2), "robots[1].goal", "every robot needs a goal"),
    (_replace(_replace(GOALS, "goal = [-3.0, 1.0]\n", ""), "goal = [3.0, 0.0]\n", ""), "[[robots]]",
     "robots", "neither a [formation] nor per-robot goals"),
    (_replace(GOALS, "[[robots]]", "[[world.cylinders]]\ncentre = [-3.0, 0.1]\nradius = 0.3\n\n[[robots]]"),
     "start = [-3.0, 0.0]", "robots[0].start", "inside obstacle world.cylinders[0]"),
    (_replace(GOALS, "[[robots]]", "[[world.cylinders]]\ncentre = [0.0, 0.0]\nradius = -0.3\n\n[[robots]]"),
     "radius = -0.3", "world.cylinders[0].radius", "must be > 0"),
    (_replace(GOALS, "[[robots]]", "[[world.moving]]\nwaypoints = [[1.0, 1.0],\n  [2.0, 2.0],\n  [2.0, 2.0]]\n"
                                   "speed = 1.0\n\n[[robots]]"),
     "  [2.0, 2.0]]", "world.moving[0].waypoints[2]", "repeats the previous waypoint"),
    (_replace(GOALS, "[[robots]]", "[[world.moving]]\nwaypoints = [[1.0, 1.0], [2.0, 2.0]]\nspeed = 1.0\n"
                                   "size = [0.5, 0.5]\n\n[[robots]]"),
     "size = [0.5, 0.5]", "world.moving[0].size", "a cylinder takes 'radius'"),
    (_replace(GOALS, "[[robots]]", "[[world.boxes]]\ncentre = [0.0, -2.0]\nsize = [1.0, 1.0]\n\n[[world.moving]]\n"
                                   "waypoints = [[0.0, 3.0], [0.0, -3.5]]\nspeed = 1.0\n\n[[robots]]"),
     "waypoints = [[0.0, 3.0], [0.0, -3.5]]", "world.moving[0].waypoints", "runs through obstacle world.boxes[0]"),
    (_replace(GOALS, "time_limit_s = 60.0", "time_limit_s = -1"), "time_limit_s = -1", "time_limit_s", "> 0"),
    (_replace(GOALS, "[world]", "[wrold]"), "[wrold]", "wrold", "did you mean 'world'"),
    (_replace(FORMATION, 'leader = "r1"', 'leader = "r9"'), 'leader = "r9"', "formation.leader",
     "unknown robot 'r9'"),
    (_replace(FORMATION, 'leader = "r1"\n', ""), "[formation]", "formation.leader", "missing required key 'leader'"),
    (_replace(FORMATION, 'r3 = ["r2"]', 'r3 = ["r2", "r7"]'), 'r3 = ["r2", "r7"]', "formation.topology.r3[1]",
     "unknown robot 'r7'"),
    (_replace(FORMATION, 'r3 = ["r2"]', 'r4 = ["r2"]'), 'r4 = ["r2"]', "formation.topology.r4", "unknown robot 'r4'"),
    (_replace(FORMATION, 'r3 = ["r2"]', 'r3 = ["r3"]'), 'r3 = ["r3"]', "formation.topology.r3[0]", "itself"),
    (_replace(FORMATION, 'r3 = ["r2"]', "r3 = []"), "[formation.topology]", "formation.topology",
     "r3 get no information from the leader"),
    (_replace(FORMATION, "r3 = [-1.0, -1.0]\n", ""), "[formation.offsets]", "formation.offsets", "'r3' has no offset"),
    (_replace(FORMATION, "r3 = [-1.0, -1.0]", "r3 = [-1.0, 0.8]"), "r3 = [-1.0, 0.8]", "formation.offsets.r3",
     "closer than safety_distance_m"),
    (_replace(FORMATION, "[formation.offsets]", "[formation.offsets]\nr1 = [1.0, 0.0]"), "r1 = [1.0, 0.0]",
     "formation.offsets.r1", "leader's offset must be [0, 0]"),
    (_replace(FORMATION, "centre = [0.0, 2.5]", "centre = [4.0, 1.2]"), "r2 = [-1.0, 1.0]", "formation.offsets.r2",
     "goal slot of 'r2' (4.0, 1.0) is inside obstacle world.cylinders[0]"),
    (_replace(FORMATION, 'start = [-6.0, -1.0]', 'start = [-6.0, -1.0]\ngoal = [1.0, 1.0]'), "goal = [1.0, 1.0]",
     "robots[2].goal", "cannot be combined with a formation"),
    (_replace(FORMATION, 'hears_leader = ["r2"]', 'hears_leader = ["r1"]'), 'hears_leader = ["r1"]',
     "formation.hears_leader[0]", "cannot hear itself"),
]


@pytest.mark.parametrize("text,needle,field,reason", BAD_CASES, ids=[c[2] + ":" + c[3][:20] for c in BAD_CASES])
def test_errors_name_file_line_and_field(text, needle, field, reason):
    err = _error(text)
    if needle is None:
        expected_line = 1
    elif isinstance(needle, tuple):
        expected_line = _line_of(text, *needle)
    else:
        expected_line = _line_of(text, needle)
    assert err.source == "scenario.toml"
    assert err.field == field, str(err)
    assert err.line == expected_line, str(err)
    assert reason in err.reason, str(err)
    assert str(err).startswith(f"scenario.toml:{expected_line}: {field}: ")


def test_syntax_error_names_the_line():
    text = _replace(GOALS, 'id = "b"', 'id = "b')
    err = _error(text)
    assert err.line == _line_of(text, 'id = "b')
    assert str(err).startswith(f"scenario.toml:{err.line}: TOML syntax error")


def test_missing_file_is_a_scenario_error(tmp_path):
    with pytest.raises(ScenarioError, match="cannot read scenario file"):
        load_scenario_file(tmp_path / "nope.toml")


# ------------------------------------------------------------ random fields


FIELD = _replace(
    FORMATION,
    "[[world.cylinders]]",
    textwrap.dedent(
        """\
        [[world.random_fields]]
        region_min = [-4.0, -4.0]
        region_max = [4.0, 4.0]
        count = 10
        shapes = ["cylinder", "box"]
        clear_radius_m = 1.2

        [[world.cylinders]]"""
    ),
)


def test_random_field_is_resolved_and_follows_the_seed():
    a = parse_scenario_text(FIELD, "f.toml", seed=3)
    b = parse_scenario_text(FIELD, "f.toml", seed=3)
    c = parse_scenario_text(FIELD, "f.toml", seed=4)
    assert a == b
    assert len(a.world.boxes) + len(a.world.cylinders) == 1 + 10
    assert (a.world.boxes, a.world.cylinders) != (c.world.boxes, c.world.cylinders)


def test_random_field_with_its_own_seed_ignores_the_scenario_seed():
    pinned = _replace(FIELD, "count = 10", "count = 10\nseed = 77")
    a = parse_scenario_text(pinned, "f.toml", seed=1)
    b = parse_scenario_text(pinned, "f.toml", seed=2)
    assert (a.world.boxes, a.world.cylinders) == (b.world.boxes, b.world.cylinders)
    assert a.seed == 1 and b.seed == 2


def test_random_field_keeps_clear_zones_and_gaps():
    for seed in range(8):
        s = parse_scenario_text(FIELD, "f.toml", seed=seed)
        fixed = s.world.cylinders[0]
        generated = [o for o in (*s.world.boxes, *s.world.cylinders) if o is not fixed]
        clear = [r.start[:2] for r in s.robots] + list(s.formation.waypoints) + list(goal_positions(s).values())
        for obstacle in generated:
            x, y = obstacle.centre
            assert -4.0 <= x <= 4.0 and -4.0 <= y <= 4.0
            assert all(clearance_to(p, obstacle) >= 1.2 for p in clear)
        for i, a in enumerate(generated):
            for b in generated[i + 1:] + [fixed]:
                ra = a.radius if isinstance(a, Cylinder) else math.hypot(*a.half_size)
                rb = b.radius if isinstance(b, Cylinder) else math.hypot(*b.half_size)
                assert math.dist(a.centre, b.centre) - ra - rb >= 1.0


def test_random_field_keeps_off_moving_obstacle_paths():
    text = _replace(_replace(FIELD, "count = 10", "count = 6"), "[[world.cylinders]]", "[[world.moving]]\nwaypoints = [[-4.0, -3.0], [4.0, -3.0]]\n"
                                                  "speed = 1.0\nradius = 0.3\n\n[[world.cylinders]]")
    for seed in range(5):
        s = parse_scenario_text(text, "f.toml", seed=seed)
        for obstacle in (*s.world.boxes, *s.world.cylinders[1:]):
            bound = obstacle.radius if isinstance(obstacle, Cylinder) else math.hypot(*obstacle.half_size)
            # the path is the line y = -3 for x in [-4, 4]; the field lies within it in x
            assert abs(obstacle.centre[1] + 3.0) - bound - 0.3 >= 1.0


def test_random_field_that_cannot_fit_is_a_located_error():
    crowded = _replace(FIELD, "count = 10", "count = 200")
    err = _error(crowded)
    assert err.field == "world.random_fields[0]"
    assert err.line == _line_of(crowded, "[[world.random_fields]]")
    assert "placed only" in err.reason


def test_error_in_a_generated_obstacle_points_at_its_field():
    # A clear radius below the obstacle clearance is raised to it, so no start is ever
    # blocked; what remains reportable is the field's own keys.
    bad = _replace(FIELD, 'shapes = ["cylinder", "box"]', 'shapes = ["cone"]')
    err = _error(bad)
    assert err.field == "world.random_fields[0].shapes[0]" and "unknown shape 'cone'" in err.reason
    assert err.line == _line_of(bad, 'shapes = ["cone"]')


def test_box_clearance_is_exact():
    box = Box(centre=(1.0, 0.0), half_size=(0.5, 0.25), yaw=math.pi / 2)
    assert clearance_to((1.0, 1.0), box) == pytest.approx(0.5)
    assert clearance_to((2.0, 0.0), box) == pytest.approx(0.75)
    assert clearance_to((1.0, 0.0), box) == pytest.approx(-0.25)


# ------------------------------------------------------------------- locator


def test_locator_maps_tables_arrays_inline_values_and_quoted_keys():
    text = textwrap.dedent(
        """\
        a = 1  # comment with [brackets]
        s = '''multi
        [not.a.table]
        '''
        [t]
        "quoted key" = { x = 1, y = [1,
          2] }
        list = [
          [1, 2],  # element 0
          [3, 4],
        ]
        [[arr]]
        k = "v"
        [[arr]]
        k = "w"
        [arr.sub]
        z = 3
        [[arr.items]]
        q = 1
        """
    )
    lines = Locator(text).lines
    assert lines[("a",)] == 1
    assert lines[("s",)] == 2
    assert ("not", "a", "table") not in lines
    assert lines[("t",)] == 5
    assert lines[("t", "quoted key")] == 6 and lines[("t", "quoted key", "y", 1)] == 7
    assert lines[("t", "list", 0)] == 9 and lines[("t", "list", 1)] == 10
    assert lines[("arr", 0, "k")] == 13 and lines[("arr", 1, "k")] == 15
    assert lines[("arr", 1, "sub", "z")] == 17
    assert lines[("arr", 1, "items", 0, "q")] == 19
    assert Locator(text).line_of(("arr", 1, "missing")) == 14


# ---------------------------------------------------------------------- docs


def test_the_annotated_example_in_the_docs_loads():
    from pathlib import Path
    import re

    doc = (Path(__file__).resolve().parents[1] / "docs" / "scenario-format.md").read_text()
    block = re.search(r"```toml\n(.*?)```", doc, re.S).group(1)
    s = parse_scenario_text(block, "doc.toml")
    assert s.formation is not None and len(s.robots) == 2
    assert len(s.world.boxes) + len(s.world.cylinders) == 2 + 12 and len(s.world.moving) == 1
