"""``swarm agent --robot A --robot B ...``: several robots' agents in one process.

For large simulated fleets on one machine: each robot still has its own ``Agent`` (its
own subscriptions, publishers, liveliness token, controller and loop: the code a
one-robot process runs), each in its own thread; the interpreter, its imports and one
swarmlink session (one Zenoh runtime and one set of links, so a local mesh has a peer
per process, not per robot) are shared. In deployment every robot runs its own process
(``swarm agent --robot ID``).
"""

from __future__ import annotations

import logging
import threading
from typing import Sequence

from agent.process import Agent, AgentConfig
from swarmlink import Session
from swarmlink.config import hosted_link, lockstep_link
from swarmlink.lifecycle import stop_on_signals

log = logging.getLogger(__name__)


def run_agent(agent: Agent, phase_s: float = 0.0) -> None:
    """One agent's loop (lockstep or real time, its first tick ``phase_s`` s from now), as
    its own process would run it."""
    if agent.config.lockstep:
        agent.run_lockstep()
    else:
        agent.run_realtime(phase_s)


def tick_phases(agents: Sequence[Agent]) -> list[float]:
    """Each real-time agent's first tick after its thread starts, s: spread evenly over
    the control period. Started together, the agents of one process would all tick at
    the same instant and queue for the GIL and the compute lock, the last one a whole
    queue late; one process per robot starts at whatever phase its start-up gives."""
    return [i * a.config.controller.dt / len(agents) for i, a in enumerate(agents)]


def main(configs: Sequence[AgentConfig], stop: threading.Event | None = None) -> int:
    """Run every agent of ``configs`` until SIGINT/SIGTERM or ``stop``; 1 if any loop died."""
    stop = stop or threading.Event()
    stop_on_signals(stop)
    agents: list[Agent] = []
    failed: list[str] = []
    if len({c.link for c in configs}) != 1:
        raise ValueError("agents hosted in one process share its connection: give them the same link")
    link = hosted_link(configs[0].link) if len(configs) > 1 else configs[0].link
    session = Session(lockstep_link(link) if configs[0].lockstep else link,
                      f"agents-{configs[0].robot_id}-{configs[-1].robot_id}")
    try:
        compute = threading.Lock()  # one control step at a time in this process
        for config in configs:
            agents.append(Agent(config, stop, session=session, compute_lock=compute))
        log.info("hosting %d agents: %s", len(agents), ", ".join(a.robot_id for a in agents))

        def loop(agent: Agent, phase_s: float) -> None:
            try:
                run_agent(agent, phase_s)
            except Exception:
                log.exception("agent %s failed", agent.robot_id)
                failed.append(agent.robot_id)
                stop.set()  # a host with a dead agent is restarted whole, as its process would be

        threads = [threading.Thread(target=loop, args=(a, phase), name=f"agent-{a.robot_id}", daemon=True)
                   for a, phase in zip(agents, tick_phases(agents))]
        for thread in threads:
            thread.start()
        while any(t.is_alive() for t in threads):
            for thread in threads:
                thread.join(0.2)
    finally:
        stop.set()
        for agent in agents:
            agent.close()
        session.close()
    return 1 if failed else 0
