"""``swarm bench mesh --sizes``: what one agent receives and spends as the fleet grows.

N peer processes at a constant density (``density`` peers per 100 m², a square of side
sqrt(100 N / density) m), each walking a straight line at ``speed_m_s`` that reflects off
the square's walls (seeded, so every peer can compute every other's position at any time).
Each publishes AgentState at ``rate_hz`` from its position into its cell
(swarmlink.CellPublisher) and hears the cells within ``range_m + margin_m``
(re-subscribing as it walks), the way an agent does. ``cell_m`` 0: no cells, every peer
hears the whole fleet (the baseline).

Per peer: samples received per second, CPU (user + system, fraction of one core) over
the window, the mean number of peers within ``range_m``, and delivery within range (of
the samples a peer within ``range_m`` sent, the fraction received). With cells, received
and CPU stay flat as N grows at constant density; without, they grow with N.

Every peer is a Zenoh client of one router (the orchestrator's process), the set-up that
scales for a large local fleet (peers would need N(N-1)/2 links); ``--peer-mesh``: all
peers connect to each other instead.
"""

from __future__ import annotations

import json
import math
import os
import random
import resource
import statistics
import subprocess
import sys
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

from swarmlink.config import LinkConfig
from swarmlink.messages import AgentState
from swarmlink.qos import STATE
from swarmlink.session import Session
from swarmlink.stats import percentiles


@dataclass(frozen=True)
class Walk:
    """Peer ``index``'s seeded straight walk in the square [0, side]² m, reflecting at the walls."""

    x0: float
    y0: float
    vx: float
    vy: float
    side: float

    @classmethod
    def of(cls, index: int, side: float, speed_m_s: float, seed: int) -> "Walk":
        rng = random.Random(f"cells-bench:{seed}:{index}")
        heading = rng.uniform(-math.pi, math.pi)
        return cls(rng.uniform(0.0, side), rng.uniform(0.0, side), speed_m_s * math.cos(heading),
                   speed_m_s * math.sin(heading), side)

    def at(self, t: float) -> tuple[float, float]:
        """Position (x, y) m at ``t`` s after the start."""
        return _reflect(self.x0 + self.vx * t, self.side), _reflect(self.y0 + self.vy * t, self.side)


def _reflect(u: float, side: float) -> float:
    u = math.fmod(u, 2.0 * side)
    u = u + 2.0 * side if u < 0 else u
    return 2.0 * side - u if u > side else u


@dataclass
class CellsBenchConfig:
    sizes: tuple[int, ...] = (8, 16, 32, 48)
    density: float = 10.0  # peers per 100 m²
    range_m: float = 5.0
    margin_m: float = 1.5
    cell_m: float = 4.0
    rate_hz: float = 10.0
    speed_m_s: float = 0.5
    duration_s: float = 10.0
    seed: int = 0
    peer_mesh: bool = False
    base_port: int = 18700
    json_out: Path | None = None
    baseline: bool = True  # also run every size with cell_m 0


@dataclass(frozen=True)
class PeerSpec:
    index: int
    peers: int
    side: float
    config: dict = field(default_factory=dict)  # CellsBenchConfig fields the peer needs
    link: dict = field(default_factory=dict)


def side_for(peers: int, density: float) -> float:
    """The square's side (m) holding ``peers`` at ``density`` per 100 m²."""
    return math.sqrt(100.0 * peers / density)


def run_peer(spec: PeerSpec) -> dict:
    """One peer's window; returns its figures."""
    cfg = spec.config
    period = 1.0 / cfg["rate_hz"]
    walks = [Walk.of(i, spec.side, cfg["speed_m_s"], cfg["seed"]) for i in range(spec.peers)]
    me, walk = f"p{spec.index}", walks[spec.index]
    phases = [random.Random(f"cells-phase:{i}").uniform(0.0, period) for i in range(spec.peers)]
    link = LinkConfig(**{**spec.link, "connect": tuple(spec.link.get("connect", ())),
                         "listen": tuple(spec.link.get("listen", ()))})
    received: dict[str, int] = {}
    in_range = [0]
    latencies: list[float] = []
    lock = threading.Lock()
    with Session(link, me) as session:
        keys = session.keys
        near = cfg["range_m"] + cfg["margin_m"]

        def exprs(x: float, y: float) -> list[str]:
            if not keys.spatial:
                return [keys.all_agents("state")]
            return [keys.agents_in_cell("state", c) for c in sorted(keys.cells_within(x, y, near))]

        def on_state(r) -> None:
            src = r.message.robot_id
            if src == me:
                return
            now = time.time()
            mx, my = walk.at(r.message.sim_time_s)
            close = math.dist((mx, my), r.message.state[:2]) <= cfg["range_m"]
            with lock:
                received[src] = received.get(src, 0) + 1
                in_range[0] += close
                latencies.append((now - r.header.stamp) * 1e3)

        sub = session.subscribe(exprs(*walk.at(0.0)), AgentState, on_state)
        pub = session.cell_publisher(me, "state", AgentState, STATE)
        print("ready", flush=True)
        start = float(sys.stdin.readline())  # the same wall-clock start for every peer
        time.sleep(max(0.0, start + phases[spec.index] - time.time()))
        cpu0 = _cpu_s()
        sent, k = 0, 0
        while True:
            t_rel = phases[spec.index] + k * period
            if t_rel >= cfg["duration_s"]:
                break
            time.sleep(max(0.0, start + t_rel - time.time()))
            x, y = walk.at(t_rel)
            sub.set_key_exprs(exprs(x, y))
            pub.publish(AgentState(me, t_rel, (x, y, 0.0, cfg["speed_m_s"]), (0.0, 0.0)), position=(x, y))
            sent, k = sent + 1, k + 1
        cpu = _cpu_s() - cpu0
        time.sleep(1.0)  # the others' last samples
        with lock:
            got, close_got, lat = dict(received), in_range[0], list(latencies)
    expected, neighbours = 0, []
    for j, other in enumerate(walks):
        count = 0
        for kk in range(int(math.ceil((cfg["duration_s"] - phases[j]) / period))):
            t = phases[j] + kk * period
            if j != spec.index and math.dist(walk.at(t), other.at(t)) <= cfg["range_m"]:
                count += 1
        expected += count
        neighbours.append(count)
    return {
        "id": me, "sent": sent, "received": sum(got.values()), "received_in_range": close_got,
        "expected_in_range": expected, "mean_neighbours": sum(neighbours) / max(k, 1), "cpu_s": cpu,
        "latencies_ms": lat,
    }


def _cpu_s() -> float:
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


def _links(config: CellsBenchConfig, peers: int, cell_m: float, router_port: int) -> list[dict]:
    base = dict(multicast=False, fleet="cellsbench", cell_m=cell_m)
    if config.peer_mesh:
        return [dict(base, mode="peer", listen=[f"tcp/127.0.0.1:{router_port + 1 + i}"],
                     connect=[f"tcp/127.0.0.1:{router_port + 1 + j}" for j in range(i)]) for i in range(peers)]
    return [dict(base, mode="client", connect=[f"tcp/127.0.0.1:{router_port}"]) for _ in range(peers)]


def run_size(config: CellsBenchConfig, peers: int, cell_m: float, port: int) -> dict:
    """Run ``peers`` peers for one window; the size's summary."""
    side = side_for(peers, config.density)
    router = None
    if not config.peer_mesh:
        router = Session(LinkConfig(mode="router", listen=(f"tcp/127.0.0.1:{port}",), multicast=False,
                                    fleet="cellsbench", cell_m=cell_m), "router")
    peer_cfg = {k: v for k, v in asdict(config).items() if k in ("range_m", "margin_m", "rate_hz", "speed_m_s",
                                                                   "duration_s", "seed")}
    children = []
    try:
        for i, link in enumerate(_links(config, peers, cell_m, port)):
            spec = PeerSpec(i, peers, side, peer_cfg, link)
            children.append(subprocess.Popen([sys.executable, "-m", "swarmlink.cells_bench", json.dumps(asdict(spec))],
                                             stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True))
        for child in children:  # every peer up and subscribed (bounded by the child's own exit)
            if child.stdout.readline().strip() != "ready":
                raise RuntimeError("a cells-bench peer failed to start")
        time.sleep(1.0 + 0.02 * peers)  # subscriptions propagate
        start_at = repr(time.time() + 0.5)
        for child in children:
            child.stdin.write(start_at + "\n")
            child.stdin.flush()
        results = [json.loads(c.communicate(timeout=config.duration_s + 90.0)[0].strip().splitlines()[-1])
                   for c in children]
    finally:
        for child in children:
            if child.poll() is None:
                child.kill()
                child.wait()
        if router is not None:
            router.close()
    window = config.duration_s
    per_s = [r["received"] / window for r in results]
    expected = sum(r["expected_in_range"] for r in results)
    return {
        "peers": peers,
        "cell_m": cell_m,
        "side_m": side,
        "received_per_peer_per_s": statistics.median(per_s),
        "received_per_peer_per_s_max": max(per_s),
        "cpu_per_peer": statistics.median(r["cpu_s"] / window for r in results),
        "mean_neighbours_in_range": statistics.median(r["mean_neighbours"] for r in results),
        "delivery_in_range": sum(r["received_in_range"] for r in results) / max(expected, 1),
        "latency_ms": percentiles([lat for r in results for lat in r["latencies_ms"]]),
    }


def main(config: CellsBenchConfig) -> dict:
    """Every size with cells (and, with ``baseline``, without); returns (and writes) the report."""
    runs, port = [], config.base_port
    for peers in config.sizes:
        for cell_m in (config.cell_m, 0.0) if config.baseline and config.cell_m > 0 else (config.cell_m,):
            runs.append(run_size(config, peers, cell_m, port))
            port += peers + 2
    cells = [r for r in runs if r["cell_m"] > 0]
    report = {
        "config": {k: (list(v) if isinstance(v, tuple) else str(v) if isinstance(v, Path) else v)
                   for k, v in asdict(config).items()},
        "runs": runs,
        "load_average": os.getloadavg(),
    }
    if len(cells) >= 2:
        first, last = cells[0], cells[-1]
        report["received_growth"] = last["received_per_peer_per_s"] / max(first["received_per_peer_per_s"], 1e-9)
        report["cpu_growth"] = last["cpu_per_peer"] / max(first["cpu_per_peer"], 1e-9)
        report["fleet_growth"] = last["peers"] / first["peers"]
    if config.json_out is not None:
        Path(config.json_out).parent.mkdir(parents=True, exist_ok=True)
        Path(config.json_out).write_text(json.dumps(report, indent=2) + "\n")
    return report


if __name__ == "__main__":
    raw = json.loads(sys.argv[1])
    print(json.dumps(run_peer(PeerSpec(**raw))), flush=True)
