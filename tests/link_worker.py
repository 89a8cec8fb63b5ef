"""A separate swarmlink peer process for the link tests. Usage:

    link_worker.py ROLE PORT CONNECT_PORT FLEET [ARGS...]

Roles print "ready" once declared, then act; every role ends on its own (bounded time).
"""

from __future__ import annotations

import dataclasses
import sys
import time

import msgpack

from swarmlink import COMMAND, EVENT, STATE, Session, loopback
from swarmlink.messages import (
    AgentState, AgentStatus, Command, ContactEvent, Plan, RobotState, Scan, Tick, WorldStatus,
)

SAMPLES = {
    ("robot", "state"): RobotState(
        "r1", 1.5, "walk", 0, (1.0, 2.0, 0.27), (1.0, 0.0, 0.0, 0.0), (0.0, 0.01, 0.5),
        (0.4, 0.0, 0.0), 0.1, (True, False, False, True), tuple(0.1 * i for i in range(12)),
        tuple(0.0 for _ in range(12)), 0.87,
    ),
    ("robot", "scan"): Scan("r1", 1.5, -3.14159, 0.0349, 8.0, tuple(1.0 + 0.01 * i for i in range(180))),
    ("robot", "cmd"): Command("r1", "walk", 0.5, 0.0, 0.2, 15, 1.5),
    ("agent", "state"): AgentState("r1", 1.5, (1.0, 2.0, 0.5, 0.4), (0.35, 0.19), (3.0, 4.0, 0.0, 0.5)),
    ("agent", "plan"): Plan("r1", 1.5, 0.1, tuple((1.0 + 0.04 * k, 2.0, 0.5, 0.4) for k in range(11))),
    ("agent", "status"): AgentStatus(
        "r1", 1.5, "analytic", 0.12, 0.5, 0.0, False, 0.8, True, 0.05, False, 1, 1, 2.5, 0.2, 3.1,
        neighbours=3, rejected={"not_finite": 2},
    ),
    ("world", "status"): WorldStatus(1.5, 15, 5, 0, 0, 0.9, 0.4, 3.2),
    ("world", "events"): ContactEvent(1.5, 0, "r1", "box/0", "robot-obstacle", (1.2, -0.1), "leg", "r1/FR_thigh", "box/0"),
    ("world", "tick"): Tick(15, 1.5, 0.1),
}


def key_for(session, kind: str, topic: str, robot_id: str = "r1") -> str:
    if kind == "robot":
        return session.keys.robot(robot_id, topic)
    if kind == "agent":
        return session.keys.agent(robot_id, topic)
    return session.keys.world(topic)


def main() -> None:
    role, port, connect, fleet, *rest = sys.argv[1:]
    config = loopback(int(port), (int(connect),) if int(connect) else (), fleet=fleet)
    if role == "walk":  # the test counts every sample: block rather than drop on a loaded machine
        config = dataclasses.replace(config, lossless=True)
    with Session(config, f"worker-{role}") as session:
        if role == "publish-all":
            pubs = [(session.publisher(key_for(session, k, t), type(m), COMMAND if t == "cmd" else STATE), m)
                    for (k, t), m in SAMPLES.items()]
            print("ready", flush=True)
            for _ in range(int(rest[0]) if rest else 40):
                for pub, msg in pubs:
                    pub.publish(msg)
                time.sleep(0.05)
        elif role == "walk":  # agent r1's state walking +x across cells, 0.5 m per sample
            pub = session.cell_publisher("r1", "state", AgentState, STATE)  # lossless session: none dropped
            print("ready", flush=True)
            time.sleep(0.5)
            for k in range(int(rest[0])):
                x = 0.25 + 0.5 * k
                pub.publish(AgentState("r1", float(k), (x, 1.0, 0.0, 0.5), (0.5, 0.0)), position=(x, 1.0))
                time.sleep(0.05)
            time.sleep(float(rest[1]) if len(rest) > 1 else 1.0)  # stay alive for late joiners
        elif role == "publish-once":  # late-joiner: one sample, then stay alive
            pub = session.publisher(session.keys.agent(rest[0], "state"), AgentState)
            pub.publish(SAMPLES[("agent", "state")])
            print("ready", flush=True)
            time.sleep(float(rest[1]))
        elif role == "stream":  # AgentState at 20 Hz for N seconds from robot id rest[0]
            pub = session.publisher(session.keys.agent(rest[0], "state"), AgentState)
            print("ready", flush=True)
            end = time.monotonic() + float(rest[1])
            while time.monotonic() < end:
                pub.publish(SAMPLES[("agent", "state")])
                time.sleep(0.05)
        elif role == "announce":  # hold a liveliness token until killed or timeout
            session.announce("agent", rest[0])
            print("ready", flush=True)
            time.sleep(float(rest[1]))
        elif role == "hostile":  # good samples interleaved with garbage on the same key
            key = session.keys.agent("r1", "state")
            pub = session.publisher(key, AgentState, EVENT)
            print("ready", flush=True)
            time.sleep(0.5)
            for payload in hostile_payloads():
                session.put_bytes(key, payload)
                pub.publish(SAMPLES[("agent", "state")])
                time.sleep(0.01)
            time.sleep(1.0)
        elif role == "replay":
            key = session.keys.agent("r1", "state")
            good = msgpack.packb(
                ["swarm.AgentState", 1, 5, 0.0, "x", 42, ["r1", 0.0, [0.0, 0.0, 0.0, 0.0], [0.0, 0.0]]]
            )
            older = msgpack.packb(
                ["swarm.AgentState", 1, 4, 0.0, "x", 42, ["r1", 0.0, [0.0, 0.0, 0.0, 0.0], [0.0, 0.0]]]
            )
            print("ready", flush=True)
            time.sleep(0.5)
            for payload in (good, good, older):
                session.put_bytes(key, payload)
                time.sleep(0.05)
            time.sleep(1.0)
        elif role == "listen":  # callback subscriber on everything, exits when told
            session.subscribe(session.keys.all_agents("state"), AgentState, lambda r: None)
            session.membership()
            print("ready", flush=True)
            time.sleep(float(rest[0]))
        else:
            raise SystemExit(f"unknown role {role}")


def hostile_payloads() -> list[bytes]:
    body = ["r1", 0.0, [0.0, 0.0, 0.0, 0.0], [0.0, 0.0]]
    env = lambda b, schema="swarm.AgentState", version=1: msgpack.packb([schema, version, 1, 0.0, "evil", 7, b])
    return [
        b"",
        b"\x00\xff garbage \x13",
        bytes(range(256)),
        msgpack.packb({"not": "an envelope"}),
        env(body, schema="swarm.Command"),
        env(body, version=99),
        env(["r1", 0.0, [float("nan"), 0.0, 0.0, 0.0], [0.0, 0.0]]),
        env(["r1", 0.0, [float("inf"), 0.0, 0.0, 0.0], [0.0, 0.0]]),
        env(["r1", "zero", [0.0, 0.0, 0.0, 0.0], [0.0, 0.0]]),
        env(["r1", 0.0, [0.0] * 100000, [0.0, 0.0]]),
        env(["r1" * 1000, 0.0, [0.0, 0.0, 0.0, 0.0], [0.0, 0.0]]),
        env(["r1", 0.0]),
        msgpack.packb(["swarm.AgentState", 1, "seq", 0.0, "evil", 7, body]),
    ]


if __name__ == "__main__":
    main()
