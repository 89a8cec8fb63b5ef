"""swarmlink over real Zenoh: separate peer processes on loopback, multicast off."""

from __future__ import annotations

import signal
import threading
import time

import pytest
import zenoh

from link_worker import SAMPLES, hostile_payloads, key_for
from swarmlink import COMMAND, STATE, LinkConfig, LinkConfigError, Session, loopback
from swarmlink.config import hosted_link, lockstep_link
from swarmlink.messages import AgentState, Command

pytestmark = pytest.mark.integration


def wait_ready(proc, timeout_s: float = 15.0) -> None:
    line = proc.stdout.readline()
    assert line.strip() == "ready", f"worker failed to start: {line!r} {proc.stderr.read() if proc.poll() is not None else ''}"


def test_every_message_type_round_trips(workers, port, fleet):
    with Session(loopback(port, fleet=fleet), "test") as session:
        subs = {
            (k, t): session.subscribe(key_for(session, k, t), type(m)) for (k, t), m in SAMPLES.items()
        }
        wait_ready(workers.start("link_worker.py", "publish-all", 0, port, fleet))
        for (kind, topic), sub in subs.items():
            assert sub.wait_for(lambda latest: len(latest) > 0, 10.0), f"nothing on {kind}/{topic}"
            got = sub.latest()
            assert got.message == SAMPLES[(kind, topic)]
            assert got.header.schema == type(got.message).SCHEMA and got.header.seq >= 1
            assert got.header.source == "worker-publish-all"
            assert sub.stats.rejected_total == 0


def test_wildcard_subscription_hears_every_robot(workers, port, fleet):
    with Session(loopback(port, fleet=fleet), "test") as session:
        sub = session.subscribe(session.keys.all_agents("state"), AgentState)
        for robot in ("r1", "r2", "r3"):
            wait_ready(workers.start("link_worker.py", "stream", 0, port, fleet, robot, 3))
        assert sub.wait_for(lambda latest: len(latest) == 3, 10.0)
        assert {session.keys.parse_id(k) for k in sub.all_latest()} == {"r1", "r2", "r3"}


def test_two_fleets_never_hear_each_other(workers, port, fleet):
    with Session(loopback(port, fleet=fleet), "test") as session:
        ours = session.subscribe(session.keys.everything(), AgentState)
        wait_ready(workers.start("link_worker.py", "stream", 0, port, fleet + "x", "r9", 2))
        wait_ready(workers.start("link_worker.py", "stream", 0, port, fleet, "r1", 2))
        assert ours.wait_for(lambda latest: len(latest) >= 1, 10.0)
        time.sleep(1.0)
        assert set(ours.all_latest()) == {session.keys.agent("r1", "state")}


def test_sigkilled_peer_leaves_membership_within_1s(workers, port, fleet):
    left: dict[str, float] = {}
    with Session(loopback(port, fleet=fleet), "test") as session:
        members = session.membership("agent", on_leave=lambda role, mid: left.setdefault(mid, time.monotonic()))
        proc = workers.start("link_worker.py", "announce", 0, port, fleet, "r7", 30)
        wait_ready(proc)
        assert members.wait_for(lambda m: ("agent", "r7") in m, 10.0)
        killed_at = time.monotonic()
        proc.send_signal(signal.SIGKILL)
        assert members.wait_for(lambda m: ("agent", "r7") not in m, 5.0)
        assert left["r7"] - killed_at < 1.0


def test_late_joiner_gets_the_latest_state(workers, port, fleet):
    with Session(loopback(port, fleet=fleet), "test") as session:
        wait_ready(workers.start("link_worker.py", "publish-once", 0, port, fleet, "r4", 10))
        time.sleep(1.0)  # published long before we subscribe
        sub = session.subscribe(session.keys.agent("r4", "state"), AgentState, history=True)
        assert sub.wait_for(lambda latest: len(latest) == 1, 5.0)


def test_deadline_marks_a_silent_key_stale(workers, port, fleet):
    with Session(loopback(port, fleet=fleet), "test") as session:
        sub = session.subscribe(session.keys.agent("r5", "state"), AgentState, deadline_s=0.3)
        key = session.keys.agent("r5", "state")
        assert sub.is_stale(key)
        wait_ready(workers.start("link_worker.py", "stream", 0, port, fleet, "r5", 1.5))
        assert sub.wait_for(lambda latest: key in latest, 10.0)
        assert not sub.is_stale(key)
        time.sleep(2.0)  # the stream ended
        assert sub.is_stale(key)


def test_hostile_payloads_are_dropped_and_counted_while_good_traffic_flows(workers, port, fleet):
    received = []
    with Session(loopback(port, fleet=fleet), "test") as session:
        sub = session.subscribe(session.keys.agent("r1", "state"), AgentState, received.append)
        proc = workers.start("link_worker.py", "hostile", 0, port, fleet)
        wait_ready(proc)
        proc.wait(20)
        bad = len(hostile_payloads())
        assert sub.wait_for(lambda _l: sub.stats.accepted >= bad, 5.0)
        assert len(received) == bad  # every good sample arrived
        assert sub.stats.rejected_total == bad
        reasons = sub.stats.snapshot()
        for reason in ("malformed", "wrong_schema", "wrong_version", "not_finite", "wrong_type", "too_large"):
            assert reasons.get(reason, 0) >= 1, reasons
        assert session.rejected() == reasons


def test_replayed_and_out_of_order_samples_are_dropped(workers, port, fleet):
    with Session(loopback(port, fleet=fleet), "test") as session:
        sub = session.subscribe(session.keys.agent("r1", "state"), AgentState)
        proc = workers.start("link_worker.py", "replay", 0, port, fleet)
        wait_ready(proc)
        proc.wait(20)
        assert sub.stats.accepted == 1
        assert sub.stats.snapshot() == {"replayed": 2}


def test_peer_with_live_callback_subscribers_exits_within_2s(workers, port, fleet):
    with Session(loopback(port, fleet=fleet), "test") as session:
        pub = session.publisher(session.keys.agent("r1", "state"), AgentState)
        proc = workers.start("link_worker.py", "listen", 0, port, fleet, 1.0)
        wait_ready(proc)
        started = time.monotonic()
        while proc.poll() is None and time.monotonic() - started < 10:
            pub.publish(SAMPLES[("agent", "state")])  # keep its callbacks busy while it exits
            time.sleep(0.01)
        assert proc.returncode == 0
        assert time.monotonic() - started < 1.0 + 2.0


def test_session_close_is_quick_and_idempotent(port, fleet):
    session = Session(loopback(port, fleet=fleet), "test")
    session.subscribe(session.keys.everything(), AgentState, lambda r: None)
    session.membership()
    started = time.monotonic()
    session.close()
    session.close()
    assert time.monotonic() - started < 2.0
    with pytest.raises(RuntimeError):
        session.subscribe(session.keys.everything(), AgentState)


def test_link_config_precedence_and_validation(tmp_path):
    zfile = tmp_path / "z.json5"
    zfile.write_text('{ mode: "client" }')
    env = {"SWARM_ZENOH_CONFIG": str(zfile), "SWARM_MODE": "client", "SWARM_CONNECT": "tcp/127.0.0.1:1,tcp/127.0.0.1:2"}
    config = LinkConfig.from_env(env=env)
    assert config.mode == "client" and config.connect == ("tcp/127.0.0.1:1", "tcp/127.0.0.1:2")
    assert config.with_overrides(mode="peer", connect=None).mode == "peer"  # flags beat env
    with pytest.raises(LinkConfigError, match="mode"):
        LinkConfig(mode="satellite")
    with pytest.raises(LinkConfigError, match="fleet"):
        LinkConfig(fleet="a/b")
    with pytest.raises(LinkConfigError, match="not found"):
        LinkConfig(config_file=tmp_path / "missing.json5")


def test_a_lossless_session_sends_even_state_samples_reliably_and_blocking(port, fleet):
    """Lockstep links are lossless: best-effort states were lost in a 64-robot hosted mesh
    even with publishers that block, and each lost state stalled a tick by the whole wait."""
    for lossless in (False, True):
        config = lockstep_link(loopback(port, fleet=fleet)) if lossless else loopback(port, fleet=fleet)
        with Session(config, "test") as session:
            state = session.publisher(session.keys.agent("r1", "state"), AgentState, STATE)
            cell = session.cell_publisher("r2", "state", AgentState, STATE)
            command = session.publisher(session.keys.robot("r1", "cmd"), Command, COMMAND)
            for pub in (state, cell):
                assert pub._options["reliability"] == (
                    zenoh.Reliability.RELIABLE if lossless else zenoh.Reliability.BEST_EFFORT)
                assert pub._options["congestion_control"] == (
                    zenoh.CongestionControl.BLOCK if lossless else zenoh.CongestionControl.DROP)
            assert command._options["reliability"] == zenoh.Reliability.RELIABLE


def test_a_hosted_session_runs_callbacks_on_zenoh_threads_not_a_thread_per_subscription(workers, port, fleet):
    """A host of agents declares hundreds of subscriptions: with ``callback_threads`` off
    (swarmlink.config.hosted_link) they add no Python thread each, and samples still arrive."""
    for threads in (True, False):
        config = loopback(port, fleet=fleet) if threads else hosted_link(loopback(port, fleet=fleet))
        assert config.callback_threads is threads
        with Session(config, "test") as session:
            heard: dict[str, str] = {}

            def on_state(received, heard=heard):
                heard[received.key] = threading.current_thread().name

            before = threading.active_count()
            subs = [session.subscribe(session.keys.agent(f"r{i}", "state"), AgentState, on_state)
                    for i in range(1, 21)]
            worker = workers.start("link_worker.py", "stream", 0, port, fleet, "r1", 3)
            wait_ready(worker)
            assert subs[0].wait_for(lambda latest: len(latest) > 0, 10.0)
            deadline = time.monotonic() + 5.0
            while not heard and time.monotonic() < deadline:
                time.sleep(0.05)
            assert list(heard) == [session.keys.agent("r1", "state")]
            name = heard[session.keys.agent("r1", "state")]
            if threads:  # zenoh-python's default: a Python thread per subscription
                assert "pyo3-closure" in name
                assert threading.active_count() - before >= 20
            else:  # Zenoh's own network thread, seen from Python as a foreign ("dummy") thread
                assert "pyo3-closure" not in name and name.startswith("Dummy")
                assert threading.active_count() - before < 5
            worker.wait(10)
