"""Built-in families: every documented parameter range builds, coercion and errors."""

from __future__ import annotations

import math

import pytest

from scenarios.families import FAMILIES, build_family, coerce_params, formation_layout
from scenarios.registry import load_scenario
from scenarios.errors import ScenarioError
from scenarios.geometry import clearance_to, goal_positions
from scenarios.checks import check_scenario


# A range end that needs another parameter away from its default to fit.
COMPANIONS = {("random-goals", "obstacles"): {"robots": "64"}}


def _range_cases():
    """(family, params) for defaults and each parameter at its ends / each choice."""
    cases = []
    for family in FAMILIES.values():
        cases.append((family.name, {}))
        for p in family.params:
            extra = COMPANIONS.get((family.name, p.name), {})
            if p.choices:
                cases += [(family.name, {p.name: c}) for c in p.choices]
            elif p.minimum is not None:
                cases += [(family.name, {p.name: str(p.minimum if p.kind is float else int(p.minimum))}),
                          (family.name, extra | {p.name: str(p.maximum if p.kind is float else int(p.maximum))})]
    return cases


RANGE_CASES = _range_cases()


@pytest.mark.parametrize("name,params", RANGE_CASES, ids=[f"{n}-{p}" for n, p in RANGE_CASES])
def test_family_builds_at_defaults_and_range_ends(name, params):
    s = build_family(name, params, seed=1)
    check_scenario(s)  # built scenarios pass the same checks as files
    assert s.name == name and s.seed == 1
    assert len(s.robots) >= 1
    for key, value in params.items():
        assert str(s.params[key]) == value or s.params[key] == pytest.approx(float(value))
    goals = goal_positions(s)
    assert set(goals) == set(s.robot_ids)
    # The time limit leaves room: at least twice the straight-line time of the farthest robot.
    longest = max(math.dist(r.start[:2], goals[r.id]) for r in s.robots)
    assert s.time_limit_s >= 2 * longest / 0.5


def test_every_family_documents_its_parameters():
    for family in FAMILIES.values():
        assert family.summary
        for p in family.params:
            assert p.doc and p.kind in (int, float, str)
            assert p.choices or (p.minimum is not None and p.maximum is not None)
            if p.default is not None and not p.choices:
                assert p.minimum <= p.default <= p.maximum


def test_unknown_parameter_lists_the_valid_ones():
    with pytest.raises(ScenarioError) as info:
        load_scenario("circle-swap", {"robts": "8"})
    text = str(info.value)
    assert "unknown parameter 'robts'" in text
    assert "valid: robots, radius, robot_type" in text
    assert text.startswith("circle-swap:")


def test_values_are_coerced_from_strings_and_type_errors_are_named():
    values = coerce_params("crossing", {"groups": "3", "per-group": "2", "arm_length": "4"})
    assert values["groups"] == 3 and values["per_group"] == 2 and values["arm_length"] == 4.0
    assert isinstance(values["arm_length"], float)
    with pytest.raises(ScenarioError, match=r"crossing: groups: expected an integer, got 'three'"):
        load_scenario("crossing", {"groups": "three"})
    with pytest.raises(ScenarioError, match=r"corridor: width: expected a number, got 'wide'"):
        load_scenario("corridor", {"width": "wide"})
    with pytest.raises(ScenarioError, match=r"obstacle-field: shape: unknown value 'star' \(valid: wedge, line, column\)"):
        load_scenario("obstacle-field", {"shape": "star"})
    with pytest.raises(ScenarioError, match=r"robots: expected an integer, got '2.5'"):
        load_scenario("circle-swap", {"robots": "2.5"})


@pytest.mark.parametrize("name,key,value", [
    ("circle-swap", "robots", "1"), ("circle-swap", "robots", "129"), ("circle-swap", "radius", "0.5"),
    ("crossing", "groups", "9"), ("corridor", "width", "0.9"), ("doorway", "per_side", "0"),
    ("moving-obstacle", "crossing_angle_deg", "10"), ("moving-obstacle", "obstacle_speed", "nan"),
    ("obstacle-field", "obstacles", "31"),
])
def test_out_of_range_values_are_rejected(name, key, value):
    with pytest.raises(ScenarioError) as info:
        load_scenario(name, {key: value})
    assert str(info.value).startswith(f"{name}: {key}: ")


def test_infeasible_combination_says_what_to_change():
    with pytest.raises(ScenarioError, match=r"circle-swap: radius: 32 robots on radius 1.0 m .* use radius >= "):
        load_scenario("circle-swap", {"robots": "32", "radius": "1"})


def test_same_seed_gives_identical_scenarios():
    for name in FAMILIES:
        assert build_family(name, {}, seed=7) == build_family(name, {}, seed=7)


def test_obstacle_field_layout_follows_seed_unless_pinned():
    a, b = (load_scenario("obstacle-field", seed=s).world.cylinders for s in (1, 2))
    assert a != b and len(a) == len(b) == 12
    pinned = [load_scenario("obstacle-field", {"seed": "5"}, seed=s) for s in (1, 2)]
    assert pinned[0].world.cylinders == pinned[1].world.cylinders
    assert [p.seed for p in pinned] == [1, 2]


def test_obstacle_field_keeps_starts_and_goals_clear():
    for seed in range(10):
        s = load_scenario("obstacle-field", {"obstacles": "30"}, seed=seed)
        points = [r.start[:2] for r in s.robots] + list(goal_positions(s).values())
        assert len(s.world.cylinders) == 30
        assert min(clearance_to(p, c) for p in points for c in s.world.cylinders) >= 1.0


def test_circle_swap_is_symmetric_antipodal():
    s = load_scenario("circle-swap", {"robots": "16", "radius": "5"})
    for r in s.robots:
        assert math.hypot(*r.start[:2]) == pytest.approx(5.0)
        assert r.goal == pytest.approx((-r.start[0], -r.start[1]))
        # facing the centre
        assert math.cos(r.start[2]) * -r.start[0] + math.sin(r.start[2]) * -r.start[1] == pytest.approx(5.0)


def test_corridor_walls_leave_exactly_the_width():
    s = load_scenario("corridor", {"width": "1.4"})
    top, bottom = s.world.boxes
    assert (top.centre[1] - top.half_size[1]) - (bottom.centre[1] + bottom.half_size[1]) == pytest.approx(1.4)
    y_hi = s.world.origin[1] + s.world.size[1] / 2
    assert top.centre[1] + top.half_size[1] == pytest.approx(y_hi)  # no way around


def test_moving_obstacle_reaches_the_crossing_with_the_leader():
    s = load_scenario("moving-obstacle", {"crossing_angle_deg": "120", "obstacle_speed": "1.5"})
    mover = s.world.moving[0]
    a, b = mover.waypoints
    leader = s.robot(s.formation.leader)
    t_leader = math.hypot(*leader.start[:2]) / s.formation.cruise_speed  # to the origin
    t_obstacle = mover.start_time_s + math.hypot(*a) / mover.speed
    assert t_obstacle == pytest.approx(t_leader)
    heading = math.degrees(math.atan2(b[1] - a[1], b[0] - a[0]))
    assert heading == pytest.approx(120.0)


def test_formation_layouts_are_connected_and_spaced():
    for shape in ("wedge", "line", "column"):
        offsets, topology, hears = formation_layout(shape, 7, 1.2)
        assert offsets["r1"] == (0.0, 0.0) and len(offsets) == 7
        assert "r1" not in hears and hears
        spacing = min(math.dist(a, b) for i, a in enumerate(offsets.values())
                      for b in list(offsets.values())[i + 1:])
        assert spacing >= 1.2 - 1e-9


def test_docs_list_every_family_parameter_with_its_default_and_range():
    from pathlib import Path

    doc = (Path(__file__).resolve().parents[1] / "docs" / "scenario-format.md").read_text()
    for family in FAMILIES.values():
        section = doc.split(f"### `{family.name}`", 1)[1].split("\n### ", 1)[0]
        for p in family.params:
            if p.name == "robot_type":
                continue  # described once for all families
            row = next((line for line in section.splitlines() if line.startswith(f"| `{p.name}` |")), None)
            assert row is not None, (family.name, p.name)
            if p.choices:
                assert all(c in row for c in p.choices), row
            else:
                assert p.describe_range() in row, row
            if p.default is not None:
                assert f"| {p.default} |" in row or f"| {p.default:g} |" in row, row


# ------------------------------------------------------------ seeds perturb every family

from scenarios.perturb import PERTURBATION  # noqa: E402


@pytest.mark.parametrize("name", sorted(FAMILIES))
def test_seeds_of_every_family_are_different_runs(name):
    base = FAMILIES[name].build(**{p.name: p.default for p in FAMILIES[name].params})
    assert build_family(name, None, 0).robots == base.robots  # seed 0: the unperturbed layout
    one, two = build_family(name, None, 1), build_family(name, None, 2)
    assert one.robots != base.robots and two.robots != base.robots and one.robots != two.robots
    assert build_family(name, None, 1) == one  # the same seed, the same layout


@pytest.mark.parametrize("name", sorted(FAMILIES))
@pytest.mark.parametrize("seed", [1, 7, 12345])
def test_the_perturbation_is_small_and_moves_only_free_goals(name, seed):
    params = {"seed": "3"} if name in ("obstacle-field", "random-goals") else None  # pin the layout: compare
    base, moved = build_family(name, params, 0), build_family(name, params, seed)
    assert [r.id for r in moved.robots] == [r.id for r in base.robots]
    for a, b in zip(base.robots, moved.robots):
        assert math.dist(a.start[:2], b.start[:2]) <= PERTURBATION.position_m + 1e-9
        turn = (b.start[2] - a.start[2] + math.pi) % (2 * math.pi) - math.pi
        assert abs(turn) <= math.radians(PERTURBATION.yaw_deg) + 1e-9
        if base.formation is None:
            assert math.dist(a.goal, b.goal) <= PERTURBATION.position_m + 1e-9
        else:
            assert b.goal is None
    assert moved.formation == base.formation and moved.world == base.world


def test_dense_layouts_stay_valid_under_every_seed():
    for seed in range(1, 21):
        s = build_family("circle-swap", {"robots": "32", "radius": "4"}, seed)
        starts = [r.start[:2] for r in s.robots]
        closest = min(math.dist(p, q) for i, p in enumerate(starts) for q in starts[i + 1:])
        assert closest >= 2 * 4 * math.sin(math.pi / 32) - 1e-6  # never closer than the family made them


def test_random_goals_keep_their_spacing_and_obstacles_clear_at_128_robots():
    s = build_family("random-goals", {"robots": "128", "density": "20", "obstacles": "40"}, seed=4)
    side = 10 * math.sqrt(128 / 20)
    assert len(s.robots) == 128 and len(s.world.cylinders) == 40
    for points in ([r.start[:2] for r in s.robots], [r.goal for r in s.robots]):
        closest = min(math.dist(p, q) for i, p in enumerate(points) for q in points[i + 1:])
        assert closest >= 1.0 - 2 * PERTURBATION.position_m - 1e-9  # the seed's perturbation moves each by <= 0.25 m
        assert all(abs(c) <= side / 2 for p in points for c in p)
    for r in s.robots:
        assert min(clearance_to(r.goal, c) for c in s.world.cylinders) >= 1.0 - PERTURBATION.position_m - 1e-9
        heading = math.atan2(r.goal[1] - r.start[1], r.goal[0] - r.start[0])
        assert abs((r.start[2] - heading + math.pi) % (2 * math.pi) - math.pi) <= math.radians(PERTURBATION.yaw_deg) + 0.2


def test_random_goals_layout_follows_the_seed_and_too_dense_a_square_is_refused():
    a, b = build_family("random-goals", None, 0), build_family("random-goals", None, 1)
    assert [r.goal for r in a.robots] != [r.goal for r in b.robots]
    pinned = build_family("random-goals", {"seed": "5"}, 0), build_family("random-goals", {"seed": "5"}, 9)
    assert [r.goal for r in pinned[0].robots] != [r.goal for r in a.robots]
    assert all(math.dist(p.goal, q.goal) <= PERTURBATION.position_m + 1e-9 for p, q in zip(*(x.robots for x in pinned)))
    with pytest.raises(ScenarioError, match="lower density or min_spacing"):
        build_family("random-goals", {"robots": "60", "density": "30", "min_spacing": "2.0"})


def test_circle_swap_grows_its_default_radius_past_32_robots():
    assert build_family("circle-swap", {"robots": "32"}).params["radius"] == 4.0
    s = build_family("circle-swap", {"robots": "128"})
    starts = [r.start[:2] for r in s.robots]
    assert min(math.dist(starts[k], starts[k - 1]) for k in range(len(starts))) >= 0.7
    assert s.params["radius"] == pytest.approx(14.3)
