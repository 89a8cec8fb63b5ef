"""Event-triggered deadlock resolution (paper section III.D).

Detection: the paper's E_i < 0, "the CLF says move, the robot does not": speed below
``deadlock_speed_m_s`` (or, given positions, less than ``deadlock_progress_m_s`` x
``deadlock_detect_s`` covered over the last ``deadlock_detect_s``: creeping is not
moving) while V(e) (the formation/goal error cost) exceeds ``deadlock_clf_min``,
sustained for ``deadlock_detect_s``. A robot at its goal has V ~ 0
and is never flagged.

Resolution: the nominal state is replaced by x̃ = T (x̂ - x) + x, T rotating the position
error by ``deadlock_rotation_rad`` in the same sense on every robot (so a symmetric jam
breaks: every robot sidesteps to the same hand), held for ``deadlock_hold_s``. One
perturbation per occurrence; a new occurrence needs the stuck condition to last
``deadlock_detect_s`` again after the hold. A jam that outlasts its perturbation (stuck
throughout the hold and the next detection window) gets the other hand, -rotation, and
then the first again (``deadlock_alternate``); every new jam starts with the first. A
detection counts as resolved once the robot moves again (speed above
``deadlock_resolve_speed_m_s``) or V has dropped by ``deadlock_resolve_drop`` of its value
at detection. With resolution disabled the detector still runs and counts (for comparison
runs), but nothing is perturbed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from agent.config import ControllerConfig


@dataclass(frozen=True)
class DeadlockStatus:
    """active: the rotated nominal state is in use now. detected: a detection this tick."""

    active: bool
    detected: bool
    detections: int
    resolutions: int
    stuck_s: float


class DeadlockResolver:
    """Detector + same-sense rotation of the nominal state. Call ``update`` every tick."""

    def __init__(self, config: ControllerConfig) -> None:
        self.config = config
        phi = config.deadlock_rotation_rad
        self.rotation = np.array([[np.cos(phi), -np.sin(phi)], [np.sin(phi), np.cos(phi)]])
        self.rotation_other_hand = self.rotation.T  # rotation by -phi
        self._hand = self.rotation
        self.detections = 0
        self.resolutions = 0
        self._stuck_since: float | None = None
        self._active_until: float | None = None
        self._armed_from = -np.inf
        self._awaiting = False
        self._clf_at_detection = 0.0
        self._track: list[tuple[float, np.ndarray]] = []  # (t, position) over the window

    def active_at(self, t: float) -> bool:
        return self._active_until is not None and t < self._active_until

    def _creeping(self, t: float, position: np.ndarray | None) -> bool:
        """Less than deadlock_progress_m_s x window covered over the last window (world m)."""
        cfg = self.config
        if position is None or cfg.deadlock_progress_m_s <= 0:
            return False
        p = np.asarray(position, dtype=float).reshape(-1)[:2]
        if not np.all(np.isfinite(p)):
            return False
        self._track.append((float(t), p.copy()))
        window = cfg.deadlock_detect_s
        while len(self._track) > 2 and t - self._track[1][0] >= window - 1e-9:
            self._track.pop(0)
        t0, p0 = self._track[0]
        if t - t0 < window - 1e-9:
            return False  # not a whole window yet
        return float(np.linalg.norm(p - p0)) < cfg.deadlock_progress_m_s * (t - t0)

    def update(self, t: float, speed: float, clf: float, position: np.ndarray | None = None,
               settling: bool = False) -> DeadlockStatus:
        """Advance the detector with this tick's speed (m/s), unperturbed V and (optional)
        position (world m) at time t s. ``settling``: the robot is settling on a standing
        nominal point (agent.settle), turning in place on purpose: not stuck."""
        cfg = self.config
        speed = abs(float(speed)) if np.isfinite(speed) else 0.0
        clf = float(clf) if np.isfinite(clf) else 0.0
        creeping = self._creeping(t, position)
        if self._awaiting and (
            speed > cfg.deadlock_resolve_speed_m_s
            or clf < (1.0 - cfg.deadlock_resolve_drop) * self._clf_at_detection
        ):
            self.resolutions += 1
            self._awaiting = False
        if self._active_until is not None and t >= self._active_until:
            self._active_until = None
            self._armed_from = t  # the next occurrence is timed from the end of the hold
        stuck = (speed < cfg.deadlock_speed_m_s or creeping) and clf > cfg.deadlock_clf_min and not settling
        detected = False
        if stuck and not self.active_at(t) and t >= self._armed_from:
            if self._stuck_since is None:
                self._stuck_since = t
            if t - self._stuck_since >= cfg.deadlock_detect_s - 1e-9:
                detected = True
                self.detections += 1
                self._awaiting = True
                self._clf_at_detection = clf
                self._stuck_since = None
                if cfg.deadlock_resolution:
                    self._active_until = t + cfg.deadlock_hold_s
                    self._hand = self._next_hand(t)
                else:
                    self._armed_from = t + cfg.deadlock_hold_s
        elif not stuck:
            self._stuck_since = None
        stuck_s = 0.0 if self._stuck_since is None else t - self._stuck_since
        return DeadlockStatus(
            active=self.active_at(t),
            detected=detected,
            detections=self.detections,
            resolutions=self.resolutions,
            stuck_s=stuck_s,
        )

    def _next_hand(self, t: float) -> np.ndarray:
        """The first hand, or the other one for a jam that outlasted the last perturbation
        (detected again as soon as its hold ended: stuck throughout). A new jam starts
        with the first hand, so robots of a symmetric jam turn the same way whatever their
        history."""
        cfg = self.config
        again = t - self._armed_from <= cfg.deadlock_detect_s + 0.5 * cfg.dt
        if cfg.deadlock_alternate and again and self._hand is self.rotation:
            return self.rotation_other_hand
        return self.rotation

    def perturb(self, x: np.ndarray, xhat: np.ndarray) -> np.ndarray:
        """x̃ = T (x̂ - x) + x for nominal states xhat (T, 4); only the position part rotates."""
        out = np.array(xhat, dtype=float, copy=True)
        err = out[:, 0:2] - np.asarray(x, dtype=float)[0:2]
        out[:, 0:2] = err @ self._hand.T + np.asarray(x, dtype=float)[0:2]
        return out
