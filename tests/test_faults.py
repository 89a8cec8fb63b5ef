"""The fault relay and the fault-matrix runner (``deploy/faults.py``).

The relay is tested in-process on loopback against an echo server: it really delays (a
round trip takes two one-way delays and little more, and a changed delay applies to what
follows), never reorders a stream under jitter, really blackholes (nothing passes until
released, then everything does, intact), and bounds its buffers. Packet loss is tested in
a namespace of the test's own: the iptables rules drop segments (their counters say so)
while TCP still delivers every byte, and at probability 1 nothing gets through. Last, one
tiny real-time cell (two robots, a few simulated seconds, loss and delay on the agent
link) runs end to end and makes a table.
"""

from __future__ import annotations

import json
import os
import shutil
import socket
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from conftest import TESTS
from deploy.faults import (
    READ_CHUNK_BYTES, RELAY_BASE_PORT, FaultMatrixConfig, FaultRelay, LinkFault, RelayConfig, Route,
    default_faults, dropped_packets, iptables_binary, loss_rules, main, markdown_table,
    relay_routes,
)
from deploy.netns import NetnsLab, NetnsUnavailable, check_available
from scenarios.registry import ScenarioRef

IO_TIMEOUT_S = 5.0
RTT_SLACK_S = 0.15  # what a loopback round trip may add to the relay's delays on a busy machine
HELD_WAIT_S = 0.5  # how long a blackholed round trip is waited for


class EchoServer:
    """A loopback echo server in a thread; a context manager."""

    def __init__(self) -> None:
        self.listener = socket.create_server(("127.0.0.1", 0))
        self.listener.settimeout(IO_TIMEOUT_S)
        self.port = self.listener.getsockname()[1]
        self.thread = threading.Thread(target=self._serve, daemon=True)

    def _serve(self) -> None:
        try:
            conn, _ = self.listener.accept()
        except OSError:
            return
        with conn:
            conn.settimeout(IO_TIMEOUT_S)
            try:
                while data := conn.recv(65536):
                    conn.sendall(data)
            except OSError:
                pass

    def __enter__(self) -> "EchoServer":
        self.thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self.listener.close()
        self.thread.join(IO_TIMEOUT_S)


def recv_exact(sock: socket.socket, size: int) -> bytes:
    chunks, got = [], 0
    while got < size:
        chunk = sock.recv(size - got)
        assert chunk, "connection closed early"
        chunks.append(chunk)
        got += len(chunk)
    return b"".join(chunks)


def relay_to(port: int, **kw) -> FaultRelay:
    return FaultRelay(RelayConfig((Route(0, port),), **kw))


def round_trip(sock: socket.socket, payload: bytes) -> float:
    started = time.monotonic()
    sock.sendall(payload)
    assert recv_exact(sock, len(payload)) == payload
    return time.monotonic() - started


# ---------------------------------------------------------------- relay, in-process
def test_relay_adds_its_one_way_delay_in_both_directions():
    delay = 0.1
    with EchoServer() as echo, relay_to(echo.port, delay_s=delay) as relay:
        with socket.create_connection(("127.0.0.1", relay.ports[0]), timeout=IO_TIMEOUT_S) as sock:
            delayed = [round_trip(sock, os.urandom(100)) for _ in range(5)]
            relay.set_delay(0.0)
            prompt = [round_trip(sock, os.urandom(100)) for _ in range(5)]
        stats = relay.stats()
    # Both directions are held for ``delay``: no round trip can be shorter than two of them,
    # and a typical one is not much longer (a delay applied twice, or per direction more
    # than once, would be).
    assert min(delayed) >= 2 * delay, delayed
    assert statistics.median(delayed) < 2 * delay + RTT_SLACK_S, delayed
    # set_delay applies to what is read after it: the delay is gone.
    assert statistics.median(prompt) < delay, prompt
    assert stats["connections"] == 1 and stats["bytes_forwarded"] == 2 * 10 * 100


def test_relay_jitter_never_reorders_the_stream():
    with EchoServer() as echo, relay_to(echo.port, delay_s=0.02, jitter_s=0.02, seed=3) as relay:
        with socket.create_connection(("127.0.0.1", relay.ports[0]), timeout=IO_TIMEOUT_S) as sock:
            sent = b"".join(i.to_bytes(4, "big") for i in range(2000))
            for k in range(0, len(sent), 400):  # many small writes, each jittered on its own
                sock.sendall(sent[k:k + 400])
                time.sleep(0.001)
            assert recv_exact(sock, len(sent)) == sent


def test_blackhole_passes_nothing_until_released_then_everything():
    with EchoServer() as echo, relay_to(echo.port) as relay:
        with socket.create_connection(("127.0.0.1", relay.ports[0]), timeout=IO_TIMEOUT_S) as sock:
            # Open, a round trip is far quicker than the wait below, so that wait's timeout
            # is the blackhole's doing.
            assert round_trip(sock, b"before") < HELD_WAIT_S / 2
            relay.set_blackhole(True)
            time.sleep(0.05)  # the switch is applied on the relay's own loop
            sock.sendall(b"held")
            sock.settimeout(HELD_WAIT_S)
            with pytest.raises(socket.timeout):
                sock.recv(10)
            forwarded = relay.stats()["bytes_forwarded"]
            relay.set_blackhole(False)
            sock.settimeout(IO_TIMEOUT_S)
            assert recv_exact(sock, 4) == b"held"
    assert forwarded == 2 * len(b"before")


def test_relay_buffers_are_bounded_while_blackholed():
    chunks = 2
    with EchoServer() as echo, relay_to(echo.port, max_buffered_chunks=chunks) as relay:
        relay.set_blackhole(True)
        with socket.create_connection(("127.0.0.1", relay.ports[0]), timeout=IO_TIMEOUT_S) as sock:
            sock.setblocking(False)
            pushed, block = 0, os.urandom(READ_CHUNK_BYTES)
            deadline = time.monotonic() + 3.0
            while time.monotonic() < deadline and pushed < 64 * READ_CHUNK_BYTES:
                try:
                    pushed += sock.send(block)
                except BlockingIOError:
                    time.sleep(0.01)
        peak = relay.stats()["peak_buffered_bytes"]
    # Queue + the chunk the writer holds + the one the reader is putting, per direction.
    assert 0 < peak <= (chunks + 2) * READ_CHUNK_BYTES, (peak, pushed)
    assert pushed > peak  # the rest waits in the kernel's socket buffers (back-pressure)


def test_relay_rejects_bad_settings_and_unreachable_targets():
    with pytest.raises(ValueError):
        RelayConfig((Route(0, 1),), delay_s=-0.1)
    with pytest.raises(ValueError):
        RelayConfig((Route(0, 1),), jitter_s=float("nan"))
    closed = socket.create_server(("127.0.0.1", 0))
    dead_port = closed.getsockname()[1]
    closed.close()
    with relay_to(dead_port, connect_timeout_s=1.0) as relay:
        with socket.create_connection(("127.0.0.1", relay.ports[0]), timeout=IO_TIMEOUT_S) as sock:
            sock.settimeout(IO_TIMEOUT_S)
            assert sock.recv(10) == b""  # closed by the relay, not left hanging
        assert relay.stats()["failed_connects"] == 1


# ---------------------------------------------------------------- matrix plumbing
def test_every_later_agent_reaches_every_earlier_one_through_its_own_relay_port():
    routes = relay_routes(["r1", "r2", "r3"])
    assert set(routes) == {("r2", "r1"), ("r3", "r1"), ("r3", "r2")}
    assert len({r.listen_port for r in routes.values()}) == 3
    assert all(RELAY_BASE_PORT <= r.listen_port for r in routes.values())


def test_default_matrix_is_the_whole_grid_and_the_quick_subset_is_smaller():
    grid = {(f.loss, f.delay_s) for f in default_faults()}
    assert grid == {(l, d) for l in (0, 0.1, 0.3) for d in (0, 0.05, 0.1)}
    quick = {(f.loss, f.delay_s) for f in default_faults(quick=True)}
    assert (0.1, 0.05) in quick and quick < grid
    assert all(f.jitter_s < f.delay_s or f.delay_s == 0 for f in default_faults())
    with pytest.raises(ValueError):
        loss_rules(1.5)


def test_markdown_table_has_one_row_per_cell_and_shows_failures():
    ok = {"case": "crossing", "robots": 4, "loss": 0.1, "delay_ms": 50.0, "jitter_ms": 10.0, "collisions": 0,
          "success": True, "min_separation_m": 0.61, "reached": 4, "makespan_s": 38.4,
          "real_time_factor": 0.98, "dropped_packets": 7}
    failed = {"case": "crossing", "loss": 0.3, "delay_ms": 100.0, "jitter_ms": 20.0, "error": "agents never came up\nlog"}
    hit = ok | {"collisions": 3, "robot_robot_collisions": 1, "robot_obstacle_collisions": 2, "success": False}
    lines = markdown_table({"cells": [ok, failed, hit]}).strip().splitlines()
    assert len(lines) == 5 and all(line.count("|") == lines[0].count("|") for line in lines)
    assert "| crossing | 10 % | 50 ± 10 ms | 0 | yes | 0.61 | 4/4 | 38.4 | 0.98 | 7 |" == lines[2]
    assert "failed: agents never came up" in lines[3]
    assert "| 3 (1 r-r, 2 r-o) | no |" in lines[4]


# ---------------------------------------------------------------- in a namespace
@pytest.fixture(scope="module")
def lossy_lab_available():
    try:
        check_available()
        iptables_binary()
    except (NetnsUnavailable, RuntimeError) as err:
        pytest.skip(f"namespaces or iptables unavailable: {err}")


def echo_in(lab: NetnsLab, tmp_path: Path, count: int, timeout_s: float) -> dict:
    log = tmp_path / f"echo-{count}.log"
    proc = lab.run("h", [sys.executable, str(TESTS / "faults_echo.py"), str(RELAY_BASE_PORT), str(count),
                         "2000", str(timeout_s)], log)
    proc.wait(timeout_s * (count + 2))
    return json.loads(log.read_text().strip().splitlines()[-1])


def add_loss(lab: NetnsLab, probability: float) -> None:
    for rule in loss_rules(probability):
        subprocess.run(lab.command("h", [iptables_binary(), *rule]), check=True, capture_output=True, timeout=10)


@pytest.mark.integration
def test_loss_rules_drop_segments_and_tcp_still_delivers_everything(tmp_path, lossy_lab_available):
    with NetnsLab(["h"]) as lab:
        add_loss(lab, 0.2)
        # Few round trips: at 20 % loss each one can wait out TCP's retransmission back-off
        # (1 + 2 + 4 + 8 + 16 s after five losses of one segment in a row; at 30 % loss and a
        # 30 s bound that failed a CI run once).
        result = echo_in(lab, tmp_path, count=10, timeout_s=60.0)
        dropped = dropped_packets(lambda argv: lab.command("h", argv))
    assert result == {"ok": True, "bytes": 10 * 2000, "error": None}
    assert dropped > 0  # segments really were lost, and TCP retransmitted them
    assert not lab.leftovers()


@pytest.mark.integration
def test_loss_of_one_blackholes_the_link(tmp_path, lossy_lab_available):
    with NetnsLab(["h"]) as lab:
        add_loss(lab, 1.0)
        result = echo_in(lab, tmp_path, count=1, timeout_s=1.0)
        dropped = dropped_packets(lambda argv: lab.command("h", argv))
    assert result["ok"] is False and result["bytes"] == 0
    assert dropped > 0


@pytest.mark.integration
@pytest.mark.slow
def test_a_two_robot_run_with_loss_and_delay_between_agents_completes(tmp_path, lossy_lab_available):
    """A tiny matrix, one real-time cell: agents talk only through the relay (and the loss
    rules), the run ends with the simulator's results, and the table is written."""
    config = FaultMatrixConfig(
        cases=(ScenarioRef("circle-swap", (("robots", "2"), ("radius", "1.5"))),),
        faults=(LinkFault(loss=0.1, delay_s=0.05, jitter_s=0.01),),
        json_out=tmp_path / "faults.json", markdown_out=tmp_path / "faults.md",
        log_dir=tmp_path / "logs", duration_s=4.0, startup_timeout_s=60.0,
    )
    report = main(config)
    (cell,) = report["cells"]
    assert "error" not in cell, cell.get("error")
    assert cell["sim_time_s"] == pytest.approx(4.0, abs=0.1)
    assert cell["relay_bytes"] > 0            # agent-to-agent data went through the relay
    assert cell["direct_agent_links"] == 0    # and never around it
    assert cell["dropped_packets"] > 0        # the loss rules were in its path
    assert len(cell["contact_events"]) == cell["collisions"]  # every contact, as in the eval JSON
    assert "min_body_clearance_m" in cell  # None here: circle-swap has no obstacles
    assert json.loads((tmp_path / "faults.json").read_text())["cells"] == report["cells"]
    table = (tmp_path / "faults.md").read_text().strip().splitlines()
    assert len(table) == 3 and table[2].startswith("| circle-swap:robots=2,radius=1.5 | 10 % | 50 ± 10 ms |")
