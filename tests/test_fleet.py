"""Fleet files, the cascade, the command lines they give, the Zenoh profiles (each opened
by zenoh through swarmlink), mutual TLS between separate processes, and the systemd units."""

from __future__ import annotations

import json
import shutil
import subprocess
import threading
import time
from pathlib import Path

import pytest

from conftest import TESTS, free_port
from deploy.command_line import parse_set_items
from deploy.fleet import (
    FleetError,
    agent_command,
    agent_config,
    describe,
    driver_command,
    env_file_text,
    link_config,
    link_env,
    load_fleet,
    parse_fleet_text,
    profile_path,
    profiles,
    resolve,
    resolve_all,
    sim_command,
)
from swarmlink import LinkConfig, LinkConfigError, Session
from swarmlink.config import file_mode
from swarmlink.messages import AgentState

REPO = TESTS.parent
FLEETS = REPO / "deploy" / "fleets"
SYSTEMD = REPO / "deploy" / "systemd"
PROFILES = ("loopback", "lan-peer", "routed-client", "router", "tls-mutual")

BASE = """\
version = 1
fleet = "lab"
scenario = "circle-swap"
params = { robots = 3, radius = 2 }
[sim]
host = "sim-pc"
link = { listen = ["tcp/10.0.0.1:7447"] }
"""


def fleet_of(text: str, tmp_path: Path, name: str = "fleet.toml"):
    path = tmp_path / name
    path.write_text(text)
    return load_fleet(path)


def error_of(text: str, tmp_path: Path) -> FleetError:
    with pytest.raises(FleetError) as info:
        fleet_of(text, tmp_path)
    return info.value


# ------------------------------------------------------------------ fleet files


def test_shipped_fleets_load_and_describe_every_process():
    for path in sorted(FLEETS.glob("*.toml")):
        fleet = load_fleet(path)
        lines = describe(fleet)
        hardware = [d for d in resolve_all(fleet).values() if not d.simulated]
        # a simulated fleet: the simulator and the agents; a hardware one: a driver beside each agent
        assert len(lines) == (len(hardware) if hardware else 1) + len(fleet.scenario.robots), path
        # every process joins the fleet: by its flags, or (the ros2 driver) from the file
        assert all(f"--fleet {fleet.name}" in line or f"--fleet-file {path}" in line for line in lines)


def test_lab_example_cascade_robot_over_type_over_all():
    fleet = load_fleet(FLEETS / "lab-two-hosts.toml")
    r3, r4 = resolve(fleet, "r3"), resolve(fleet, "r4")
    assert (r3.host, r3.controller, r4.controller) == ("lab-b", "sapie", "analytic")  # robot > all
    assert r4.controller_overrides == {"v_max": 0.6, "horizon": 15}  # type and robot merge
    assert r4.connect == ("tcp/10.0.0.10:7447",)  # from [all]
    assert r4.listen == ("tcp/10.0.0.11:7449",)  # from [robots.r4]
    assert r4.config_file == profile_path("lan-peer")
    cmd = agent_command(fleet, "r4")
    assert cmd[:8] == ["swarm", "agent", "circle-swap", "-p", "robots=4", "-p", "radius=3", "--seed"]
    assert ["--set", "horizon=15"] == cmd[cmd.index("--set"):cmd.index("--set") + 2]
    assert cmd[-2:] == ["--fleet", "lab"]


def test_cascade_precedence_and_defaults(tmp_path):
    cfg = tmp_path / "custom.json5"
    cfg.write_text('{ mode: "client" }')
    fleet = fleet_of(BASE + """
[all]
host = "all-host"
controller = "nominal"
link = { profile = "lan-peer", connect = ["tcp/10.0.0.1:7447"], multicast = false }
[all.controller_overrides]
v_max = 0.5
horizon = 14
[types.xg]
controller = "analytic"
deadlock_resolution = false
[types.xg.controller_overrides]
v_max = 0.7
[robots.r2]
host = "robot-2"
link = { connect = ["tcp/10.0.0.9:7447"], config = "custom.json5" }
[robots.r2.controller_overrides]
horizon = 16
""", tmp_path)
    r1, r2 = resolve(fleet, "r1"), resolve(fleet, "r2")
    assert (r1.host, r1.controller, r1.deadlock_resolution) == ("all-host", "analytic", False)
    assert r1.controller_overrides == {"v_max": 0.7, "horizon": 14}
    assert r1.multicast is False and r1.profile == "lan-peer" and r1.mode == "peer"
    assert r2.host == "robot-2" and r2.controller_overrides == {"v_max": 0.7, "horizon": 16}
    assert r2.connect == ("tcp/10.0.0.9:7447",)  # lists replace, never append
    assert r2.config_file == cfg.resolve() and r2.profile is None
    assert r2.mode == "client"  # an unset mode is the config file's, not LinkConfig's default
    assert r2.multicast is False  # still from [all]
    defaults = resolve(fleet_of(BASE, tmp_path, "bare.toml"), "r3")
    assert (defaults.host, defaults.driver, defaults.controller, defaults.mode) == (
        "localhost", "simhost", "analytic", "peer")
    assert defaults.connect == () and defaults.config_file is None and defaults.multicast is None


def test_agent_command_parses_and_matches_link_config(tmp_path, monkeypatch):
    from swarm.cli import build_parser, link_config_from

    for var in ("SWARM_ZENOH_CONFIG", "SWARM_MODE", "SWARM_CONNECT", "SWARM_LISTEN", "SWARM_FLEET",
                "SWARM_MULTICAST"):
        monkeypatch.delenv(var, raising=False)
    fleet = fleet_of(BASE.replace("[sim]", "lockstep = true\n[sim]") + """
[all]
link = { profile = "loopback", connect = ["tcp/127.0.0.1:7447", "tcp/127.0.0.1:7448"], multicast = false }
[robots.r1]
deadlock_resolution = false
link = { listen = ["tcp/127.0.0.1:7449"] }
""", tmp_path)
    for rid in fleet.scenario.robot_ids:
        cmd = agent_command(fleet, rid)
        args = build_parser().parse_args(cmd[1:])
        assert args.verb == "agent" and args.robot == [rid] and args.lockstep
        assert args.no_deadlock_resolution == (rid == "r1")
        assert link_config_from(args) == link_config(fleet, rid)
        assert LinkConfig.from_env(env=link_env(fleet, rid)) == link_config(fleet, rid)
    sim = build_parser().parse_args(sim_command(fleet, results=tmp_path / "out.json")[1:])
    assert sim.verb == "sim" and sim.lockstep and sim.listen == ["tcp/10.0.0.1:7447"]


def test_agent_config_applies_the_cascade(tmp_path):
    fleet = fleet_of(BASE + """
[all]
controller = "nominal"
[robots.r2]
deadlock_resolution = false
[robots.r2.controller_overrides]
v_max = 0.4
""", tmp_path)
    config = agent_config(fleet, "r2")
    assert config.robot_id == "r2" and config.link.fleet == "lab" and not config.lockstep
    assert config.controller.safety_filter == "nominal"
    assert config.controller.v_max == 0.4 and config.controller.deadlock_resolution is False
    assert agent_config(fleet, "r1").controller.deadlock_resolution is True


def test_env_file_is_what_systemd_reads(tmp_path):
    fleet = load_fleet(FLEETS / "lab-two-hosts.toml")
    text = env_file_text(fleet, "r3")
    values = dict(line.split("=", 1) for line in text.splitlines() if line and not line.startswith("#"))
    assert values["SWARM_FLEET"] == "lab" and values["SWARM_LISTEN"] == "tcp/10.0.0.11:7448"
    assert values["SWARM_AGENT_ARGS"] == "'--controller sapie --set v_max=0.6'"
    assert values["SWARM_SCENARIO_ARGS"] == "'circle-swap -p robots=4 -p radius=3 --seed 0'"


def test_sim_table_turns_the_simulated_drivers_protective_stop_on(tmp_path):
    assert "--protective-stop" not in sim_command(fleet_of(BASE, tmp_path))
    on = fleet_of(BASE.replace('[sim]\n', '[sim]\nprotective_stop = true\n'), tmp_path, "on.toml")
    assert on.sim.protective_stop and "--protective-stop" in sim_command(on)
    assert "protective_stop: expected" in str(error_of(BASE.replace('[sim]\n', '[sim]\nprotective_stop = 1\n'),
                                                       tmp_path)).replace("'", "")


def test_hardware_fleet_runs_drivers_not_the_simulator(tmp_path):
    fleet = fleet_of("""
version = 1
fleet = "field"
scenario = "circle-swap"
params = { robots = 2 }
[drivers.xg-hw]
command = ["xg-driver", "--robot", "{robot}", "--sdk-port", "8082"]
[all]
driver = "xg-hw"
[robots.r1]
host = "xg-01"
[robots.r2]
host = "xg-02"
""", tmp_path)
    assert driver_command(fleet, "r2") == ["xg-driver", "--robot", "r2", "--sdk-port", "8082"]
    assert [d.host for d in resolve_all(fleet).values()] == ["xg-01", "xg-02"]
    with pytest.raises(FleetError, match="no simulator"):
        sim_command(fleet)
    assert describe(fleet)[0] == "xg-01: xg-driver --robot r1 --sdk-port 8082"


def test_scenario_file_path_is_relative_to_the_fleet_file(tmp_path):
    shutil.copy(REPO / "deploy" / "scenarios" / "paper-scenario-1.toml", tmp_path / "s1.toml")
    fleet = fleet_of(BASE.replace('"circle-swap"', '"s1.toml"').replace("params = { robots = 3, radius = 2 }\n", ""),
                     tmp_path)
    assert fleet.scenario_ref.args() == (str((tmp_path / "s1.toml").resolve()),)
    assert len(fleet.scenario.robots) >= 2


@pytest.mark.parametrize("text, line, field, words", [
    (BASE + "[all]\nhots = \"x\"\n", 9, "all.hots", "did you mean 'host'"),
    (BASE + "[robots.r2]\nhost = \"a\"\nlink = { mode = \"peers\" }\n", 10, "robots.r2.link.mode", "unknown mode 'peers'"),
    (BASE + "[robots.r9]\nhost = \"a\"\n", 8, "robots.r9", "no robot 'r9'"),
    (BASE + "[all]\ndriver = \"xg-hw\"\n", 9, "all.driver", "unknown driver 'xg-hw'"),
    (BASE + "[robots.r1]\ndriver = \"xg-hw\"\n[drivers.xg-hw]\ncommand = [\"d\"]\n", 9, "robots.r1.driver",
     "either all simulated or all hardware"),
    (BASE + "[types.xg-blue]\nhost = \"a\"\n", 8, "types.xg-blue", "no robot of type"),
    (BASE + "[all.controller_overrides]\nv_maxx = 1.0\n", 9, "all.controller_overrides.v_maxx", "unknown controller key"),
    (BASE + "[all.controller_overrides]\nsafety_filter = \"sapie\"\n", 9, "all.controller_overrides.safety_filter",
     "'controller' one level up"),
    (BASE + "[all.controller_overrides]\ndeadlock_resolution = false\n", 9,
     "all.controller_overrides.deadlock_resolution", "'deadlock_resolution' one level up"),
    (BASE + "[all]\ncontroller = \"mpc\"\n", 9, "all.controller", "unknown controller 'mpc'"),
    (BASE + "[all]\nlink = { profile = \"lan\" }\n", 9, "all.link.profile", "unknown profile 'lan'"),
    (BASE + "[all]\nlink = { connect = [\"10.0.0.1:7447\"] }\n", 9, "all.link.connect[0]", "bad endpoint"),
    (BASE + "[all]\nlink = { config = \"missing.json5\" }\n", 9, "all.link.config", "not found"),
    (BASE.replace('fleet = "lab"', 'fleet = "lab one"'), 2, "fleet", "invalid fleet"),
    (BASE.replace("version = 1", "version = 2"), 1, "version", "unsupported fleet format version 2"),
    (BASE.replace("version = 1\n", ""), 1, "version", "missing required key 'version'"),
    (BASE.replace("radius = 2", "radius = -2"), 3, "scenario", "cannot load the scenario"),
    (BASE.replace('[sim]\nhost = "sim-pc"\nlink = { listen = ["tcp/10.0.0.1:7447"] }\n', ""), 1, "sim",
     "no [sim] table"),
])
def test_errors_name_file_line_and_field(tmp_path, text, line, field, words):
    err = error_of(text, tmp_path)
    assert (err.line, err.field) == (line, field), str(err)
    assert words in str(err)
    assert str(err).startswith(f"{tmp_path / 'fleet.toml'}:{line}: {field}: ")


def test_syntax_error_names_the_line(tmp_path):
    err = error_of(BASE + "[all\nhost = 1\n", tmp_path)
    assert err.line == 8 and "TOML syntax error" in str(err)


def test_resolve_unknown_robot_is_a_clear_error():
    fleet = parse_fleet_text(BASE, "inline.toml")
    with pytest.raises(FleetError, match=r"no robot 'r7' .*robots: r1, r2, r3"):
        resolve(fleet, "r7")


# ------------------------------------------------------------------ profiles


def make_pki(folder: Path) -> dict[str, Path]:
    """Throw-away PKI with openssl: a CA, a node certificate for 127.0.0.1/localhost, a
    client certificate from the same CA and one from a rogue CA (P-256 keys, PKCS#8)."""
    if shutil.which("openssl") is None:
        pytest.skip("openssl not installed: cannot make test certificates")

    def run(*args: str) -> None:
        subprocess.run(["openssl", *args], cwd=folder, check=True, capture_output=True, timeout=30)

    def key(name: str) -> None:
        run("genpkey", "-algorithm", "EC", "-pkeyopt", "ec_paramgen_curve:P-256", "-out", f"{name}.key")

    (folder / "ca.ext").write_text("basicConstraints=critical,CA:TRUE\nkeyUsage=critical,keyCertSign,cRLSign\n")
    (folder / "leaf.ext").write_text(
        "basicConstraints=critical,CA:FALSE\nkeyUsage=critical,digitalSignature\n"
        "extendedKeyUsage=serverAuth,clientAuth\nsubjectAltName=IP:127.0.0.1,DNS:localhost\n"
    )
    for ca in ("ca", "rogue-ca"):
        key(ca)
        run("req", "-new", "-key", f"{ca}.key", "-subj", f"/CN=swarm test {ca}", "-out", f"{ca}.csr")
        run("x509", "-req", "-in", f"{ca}.csr", "-signkey", f"{ca}.key", "-days", "2",
            "-extfile", "ca.ext", "-out", f"{ca}.pem")
    for leaf, ca in (("node", "ca"), ("client", "ca"), ("rogue", "rogue-ca")):
        key(leaf)
        run("req", "-new", "-key", f"{leaf}.key", "-subj", f"/CN={leaf}", "-out", f"{leaf}.csr")
        run("x509", "-req", "-in", f"{leaf}.csr", "-CA", f"{ca}.pem", "-CAkey", f"{ca}.key", "-CAcreateserial",
            "-days", "2", "-extfile", "leaf.ext", "-out", f"{leaf}.pem")
    return {p.stem + p.suffix: p for p in folder.iterdir()}


def tls_profile(pki: dict[str, Path], cert: str | None, base: Path | None = None, mtls: bool = True,
                listen: bool = True) -> Path:
    """A copy of the json5 profile ``base`` (default tls-mutual.json5, which the ACL profiles
    are built on) in the PKI's folder, pointing at the test files instead of /etc/swarm/tls:
    ``cert``'s pair (None: no certificate), mutual TLS on or off, and without ``listen`` no
    listening endpoint (a dialer must not bind the profile's port)."""
    base = Path(base or profile_path("tls-mutual"))
    text = base.read_text()

    def sub(old: str, new: str) -> None:
        nonlocal text
        assert old in text, f"{base.name} lacks {old!r}"
        text = text.replace(old, new)

    sub(json.dumps("/etc/swarm/tls/ca.pem"), json.dumps(str(pki["ca.pem"])))
    for suffix in ("pem", "key"):
        sub(json.dumps(f"/etc/swarm/tls/node.{suffix}"), json.dumps(str(pki[f"{cert}.{suffix}"])) if cert else "null")
    sub("enable_mtls: true", f"enable_mtls: {json.dumps(mtls)}")
    if not listen:
        sub('listen: { endpoints: ["tls/0.0.0.0:7447"] }', "listen: { endpoints: [] }")
    name = f"{base.stem}-{cert or 'nocert'}{'' if mtls else '-nomtls'}{'' if listen else '-dial'}.json5"
    path = pki["ca.pem"].parent / name
    path.write_text(text)
    return path


def test_every_profile_is_shipped_and_parses():
    assert set(PROFILES) <= set(profiles())
    text = profile_path("tls-mutual").read_text()
    assert "/etc/swarm/tls/" in text and "enable_mtls: true" in text
    assert not list((REPO / "deploy").rglob("*.key")) and not list((REPO / "deploy").rglob("*.pem"))


def test_profile_mode_is_what_zenoh_reads(tmp_path):
    expected = {"loopback": "peer", "lan-peer": "peer", "routed-client": "client", "router": "router",
                "tls-mutual": "peer", "acl-lab": "peer"}
    assert {name: file_mode(profile_path(name)) for name in expected} == expected
    cases = {
        "{}": "peer",  # Zenoh's default
        '// mode: "router"\n{ /* mode: "client" */ routing: { peer: { mode: "linkstate" } } }': "peer",
        '{ "mode": "client" }': "client",
        "{ mode: 'router', }": "router",
    }
    for number, (text, mode) in enumerate(cases.items()):
        path = tmp_path / f"case{number}.json5"
        path.write_text(text)
        assert file_mode(path) == mode, text
    broken = tmp_path / "broken.json5"
    broken.write_text('{ mode: "peers" }')
    with pytest.raises(LinkConfigError, match="broken.json5"):
        file_mode(broken)


def _exchange(pub_session: Session, sub_session: Session, timeout_s: float = 5.0) -> int:
    """Publish AgentState from one session until the other has one (bounded); samples seen."""
    got = threading.Event()
    sub_session.subscribe(sub_session.keys.agent("r1", "state"), AgentState, lambda r: got.set())
    pub = pub_session.publisher(pub_session.keys.agent("r1", "state"), AgentState)
    deadline = time.monotonic() + timeout_s
    while not got.is_set() and time.monotonic() < deadline:
        pub.publish(AgentState("r1", 0.0, (0.0, 0.0, 0.0, 0.0), (0.0, 0.0)))
        got.wait(0.05)
    return got.is_set()


@pytest.mark.integration
@pytest.mark.parametrize("name", ["loopback", "lan-peer"])
def test_peer_profiles_open_and_exchange(name, fleet):
    port = free_port()
    first = LinkConfig(config_file=profile_path(name), listen=(f"tcp/127.0.0.1:{port}",), fleet=fleet)
    second = LinkConfig(config_file=profile_path(name), listen=("tcp/127.0.0.1:0",),
                        connect=(f"tcp/127.0.0.1:{port}",), fleet=fleet)
    with Session(first, "a") as a, Session(second, "b") as b:
        assert _exchange(a, b)


@pytest.mark.integration
def test_router_and_routed_clients_exchange_through_the_router(fleet):
    port = free_port()
    router = LinkConfig(mode="router", config_file=profile_path("router"), listen=(f"tcp/127.0.0.1:{port}",),
                        fleet=fleet)
    client = LinkConfig(mode="client", config_file=profile_path("routed-client"),
                        connect=(f"tcp/127.0.0.1:{port}",), fleet=fleet)
    with Session(router, "router"), Session(client, "c1") as c1, Session(client, "c2") as c2:
        assert _exchange(c1, c2)


@pytest.mark.integration
def test_tls_mutual_profile_opens_in_process(tmp_path, fleet):
    pki = make_pki(tmp_path)
    port = free_port()
    listener = LinkConfig(config_file=tls_profile(pki, "node"), listen=(f"tls/127.0.0.1:{port}",), fleet=fleet)
    dialer = LinkConfig(config_file=tls_profile(pki, "client", listen=False), connect=(f"tls/localhost:{port}",),
                        fleet=fleet)
    with Session(listener, "a") as a, Session(dialer, "b") as b:
        assert _exchange(b, a)


def _start_peer(workers, role: str, seconds: float, link: dict, *args: str):
    proc = workers.start("profile_peer.py", role, seconds, json.dumps(link), *args)
    line = proc.stdout.readline().strip()
    assert line == "ready", f"{role} {args}: {line!r} {proc.stderr.read() if proc.poll() is not None else ''}"
    return proc


@pytest.mark.integration
def test_mtls_peer_accepts_only_certificates_from_its_ca(tmp_path, fleet, workers):
    """Three separate TLS publishers dial one mTLS listener: without a client certificate,
    with one from a rogue CA, and with one signed by the fleet CA. Only the last gets through."""
    pki = make_pki(tmp_path)
    port = free_port()
    listener = _start_peer(workers, "count", 6.0, {
        "config_file": str(tls_profile(pki, "node")), "listen": [f"tls/127.0.0.1:{port}"], "fleet": fleet})
    dial = {"connect": [f"tls/localhost:{port}"], "fleet": fleet}
    publishers = [
        _start_peer(workers, "publish", 4.0, {**dial, "config_file": str(tls_profile(pki, cert, mtls=mtls,
                                                                                      listen=False))}, name)
        for name, cert, mtls in (("nocert", None, False), ("rogue", "rogue", True), ("good", "client", True))
    ]
    out, err = listener.communicate(timeout=20)
    counts = json.loads(out.strip().splitlines()[-1])
    for proc in publishers:
        sent = json.loads(proc.communicate(timeout=20)[0].strip().splitlines()[-1])["sent"]
        assert sent > 20
    assert counts.get("good", 0) > 10, (counts, err[-2000:])
    assert counts.get("nocert", 0) == 0 and counts.get("rogue", 0) == 0, counts


# ------------------------------------------------------------------ systemd units


def test_systemd_units_verify(tmp_path):
    units = {p.name: p.read_text() for p in SYSTEMD.iterdir()}
    assert set(units) == {"swarm-agent@.service", "swarm-sim.service", "swarm-router.service"}
    agent = units["swarm-agent@.service"]
    assert "EnvironmentFile=/etc/swarm/agent-%i.env" in agent and "--robot %i" in agent
    assert "Restart=on-failure" in agent and "swarm agent" in agent
    if shutil.which("systemd-analyze") is None:
        pytest.skip("systemd-analyze not installed: unit syntax not verified")
    (tmp_path / "swarm-agent@r1.service").write_text(agent)
    for name in ("swarm-sim.service", "swarm-router.service"):
        (tmp_path / name).write_text(units[name])
    for unit in tmp_path.iterdir():
        result = subprocess.run(["systemd-analyze", "verify", str(unit)], capture_output=True, text=True, timeout=60)
        assert result.returncode == 0 and not result.stderr.strip(), (unit.name, result.stderr)


def test_set_items_read_back_as_the_fleet_overrides(tmp_path):
    fleet = fleet_of(BASE + """
[all.controller_overrides]
v_max = 0.55
horizon = 14
solver = "ipopt"
""", tmp_path)
    cmd = agent_command(fleet, "r1")
    items = [cmd[k + 1] for k, arg in enumerate(cmd) if arg == "--set"]
    assert items == ["horizon=14", "solver=ipopt", "v_max=0.55"]
    assert parse_set_items(items) == resolve(fleet, "r1").controller_overrides
    with pytest.raises(ValueError, match="KEY=VALUE"):
        parse_set_items(["v_max"])
