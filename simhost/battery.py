"""A simple battery model: idle draw plus motor electrical power, integrated over time.

Motor power per joint = mechanical power |τ·q̇| / efficiency + copper loss k·τ². Voltage
falls linearly with state of charge between ``voltage_full`` and ``voltage_empty``.
Units: W, V, A, Wh, s.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class BatteryConfig:
    """``capacity_wh`` per robot; ``idle_w`` electronics draw; ``motor_efficiency`` (0–1);
    ``copper_loss`` W/(N·m)² per joint; ``voltage_full``/``voltage_empty`` V; ``initial_soc``
    state of charge at start (0–1)."""

    capacity_wh: float = 130.0
    idle_w: float = 25.0
    motor_efficiency: float = 0.85
    copper_loss: float = 0.02
    voltage_full: float = 25.2
    voltage_empty: float = 19.8
    initial_soc: float = 1.0


@dataclass(frozen=True)
class BatteryState:
    """State of charge (0–1), terminal voltage V, current A, power W."""

    soc: float
    voltage: float
    current: float
    power: float


class BatteryBank:
    """Batteries of N robots."""

    def __init__(self, n: int, config: BatteryConfig | None = None):
        self.cfg = config or BatteryConfig()
        self.energy_wh = np.full(n, self.cfg.capacity_wh * self.cfg.initial_soc)
        self.power = np.full(n, self.cfg.idle_w)

    def update(self, tau: np.ndarray, dq: np.ndarray, dt: float):
        """Drain for dt s at joint torques tau (N,12) N·m and joint rates dq (N,12) rad/s."""
        cfg = self.cfg
        motor = np.abs(tau * dq).sum(axis=1) / cfg.motor_efficiency
        copper = cfg.copper_loss * (tau * tau).sum(axis=1)
        self.power = cfg.idle_w + motor + copper
        self.energy_wh = np.maximum(self.energy_wh - self.power * dt / 3600.0, 0.0)

    def state(self, i: int) -> BatteryState:
        cfg = self.cfg
        soc = float(self.energy_wh[i] / cfg.capacity_wh)
        volts = cfg.voltage_empty + (cfg.voltage_full - cfg.voltage_empty) * soc
        power = float(self.power[i])
        return BatteryState(soc=soc, voltage=volts, current=power / volts, power=power)
