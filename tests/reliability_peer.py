"""A separate swarmlink peer for the reliability and access-control tests. Usage:

    reliability_peer.py ROLE NAME SECONDS LINK_JSON ROBOT_ID [RATE_HZ]

LINK_JSON holds LinkConfig fields (see profile_peer.py). NAME is the session name (the
envelope's ``source``). Every role prints "ready" once declared and ends on its own after
SECONDS:

- ``count-cmd``: counts the Commands on every ``robots/*/cmd`` by source and robot and
  prints one JSON line {"SOURCE>ROBOT": samples} (ROBOT_ID is ignored).
- ``command``: publishes ``walk`` Commands for ROBOT_ID at RATE_HZ (default 20) and prints
  {"sent": N}.
- ``flood``: publishes ``walk`` Commands for ROBOT_ID (full speed, a fresh stream) as fast
  as it can, a short sleep every 100 to stay bounded at about RATE_HZ (default 5000), and
  prints {"sent": N, "rate_hz": achieved}.
- ``garbage``: like ``flood``, but raw payloads the codec must reject: NaN and infinite
  speeds, a wrong schema, a wrong version, a wrong type, an oversized array, random bytes.
"""

from __future__ import annotations

import json
import os
import sys
import threading
import time
from collections import Counter

import msgpack

from profile_peer import link_from_json
from swarmlink import COMMAND, Session
from swarmlink.messages import Command

BURST = 100


def garbage_payloads(robot_id: str) -> list[bytes]:
    """One of each kind of hostile Command payload (envelope: schema, version, seq, stamp,
    source, incarnation, body)."""

    def envelope(body, schema="swarm.Command", version=1, seq=1):
        return msgpack.packb([schema, version, seq, 0.0, "garbage", 7, body])

    return [
        envelope([robot_id, "walk", float("nan"), 0.0, 0.0]),
        envelope([robot_id, "walk", float("inf"), 0.0, 0.0]),
        envelope([robot_id, "walk", 1.0, 0.0, 0.0], schema="swarm.Plan"),
        envelope([robot_id, "walk", 1.0, 0.0, 0.0], version=99),
        envelope([robot_id, "walk", "fast", 0.0, 0.0]),
        envelope([robot_id, "walk", list(range(5000)), 0.0, 0.0]),
        os.urandom(64),
    ]


def main() -> None:
    role, name, seconds, link_json, robot_id, *rest = sys.argv[1:]
    seconds = float(seconds)
    with Session(link_from_json(link_json), name) as session:
        key = session.keys.robot(robot_id, "cmd")
        if role == "count-cmd":
            counts: Counter[str] = Counter()
            lock = threading.Lock()

            def on_cmd(received) -> None:
                with lock:
                    counts[f"{received.header.source}>{session.keys.parse_id(received.key)}"] += 1

            session.subscribe(session.keys.all_robots("cmd"), Command, on_cmd)
            print("ready", flush=True)
            time.sleep(seconds)
            with lock:
                print(json.dumps(dict(counts)), flush=True)
            return
        rate = float(rest[0]) if rest else (20.0 if role == "command" else 5000.0)
        pub = session.publisher(key, Command, COMMAND)
        print("ready", flush=True)
        sent = 0
        start = time.monotonic()
        end = start + seconds
        if role == "command":
            while time.monotonic() < end:
                pub.publish(Command(robot_id, "walk", 0.3, 0.0, 0.0))
                sent += 1
                time.sleep(1.0 / rate)
        elif role == "flood":
            while time.monotonic() < end:
                for _ in range(BURST):
                    pub.publish(Command(robot_id, "walk", 1.0, 0.0, 1.5))
                sent += BURST
                ahead = sent / rate - (time.monotonic() - start)
                if ahead > 0:
                    time.sleep(ahead)
        elif role == "garbage":
            payloads = garbage_payloads(robot_id)
            while time.monotonic() < end:
                for i in range(BURST):
                    session.put_bytes(key, payloads[i % len(payloads)])
                sent += BURST
                ahead = sent / rate - (time.monotonic() - start)
                if ahead > 0:
                    time.sleep(ahead)
        else:
            raise SystemExit(f"unknown role {role}")
        print(json.dumps({"sent": sent, "rate_hz": sent / max(time.monotonic() - start, 1e-9)}), flush=True)


if __name__ == "__main__":
    main()
