"""Access control for a fleet: who may publish what, by TLS certificate common name.

Builds Zenoh 1.x ``access_control`` configuration (rules, subjects, policies) for one fleet,
to be used together with mutual TLS (``deploy/profiles/tls-mutual.json5``), so that every
link's remote peer is known by the common name (CN) of its certificate:

- ``agent-<id>`` may publish ``robots/<id>/cmd`` and its own ``agents/<id>/**``, nothing else;
- the simulator (``sim``) may publish every robot's ``state``/``scan`` and ``world/*``; a
  hardware driver (``driver-<id>``) only its own robot's ``state``/``scan``;
- tools (dashboard, recorder, the launcher) only subscribe;
- every fleet member may subscribe, query, reply, declare liveliness tokens, and receive
  every sample; a certificate with any other CN may do nothing at all (default deny).

Zenoh applies the rules on each node to the messages crossing each of its links
(``ingress``: what a remote peer sends us; ``egress``: what we send it). Publishing rights
are ingress rules, so every node must load the same configuration: in peer-to-peer mode a
sample travels one hop, from its publisher straight to each subscriber, and the receiver
checks the publisher's CN. Routers forward other peers' samples under their own CN: list
them in ``router_cns`` (trusted to forward everything) and give the routers the file too,
so they check the publisher on the first hop.

Known limits: ``reply`` (answers to history/late-joiner queries) is allowed to every member
on every key, so an authenticated member could answer a late joiner's query with forged
data; the envelope's publisher name is not authenticated (ACL is the authentication).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from swarmlink.config import check_name
from swarmlink.keys import Keys

PUBLISH = ("put",)
RECEIVE = ("put", "delete")
DECLARE = (
    "declare_subscriber",
    "declare_queryable",
    "query",
    "reply",
    "liveliness_token",
    "declare_liveliness_subscriber",
    "liveliness_query",
)
# Chunks starting with "@" are verbatim in Zenoh key expressions: "**" never matches them,
# and zenoh-ext's advanced publishers/subscribers (late-joiner caches) live under "@adv".
_ADV = "**/@adv/**"


@dataclass(frozen=True)
class FleetIdentities:
    """The certificate common names of a fleet's processes.

    ``agent_cn`` / ``driver_cn``: templates with ``{robot}``. ``sim_cn``: the simulator's
    CN (None: hardware drivers only). ``tool_cns``: subscribe-only processes.
    ``router_cns``: Zenoh routers, trusted to forward every sample.
    """

    fleet: str
    robots: tuple[str, ...]
    sim_cn: str | None = "sim"
    agent_cn: str = "agent-{robot}"
    driver_cn: str = "driver-{robot}"
    tool_cns: tuple[str, ...] = ("dash", "recorder", "launch")
    router_cns: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        check_name("fleet", self.fleet)
        for rid in self.robots:
            check_name("id", rid)

    def agent(self, robot_id: str) -> str:
        return self.agent_cn.format(robot=robot_id)

    def driver(self, robot_id: str) -> str:
        return self.driver_cn.format(robot=robot_id)

    def members(self) -> list[str]:
        """Every CN of the fleet, in a stable order."""
        names = [self.agent(r) for r in self.robots] + [self.driver(r) for r in self.robots]
        names += ([self.sim_cn] if self.sim_cn else []) + list(self.tool_cns) + list(self.router_cns)
        return list(dict.fromkeys(names))


def _rule(rule_id: str, messages: tuple[str, ...], flows: list[str], key_exprs: list[str]) -> dict:
    return {"id": rule_id, "permission": "allow", "flows": flows, "messages": list(messages), "key_exprs": key_exprs}


def _with_adv(keys: list[str]) -> list[str]:
    return keys + [f"{k.rstrip('*').rstrip('/')}/{_ADV}" if k.endswith("/**") else f"{k}/@adv/**" for k in keys]


def acl_config(ids: FleetIdentities) -> dict:
    """The ``access_control`` object (plain JSON types) for ``ids``."""
    keys = Keys(ids.fleet)
    everything = _with_adv([keys.everything()])
    rules = [
        _rule("fleet-declare", DECLARE, ["ingress", "egress"], everything),
        _rule("fleet-receive", RECEIVE, ["egress"], everything),
    ]
    subjects = [{"id": "fleet-members", "cert_common_names": ids.members()}]
    policies = [{"id": "fleet-members", "rules": ["fleet-declare", "fleet-receive"], "subjects": ["fleet-members"]}]

    def grant(cn: str, key_exprs: list[str]) -> None:
        rule_id = f"publish-{cn}"
        rules.append(_rule(rule_id, PUBLISH, ["ingress"], _with_adv(key_exprs)))
        subjects.append({"id": cn, "cert_common_names": [cn]})
        policies.append({"id": rule_id, "rules": [rule_id], "subjects": [cn]})

    for rid in ids.robots:
        grant(ids.agent(rid), [keys.robot(rid, "cmd"), f"{keys.prefix}/agents/{rid}/**"])
        grant(ids.driver(rid), [keys.robot(rid, "state"), keys.robot(rid, "scan")])
    if ids.sim_cn:
        grant(ids.sim_cn, [keys.all_robots("state"), keys.all_robots("scan"), f"{keys.prefix}/world/*"])
    for cn in ids.router_cns:
        grant(cn, [keys.everything()])
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


def acl_profile_text(ids: FleetIdentities, base: Path) -> str:
    """A whole Zenoh json5 profile: the ``base`` profile (e.g. tls-mutual.json5) with the
    fleet's ``access_control`` added as its last top-level entry."""
    text = base.read_text().rstrip()
    if not text.endswith("}"):
        raise ValueError(f"{base}: expected a json5 object ending in '}}'")
    block = json.dumps(acl_config(ids), indent=2).replace("\n", "\n  ")
    header = (
        f"// Access control for fleet {ids.fleet!r} ({', '.join(ids.robots)}), generated by swarmlink.security;\n"
        "// regenerate rather than edit. Needs mutual TLS: peers are known by their certificate's\n"
        f"// common name, one certificate per process: {', '.join(ids.members())}.\n"
        "// Point the *_certificate / *_private_key paths below at that process's own pair.\n"
    )
    return header + text[:-1].rstrip() + f"\n  access_control: {block},\n}}\n"


def write_acl_profile(ids: FleetIdentities, path: Path, base: Path) -> Path:
    """Write ``acl_profile_text`` to ``path``; returns ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(acl_profile_text(ids, base))
    return path
