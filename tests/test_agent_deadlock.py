"""Event-triggered deadlock detection and the fixed-sense rotation of the nominal state."""

import dataclasses
import math

import numpy as np
import pytest

from agent.config import ControllerConfig
from agent.deadlock import DeadlockResolver

CFG = ControllerConfig()


def _run(resolver, speeds, clfs, t0=0.0):
    statuses = []
    for k, (v, V) in enumerate(zip(speeds, clfs)):
        statuses.append(resolver.update(t0 + k * CFG.dt, v, V))
    return statuses


def test_fires_on_a_jam_after_the_detection_time():
    resolver = DeadlockResolver(CFG)
    n = int(round(CFG.deadlock_detect_s / CFG.dt)) + 3
    statuses = _run(resolver, [0.0] * n, [1.0] * n)
    first = next(k for k, s in enumerate(statuses) if s.detected)
    assert first * CFG.dt == pytest.approx(CFG.deadlock_detect_s)
    assert statuses[first].active and resolver.detections == 1
    assert sum(s.detected for s in statuses) == 1  # once per occurrence


def test_does_not_fire_at_the_goal_or_while_moving():
    n = 100
    at_goal = DeadlockResolver(CFG)
    assert not any(s.detected for s in _run(at_goal, [0.0] * n, [0.001] * n))
    moving = DeadlockResolver(CFG)
    assert not any(s.detected for s in _run(moving, [0.4] * n, [2.0] * n))
    assert at_goal.detections == 0 and moving.detections == 0


def test_a_settling_robot_turning_in_place_is_not_a_jam():
    n = int(round(CFG.deadlock_detect_s / CFG.dt)) + 10
    settling = DeadlockResolver(CFG)
    assert not any(settling.update(k * CFG.dt, 0.0, 1.0, settling=True).detected for k in range(n))
    assert settling.detections == 0


def test_resolution_counted_when_the_robot_moves_again_and_hold_expires():
    resolver = DeadlockResolver(CFG)
    n_stuck = int(round(CFG.deadlock_detect_s / CFG.dt)) + 1
    n_hold = int(round(CFG.deadlock_hold_s / CFG.dt)) + 2
    _run(resolver, [0.0] * n_stuck, [1.0] * n_stuck)
    assert resolver.active_at((n_stuck - 1) * CFG.dt)
    statuses = _run(resolver, [0.3] * n_hold, [1.0] * n_hold, t0=n_stuck * CFG.dt)
    assert resolver.resolutions == 1
    assert not statuses[-1].active  # held only for deadlock_hold_s


def test_stuck_again_after_the_hold_is_a_new_occurrence():
    resolver = DeadlockResolver(CFG)
    n = int(round((2 * CFG.deadlock_detect_s + CFG.deadlock_hold_s) / CFG.dt)) + 5
    _run(resolver, [0.0] * n, [1.0] * n)
    assert resolver.detections == 2 and resolver.resolutions == 0


def test_disabled_still_counts_but_never_perturbs():
    resolver = DeadlockResolver(dataclasses.replace(CFG, deadlock_resolution=False))
    n = int(round(CFG.deadlock_detect_s / CFG.dt)) + 3
    statuses = _run(resolver, [0.0] * n, [1.0] * n)
    assert resolver.detections == 1
    assert not any(s.active for s in statuses)


def test_rotation_is_fixed_sense_about_the_robot():
    resolver = DeadlockResolver(dataclasses.replace(CFG, deadlock_rotation_rad=math.pi / 2))
    x = np.array([1.0, 1.0, 0.0, 0.0])
    xhat = np.array([[3.0, 1.0, 0.2, 0.5], [1.0, 3.0, 0.2, 0.5]])
    out = resolver.perturb(x, xhat)
    # Errors (2, 0) and (0, 2) rotated +90 deg (counter-clockwise): (0, 2) and (-2, 0).
    np.testing.assert_allclose(out[:, :2], [[1.0, 3.0], [-1.0, 1.0]], atol=1e-12)
    np.testing.assert_allclose(out[:, 2:], xhat[:, 2:])  # heading and speed untouched
    # Two robots facing each other get opposite errors, rotated the same sense: they sidestep
    # to opposite sides of the line between them, so they pass.
    a = resolver.perturb(np.array([0.0, 0, 0, 0]), np.array([[1.0, 0, 0, 0]]))[0, :2]
    b = resolver.perturb(np.array([1.0, 0, 0, 0]), np.array([[0.0, 0, 0, 0]]))[0, :2]
    assert a[1] > 0 and b[1] < 0


def test_a_jam_that_outlasts_one_perturbation_gets_the_other_hand():
    resolver = DeadlockResolver(dataclasses.replace(CFG, deadlock_rotation_rad=math.pi / 2))
    x, xhat = np.zeros(4), np.array([[1.0, 0.0, 0.0, 0.0]])
    n = int(round((2 * CFG.deadlock_detect_s + CFG.deadlock_hold_s) / CFG.dt)) + 5
    sides = []
    for k in range(n):  # stuck throughout: a first detection, its hold, then a second one
        if resolver.update(k * CFG.dt, 0.0, 1.0).detected:
            sides.append(float(np.sign(resolver.perturb(x, xhat)[0, 1])))
    assert sides == [1.0, -1.0]  # left (counter-clockwise) first, then right
    # The robot gets going, then meets a new jam: the first hand again, whatever its history.
    t0 = n * CFG.dt
    moving = int(round(CFG.deadlock_hold_s / CFG.dt)) + 10
    for k in range(moving):
        resolver.update(t0 + k * CFG.dt, 0.5, 1.0)
    t0 += moving * CFG.dt
    for k in range(int(round(CFG.deadlock_detect_s / CFG.dt)) + 3):
        if resolver.update(t0 + k * CFG.dt, 0.0, 1.0).detected:
            sides.append(float(np.sign(resolver.perturb(x, xhat)[0, 1])))
    assert sides == [1.0, -1.0, 1.0]
    fixed = DeadlockResolver(dataclasses.replace(CFG, deadlock_rotation_rad=math.pi / 2, deadlock_alternate=False))
    for k in range(n):
        fixed.update(k * CFG.dt, 0.0, 1.0)
    assert fixed.detections == 2 and fixed.perturb(x, xhat)[0, 1] > 0
