"""Benchmarks of the link: swarmlink against raw zenoh-python in the same run.

``link``: two processes on loopback. Round-trip time of a ~100-byte state message
(ping -> echo -> pong, one at a time, STATE profile) and one-way throughput (a sender
blasts samples one by one, express as state is sent, with blocking congestion control so
none is dropped; the receiver counts), for raw zenoh (bytes of the same size) and for
swarmlink's typed path (encode, decode, validate), interleaved in rounds so machine noise
hits both alike. Ratios are swarmlink/raw.

``mesh``: N peer processes all-to-all, each publishing AgentState at a rate; delivery
ratio and latency (receive wall time - sender stamp, same host clock).

Workers run as ``python -m swarmlink.bench <role> ...`` subprocesses (zenoh is not
fork-safe).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import statistics
import subprocess
import sys
import threading
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import zenoh

from swarmlink import qos
from swarmlink.config import LinkConfig, loopback
from swarmlink.messages import AgentState
from swarmlink.session import Session, zenoh_config

log = logging.getLogger(__name__)

PING_KEY, PONG_KEY, BLAST_KEY = "ping", "pong", "blast"

# One-way throughput of state-sized samples, sent one by one as state is (express), with
# blocking congestion control so no sample is dropped and the rate is what gets through.
THROUGHPUT = qos.QoS("throughput", reliable=True, congestion=qos.Congestion.BLOCK, priority=qos.Priority.DATA,
                     express=True, keep_last=False)


def sample_state(i: int = 0) -> AgentState:
    """The benchmark message: an AgentState of about 100 bytes on the wire."""
    return AgentState("r1", 0.1 * i, (1.25, -3.5, 0.75, 0.5), (0.4, 0.1))


def percentiles(values) -> dict[str, float | None]:
    """p50/p95/p99/max of ``values`` (nearest-rank); None for each when there are none."""
    if len(values) == 0:
        return {"p50": None, "p95": None, "p99": None, "max": None}
    ordered = sorted(float(v) for v in values)

    def rank(p: float) -> float:
        return ordered[min(len(ordered) - 1, max(0, int(round(p / 100.0 * len(ordered) + 0.5)) - 1))]

    return {"p50": rank(50), "p95": rank(95), "p99": rank(99), "max": ordered[-1]}


# ---------------------------------------------------------------- the two transports
class RawEndpoint:
    """Raw zenoh-python: bytes in, bytes out, same knobs as swarmlink's profile."""

    def __init__(self, config: LinkConfig, profile: qos.QoS) -> None:
        self._z = zenoh.open(zenoh_config(config))
        self._profile = profile
        self._subs = []

    def publisher(self, key: str):
        pub = self._z.declare_publisher(
            key,
            congestion_control=zenoh.CongestionControl.BLOCK
            if self._profile.congestion is qos.Congestion.BLOCK
            else zenoh.CongestionControl.DROP,
            express=self._profile.express,
            reliability=zenoh.Reliability.RELIABLE if self._profile.reliable else zenoh.Reliability.BEST_EFFORT,
        )
        return pub.put

    def subscribe(self, key: str, on_payload) -> None:
        self._subs.append(self._z.declare_subscriber(key, lambda s: on_payload(s.payload.to_bytes())))

    def close(self) -> None:
        for sub in self._subs:
            sub.undeclare()
        self._z.close()


class TypedEndpoint:
    """swarmlink: typed messages, encode + validate on every hop."""

    def __init__(self, config: LinkConfig, profile: qos.QoS) -> None:
        self._s = Session(config, "bench")
        self._profile = profile

    def publisher(self, key: str):
        return self._s.publisher(key, AgentState, self._profile).publish

    def subscribe(self, key: str, on_message) -> None:
        self._s.subscribe(key, AgentState, lambda r: on_message(r.message))

    def close(self) -> None:
        self._s.close()


def _endpoint(impl: str, config: LinkConfig, profile: qos.QoS):
    return RawEndpoint(config, profile) if impl == "raw" else TypedEndpoint(config, profile)


def _payload_for(impl: str):
    """What the sender puts: raw bytes of the same size as the typed message."""
    if impl == "raw":
        from swarmlink import codec
        from swarmlink.session import schema_of

        blob = codec.encode(schema_of(AgentState), sample_state(), 1, 0.0, "bench", 1)
        return blob
    return sample_state()


# ---------------------------------------------------------------- workers (child side)
def run_echo(impl: str, port: int, peer_port: int, duration_s: float) -> None:
    ep = _endpoint(impl, loopback(port, (peer_port,)), qos.STATE)
    pong = ep.publisher(PONG_KEY)
    ep.subscribe(PING_KEY, pong)
    time.sleep(duration_s)
    ep.close()


def run_blast(impl: str, port: int, peer_port: int, count: int, start_delay_s: float) -> None:
    ep = _endpoint(impl, loopback(port, (peer_port,)), THROUGHPUT)
    put = ep.publisher(BLAST_KEY)
    payload = _payload_for(impl)
    time.sleep(start_delay_s)
    for _ in range(count):
        put(payload)
    time.sleep(1.0)
    ep.close()


# ---------------------------------------------------------------- parent side
def _spawn(*args: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "swarmlink.bench", *args], env=dict(os.environ))


def measure_rtt(impl: str, port: int, pings: int, warmup: int) -> list[float]:
    """RTTs in µs for ``pings`` sequential round trips."""
    child = _spawn("echo", impl, str(port + 1), str(port), "60")
    ep = _endpoint(impl, loopback(port), qos.STATE)
    got = threading.Event()
    ep.subscribe(PONG_KEY, lambda _m: got.set())
    ping = ep.publisher(PING_KEY)
    payload = _payload_for(impl)
    rtts: list[float] = []
    try:
        deadline = time.monotonic() + 20.0
        while time.monotonic() < deadline:  # wait for the echo to be wired up
            got.clear()
            ping(payload)
            if got.wait(0.2):
                break
        for i in range(warmup + pings):
            got.clear()
            t0 = time.perf_counter()
            ping(payload)
            if not got.wait(1.0):
                continue
            if i >= warmup:
                rtts.append((time.perf_counter() - t0) * 1e6)
    finally:
        ep.close()
        child.terminate()
        child.wait(5)
    return rtts


def measure_throughput(impl: str, port: int, count: int) -> float:
    """Messages per second received from a blasting sender."""
    ep = _endpoint(impl, loopback(port), THROUGHPUT)
    lock = threading.Lock()
    stamps: list[float] = []

    def on_message(_m) -> None:
        with lock:
            stamps.append(time.perf_counter())

    ep.subscribe(BLAST_KEY, on_message)
    child = _spawn("blast", impl, str(port + 1), str(port), str(count), "1.5")
    try:
        deadline = time.monotonic() + 60.0
        while time.monotonic() < deadline and child.poll() is None:
            time.sleep(0.05)
    finally:
        child.wait(10)
        ep.close()
    if len(stamps) < 2:
        return 0.0
    return (len(stamps) - 1) / (stamps[-1] - stamps[0])


@dataclass
class LinkBenchConfig:
    pings: int = 2000
    warmup: int = 200
    messages: int = 50000
    rounds: int = 3
    base_port: int = 17600
    json_out: Path | None = None


def main(config: LinkBenchConfig) -> dict:
    """Run the link benchmark; returns (and writes) the JSON report."""
    rtt: dict[str, list[float]] = {"raw": [], "swarmlink": []}
    thr: dict[str, list[float]] = {"raw": [], "swarmlink": []}
    port = config.base_port
    for round_index in range(config.rounds):
        for impl in ("raw", "swarmlink") if round_index % 2 == 0 else ("swarmlink", "raw"):
            rtt[impl] += measure_rtt(impl, port, config.pings, config.warmup)
            port += 2
            thr[impl].append(measure_throughput(impl, port, config.messages))
            port += 2
            log.info("round %d %s: throughput %.0f msg/s", round_index, impl, thr[impl][-1])
    report = {
        "message_bytes": len(_payload_for("raw")),
        "rounds": config.rounds,
        "raw_rtt_us": percentiles(rtt["raw"]),
        "swarmlink_rtt_us": percentiles(rtt["swarmlink"]),
        "raw_throughput_msgs": statistics.median(thr["raw"]),
        "swarmlink_throughput_msgs": statistics.median(thr["swarmlink"]),
    }
    report["rtt_ratio"] = report["swarmlink_rtt_us"]["p50"] / report["raw_rtt_us"]["p50"]
    report["rtt_p99_ratio"] = report["swarmlink_rtt_us"]["p99"] / report["raw_rtt_us"]["p99"]
    report["throughput_ratio"] = report["swarmlink_throughput_msgs"] / max(report["raw_throughput_msgs"], 1e-9)
    report["config"] = {k: str(v) for k, v in asdict(config).items()}
    _write(report, config.json_out)
    return report


# ---------------------------------------------------------------- mesh
def run_mesh_peer(index: int, peers: int, base_port: int, rate_hz: float, start_at: float, duration_s: float) -> None:
    """One mesh peer: publish AgentState at ``rate_hz`` during the window; print stats JSON."""
    config = loopback(base_port + index, tuple(base_port + j for j in range(index)))
    me = f"p{index}"
    latencies: list[float] = []
    received: dict[str, int] = {}
    lock = threading.Lock()
    with Session(config, me) as session:

        def on_state(r) -> None:
            if r.message.robot_id == me:
                return
            now = time.time()
            with lock:
                received[r.message.robot_id] = received.get(r.message.robot_id, 0) + 1
                latencies.append((now - r.header.stamp) * 1e3)

        session.subscribe(session.keys.all_agents("state"), AgentState, on_state)
        pub = session.publisher(session.keys.agent(me, "state"), AgentState)
        time.sleep(max(0.0, start_at - time.time()))
        period = 1.0 / rate_hz
        sent = 0
        next_t = time.monotonic()
        end = time.monotonic() + duration_s
        while time.monotonic() < end:
            pub.publish(AgentState(me, float(sent), (float(index), 0.0, 0.0, 0.0), (0.0, 0.0)))
            sent += 1
            next_t += period
            time.sleep(max(0.0, next_t - time.monotonic()))
        time.sleep(1.5)  # let the last samples of the others arrive
        with lock:
            result = {"id": me, "sent": sent, "received": dict(received), "latencies_ms": latencies}
    print(json.dumps(result), flush=True)


@dataclass
class MeshBenchConfig:
    peers: int = 20
    rate_hz: float = 50.0
    duration_s: float = 10.0
    base_port: int = 17700
    json_out: Path | None = None


def mesh_main(config: MeshBenchConfig) -> dict:
    """Run the all-to-all benchmark; returns (and writes) the JSON report."""
    start_at = time.time() + 3.0 + 0.15 * config.peers  # all peers up and connected by then
    children = [
        subprocess.Popen(
            [sys.executable, "-m", "swarmlink.bench", "mesh-peer", str(i), str(config.peers),
             str(config.base_port), str(config.rate_hz), repr(start_at), str(config.duration_s)],
            stdout=subprocess.PIPE,
            text=True,
        )
        for i in range(config.peers)
    ]
    results = []
    try:
        for child in children:
            out, _ = child.communicate(timeout=config.duration_s + 60.0)
            results.append(json.loads(out.strip().splitlines()[-1]))
    finally:
        for child in children:
            if child.poll() is None:
                child.kill()
                child.wait()
    sent = {r["id"]: r["sent"] for r in results}
    expected = sum(n * (config.peers - 1) for n in sent.values())
    delivered = sum(min(count, sent.get(src, 0)) for r in results for src, count in r["received"].items())
    latencies = [lat for r in results for lat in r["latencies_ms"]]
    report = {
        "peers": config.peers,
        "rate_hz": config.rate_hz,
        "duration_s": config.duration_s,
        "samples_expected": expected,
        "samples_delivered": delivered,
        "delivery_ratio": delivered / max(expected, 1),
        "latency_ms": percentiles(latencies),
    }
    _write(report, config.json_out)
    return report


def _write(report: dict, path: Path | None) -> None:
    if path is not None:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        Path(path).write_text(json.dumps(report, indent=2) + "\n")


def _worker(argv: list[str]) -> None:
    parser = argparse.ArgumentParser(prog="python -m swarmlink.bench")
    sub = parser.add_subparsers(dest="role", required=True)
    echo = sub.add_parser("echo")
    blast = sub.add_parser("blast")
    for p in (echo, blast):
        p.add_argument("impl", choices=("raw", "swarmlink"))
        p.add_argument("port", type=int)
        p.add_argument("peer_port", type=int)
    echo.add_argument("duration_s", type=float)
    blast.add_argument("count", type=int)
    blast.add_argument("start_delay_s", type=float)
    mesh = sub.add_parser("mesh-peer")
    for name, kind in (("index", int), ("peers", int), ("base_port", int), ("rate_hz", float),
                       ("start_at", float), ("duration_s", float)):
        mesh.add_argument(name, type=kind)
    args = parser.parse_args(argv)
    if args.role == "echo":
        run_echo(args.impl, args.port, args.peer_port, args.duration_s)
    elif args.role == "blast":
        run_blast(args.impl, args.port, args.peer_port, args.count, args.start_delay_s)
    else:
        run_mesh_peer(args.index, args.peers, args.base_port, args.rate_hz, args.start_at, args.duration_s)


if __name__ == "__main__":
    _worker(sys.argv[1:])
