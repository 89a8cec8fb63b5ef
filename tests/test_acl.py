"""Access control over mutual TLS: only agent i may command robot i, only the robot's
driver may publish its state. Throw-away certificates from openssl (tests/test_fleet.py's
PKI plus leaves with the fleet's common names); separate processes on loopback."""

from __future__ import annotations

import json
import subprocess
import time
from pathlib import Path

import pytest

from conftest import free_port
from deploy.fleet import profile_path
from swarmlink import STATE, LinkConfig, Session
from swarmlink.messages import AgentState, RobotState
from swarmlink.security import FleetIdentities, acl_config, acl_profile_text, write_acl_profile
from test_fleet import make_pki, tls_profile

def sign_leaf(pki: dict[str, Path], name: str, cn: str) -> None:
    """A certificate with common name ``cn`` signed by the fleet CA of ``make_pki``."""
    folder = pki["ca.pem"].parent

    def run(*args: str) -> None:
        subprocess.run(["openssl", *args], cwd=folder, check=True, capture_output=True, timeout=30)

    run("genpkey", "-algorithm", "EC", "-pkeyopt", "ec_paramgen_curve:P-256", "-out", f"{name}.key")
    run("req", "-new", "-key", f"{name}.key", "-subj", f"/CN={cn}", "-out", f"{name}.csr")
    run("x509", "-req", "-in", f"{name}.csr", "-CA", "ca.pem", "-CAkey", "ca.key", "-CAcreateserial",
        "-days", "2", "-extfile", "leaf.ext", "-out", f"{name}.pem")
    pki[f"{name}.pem"], pki[f"{name}.key"] = folder / f"{name}.pem", folder / f"{name}.key"


@pytest.fixture
def pki(tmp_path):
    folder = tmp_path / "pki"
    folder.mkdir()
    pki = make_pki(folder)
    for cn in ("sim", "agent-r1", "agent-r2", "intruder"):
        sign_leaf(pki, cn, cn)
    return pki


# ------------------------------------------------------------------ the configuration


def _rule_keys(config: dict, rule_id: str) -> list[str]:
    return next(r["key_exprs"] for r in config["rules"] if r["id"] == rule_id)


def test_each_identity_may_publish_only_its_own_keys():
    ids = FleetIdentities("lab", ("r1", "r2"))
    config = acl_config(ids)
    assert config["enabled"] and config["default_permission"] == "deny"
    agent = _rule_keys(config, "publish-agent-r1")
    assert "swarm/lab/robots/r1/cmd" in agent and "swarm/lab/agents/r1/**" in agent
    assert not any("r2" in k or "state" in k.split("/")[-1] for k in agent if "robots" in k)
    assert set(_rule_keys(config, "publish-driver-r2")) >= {"swarm/lab/robots/r2/state", "swarm/lab/robots/r2/scan"}
    sim = _rule_keys(config, "publish-sim")
    assert "swarm/lab/robots/*/state" in sim and not any(k.endswith("/cmd") for k in sim)
    # publishing rights are ingress only: everyone receives every sample (egress)
    publish = [r for r in config["rules"] if r["id"].startswith("publish-")]
    assert all(r["flows"] == ["ingress"] and r["messages"] == ["put"] for r in publish)
    members = next(s for s in config["subjects"] if s["id"] == "fleet-members")["cert_common_names"]
    assert {"agent-r1", "agent-r2", "sim", "driver-r1", "dash"} <= set(members) and "intruder" not in members
    # every rule a policy names exists, every subject too
    rule_ids, subject_ids = {r["id"] for r in config["rules"]}, {s["id"] for s in config["subjects"]}
    for policy in config["policies"]:
        assert set(policy["rules"]) <= rule_ids and set(policy["subjects"]) <= subject_ids


def test_shipped_acl_profile_is_the_generators_output():
    shipped = profile_path("acl-lab")
    expected = acl_profile_text(FleetIdentities("lab", ("r1", "r2", "r3", "r4")), profile_path("tls-mutual"))
    assert shipped.read_text() == expected, "regenerate deploy/profiles/acl-lab.json5 with swarmlink.security"


@pytest.mark.integration
def test_shipped_acl_profile_opens_in_zenoh(pki, fleet):
    """Zenoh itself parses the generated json5 and accepts its access_control section."""
    link = LinkConfig(config_file=tls_profile(pki, "sim", base=profile_path("acl-lab")),
                      listen=(f"tls/127.0.0.1:{free_port()}",), fleet=fleet)
    with Session(link, "sim") as session:
        assert not session.closed


# ------------------------------------------------------------------ enforcement


def fleet_profile(fleet: str, folder: Path) -> Path:
    """The mutual-TLS profile plus the ACL of a two-robot fleet, as a json5 file."""
    return write_acl_profile(FleetIdentities(fleet, ("r1", "r2")), folder / "acl.json5", profile_path("tls-mutual"))


def _start(workers, role: str, name: str, seconds: float, link: dict, robot: str):
    proc = workers.start("reliability_peer.py", role, name, seconds, json.dumps(link), robot)
    line = proc.stdout.readline().strip()
    assert line == "ready", f"{name}: {line!r} {proc.stderr.read() if proc.poll() is not None else ''}"
    return proc


@pytest.mark.integration
@pytest.mark.slow
def test_only_the_robots_own_agent_commands_it(pki, tmp_path, fleet, workers):
    """The driver's node (CN sim) loads the fleet ACL. agent-r1 commands r1 (delivered);
    agent-r2, authenticated by the fleet CA, commands r1 (dropped by the ACL) and r2
    (delivered: it is connected and allowed there); a peer with a certificate whose CN is
    not in the fleet, one without a certificate and one from a rogue CA get nothing through."""
    profile = fleet_profile(fleet, tmp_path)
    port = free_port()
    counter = _start(workers, "count-cmd", "driver", 7.0, {
        "config_file": str(tls_profile(pki, "sim", base=profile)), "listen": [f"tls/127.0.0.1:{port}"],
        "fleet": fleet}, "r1")
    dial = {"connect": [f"tls/localhost:{port}"], "fleet": fleet}
    senders = [
        _start(workers, "command", name, 4.0, {
            **dial, "config_file": str(tls_profile(pki, cert, base=profile, mtls=cert is not None, listen=False))},
            robot)
        for name, cert, robot in (
            ("agent-r1", "agent-r1", "r1"),
            ("rogue", "agent-r2", "r1"),
            ("agent-r2", "agent-r2", "r2"),
            ("intruder", "intruder", "r1"),
            ("nocert", None, "r1"),
            ("rogueca", "rogue", "r1"),
        )
    ]
    sent = {}
    for proc in senders:
        out = proc.communicate(timeout=30)[0]
        sent[len(sent)] = json.loads(out.strip().splitlines()[-1])["sent"]
    out, err = counter.communicate(timeout=30)
    counts = json.loads(out.strip().splitlines()[-1])
    assert all(n > 40 for n in sent.values()), sent
    assert counts.get("agent-r1>r1", 0) > 40, (counts, err[-2000:])
    assert counts.get("agent-r2>r2", 0) > 40, counts  # the same certificate, on its own robot's key
    denied = {k: v for k, v in counts.items() if k.split(">")[0] in ("rogue", "intruder", "nocert", "rogueca")}
    assert denied == {}, counts


@pytest.mark.integration
def test_only_the_driver_publishes_robot_state(pki, tmp_path, fleet):
    """agent-r1 forging robots/r2/state is dropped at the receiver; the sim's state of the
    same robot arrives, and an agent's own agents/<id>/state still reaches late joiners
    (history queries and replies pass the ACL)."""
    profile = fleet_profile(fleet, tmp_path)
    port = free_port()
    listen = LinkConfig(config_file=tls_profile(pki, "agent-r2", base=profile), listen=(f"tls/127.0.0.1:{port}",),
                        fleet=fleet)
    dial_sim = LinkConfig(config_file=tls_profile(pki, "sim", base=profile, listen=False),
                          connect=(f"tls/localhost:{port}",), fleet=fleet)
    dial_agent = LinkConfig(config_file=tls_profile(pki, "agent-r1", base=profile, listen=False),
                            connect=(f"tls/localhost:{port}",), fleet=fleet)
    with Session(listen, "agent-r2") as receiver, Session(dial_sim, "sim") as sim, \
            Session(dial_agent, "agent-r1") as forger:
        keys = receiver.keys
        own = forger.publisher(keys.agent("r1", "state"), AgentState, STATE)
        own.publish(AgentState("r1", 0.0, (0.0, 0.0, 0.0, 0.0), (0.0, 0.0)))
        sources: list[str] = []
        states = receiver.subscribe(keys.robot("r2", "state"), RobotState, lambda r: sources.append(r.header.source))
        time.sleep(1.0)
        late = receiver.subscribe(keys.all_agents("state"), AgentState, history=True)
        assert late.wait_for(lambda latest: len(latest) == 1, 5.0), "late joiner never got agent-r1's state"
        forged = forger.publisher(keys.robot("r2", "state"), RobotState, STATE)
        real = sim.publisher(keys.robot("r2", "state"), RobotState, STATE)
        for _ in range(40):
            forged.publish(_robot_state("r2", 9.0))
            real.publish(_robot_state("r2", 1.0))
            time.sleep(0.02)
        assert states.wait_for(lambda latest: len(latest) == 1, 3.0)
        time.sleep(0.3)
        got = states.latest()
        assert got.header.source == "sim" and got.message.position[0] == 1.0
        assert len(sources) > 20 and set(sources) == {"sim"}, sources[:5]


def _robot_state(robot_id: str, x: float) -> RobotState:
    return RobotState(robot_id, 0.0, "stand", 0, (x, 0.0, 0.3), (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0),
                      (0.0, 0.0, 0.0), 0.0)
