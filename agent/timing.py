"""Real-time tick accounting of an agent (``Agent.run_realtime``): late ticks and command
latency, carried out on every ``AgentStatus`` (``swarm bench fleet`` reads them).

The schedule: tick k is due at s_k on the agent's monotonic clock, s_0 the loop's start
and s_{k+1} = s_k + dt; when the loop falls more than one period behind it restarts the
schedule at the moment it gets round (it resynchronises rather than bursts).

- A tick is **late** when its command is published more than one control period after
  its scheduled time (after s_k + dt: it did not make its own period). Every slot the
  resynchronisation drops (a slot whose s + dt passed before the loop started it) is a
  **skipped** tick and counts as late too, so a stall of D s counts about D / dt late
  ticks. ``scheduled_ticks`` counts the ticks run plus the skipped ones.
- **Command latency**: the age of the robot state the command was computed from at the
  moment the command is published: the wall clock just after the command's publish call
  minus the state sample's envelope stamp (the driver's wall clock at its publish). It
  covers the transport from the driver, the wait for the tick (the state comes at
  50 Hz, the ticks at 10 Hz), any scheduling delay and the control step. The two stamps
  are two processes' wall clocks: the figure is exact on one host (the benchmark's
  case) and off by the clocks' skew across hosts.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable


@dataclass(frozen=True)
class TickFigures:
    """What one status carries: the counts so far and this tick's latency (None: no
    robot state, the tick commanded a stop) and delay (publish − scheduled time), ms."""

    late_ticks: int
    scheduled_ticks: int
    command_latency_ms: float | None
    tick_delay_ms: float


class TickTiming:
    """Late ticks and command latency of a real-time loop with period ``dt`` s.
    ``clock``: the loop's monotonic clock (s); ``wall``: the clock of message stamps."""

    def __init__(self, dt: float, clock: Callable[[], float] = time.monotonic,
                 wall: Callable[[], float] = time.time) -> None:
        self.dt = dt
        self.clock = clock
        self.wall = wall
        self.late_ticks = 0
        self.scheduled_ticks = 0
        self.skipped_ticks = 0
        self._due: float | None = None  # the current tick's scheduled time
        self._state_stamp: float | None = None

    def begin(self, scheduled: float, state_stamp: float | None) -> None:
        """A tick scheduled at ``scheduled`` (loop clock) starts, computing from a robot
        state stamped ``state_stamp`` (wall clock; None: none)."""
        self._due = scheduled
        self._state_stamp = state_stamp

    def command_sent(self) -> TickFigures | None:
        """Call just after the tick's command went out; None outside a tick."""
        if self._due is None:
            return None
        now, wall = self.clock(), self.wall()
        delay = now - self._due
        self.scheduled_ticks += 1
        if delay > self.dt:
            self.late_ticks += 1
        latency = (wall - self._state_stamp) * 1e3 if self._state_stamp is not None else None
        self._due = None
        return TickFigures(self.late_ticks, self.scheduled_ticks, latency, delay * 1e3)

    def resynchronised(self, missed_slot: float, now: float) -> int:
        """The loop restarts its schedule at ``now``, the next slot having been
        ``missed_slot``: count the slots whose deadline passed before ``now`` as skipped
        (and late); returns how many."""
        skipped = max(0, int((now - missed_slot) // self.dt))
        self.skipped_ticks += skipped
        self.late_ticks += skipped
        self.scheduled_ticks += skipped
        return skipped
