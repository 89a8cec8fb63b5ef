"""Quality-of-service profiles named by purpose, mapped onto Zenoh's knobs."""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum


class Congestion(Enum):
    DROP = "drop"  # newest data matters more than old data: never block the sender
    BLOCK = "block"  # every sample must arrive: back-pressure the sender


class Priority(Enum):
    REAL_TIME = "real_time"
    INTERACTIVE = "interactive"
    DATA = "data"
    BACKGROUND = "background"


@dataclass(frozen=True)
class QoS:
    """One profile. ``keep_last``: publishers cache their latest sample so a late joiner
    gets it at once; ``reliable``: retransmit on loss at the transport; ``express``: send
    at once instead of batching."""

    name: str
    reliable: bool
    congestion: Congestion
    priority: Priority
    express: bool
    keep_last: bool


# States are batched: a simulator sends every robot's state each period and the agents of
# a host send theirs; one write per sample per link cost the receivers (syscalls, wake-ups)
# more than the samples (swarm bench fleet: fewer late ticks, a cheaper simulator).
STATE = QoS("state", reliable=False, congestion=Congestion.DROP, priority=Priority.DATA, express=False, keep_last=True)
COMMAND = QoS(
    "command", reliable=True, congestion=Congestion.DROP, priority=Priority.REAL_TIME, express=True, keep_last=False
)
EVENT = QoS("event", reliable=True, congestion=Congestion.BLOCK, priority=Priority.DATA, express=False, keep_last=False)

PROFILES = {q.name: q for q in (STATE, COMMAND, EVENT)}
