"""One entry point from a SCENARIO argument to a checked Scenario.

``spec`` is, in this order of precedence:

1. a path to a TOML file (anything ending in ``.toml`` or containing a path separator);
2. the name of a built-in family (:data:`deploy.families.FAMILIES`), built from ``params``;
3. the stem of a file shipped in ``deploy/scenarios/`` (e.g. ``paper-scenario-1``), found
   through :mod:`importlib.resources` so it works from an installed package.

The same ``spec``, ``params`` and ``seed`` always give an identical Scenario.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

from deploy.families import FAMILIES, Param, build_family
from deploy.scenario import Scenario
from deploy.scenario_file import ScenarioError, load_scenario_file, parse_scenario_text

__all__ = ["load_scenario", "list_scenarios", "shipped_scenarios", "ScenarioInfo"]

log = logging.getLogger(__name__)

_SHIPPED_PACKAGE = "deploy"
_SHIPPED_DIR = "scenarios"


@dataclass(frozen=True)
class ScenarioInfo:
    """One entry of :func:`list_scenarios`: ``kind`` is "family" or "file"."""

    name: str
    kind: str
    description: str
    params: tuple[Param, ...] = ()


def _shipped_dir():
    return resources.files(_SHIPPED_PACKAGE).joinpath(_SHIPPED_DIR)


def shipped_scenarios() -> dict[str, Any]:
    """Stem -> resource (Traversable) of every ``*.toml`` shipped in ``deploy/scenarios/``."""
    folder = _shipped_dir()
    if not folder.is_dir():
        return {}
    found = {
        entry.name[: -len(".toml")]: entry
        for entry in folder.iterdir()
        if entry.name.endswith(".toml") and entry.is_file()
    }
    return dict(sorted(found.items()))


def _looks_like_path(spec: str) -> bool:
    return spec.endswith(".toml") or os.sep in spec or (os.altsep is not None and os.altsep in spec)


def load_scenario(spec: str, params: dict[str, str] | None = None, seed: int | None = None) -> Scenario:
    """Resolve ``spec`` (file path, family name or shipped stem) into a checked Scenario.

    ``params`` (``-p key=value`` strings) apply to families only. ``seed`` sets the
    scenario seed; for files it overrides the file's ``seed`` and so re-draws every
    random obstacle field that does not pin its own. Raises ScenarioError.
    """
    if seed is not None and (not isinstance(seed, int) or isinstance(seed, bool) or seed < 0):
        raise ScenarioError(f"seed must be a non-negative integer, got {seed!r}", source=spec)
    if _looks_like_path(spec):
        _no_params(spec, params)
        if not Path(spec).is_file():
            raise ScenarioError("no such scenario file", source=spec)
        return load_scenario_file(spec, seed=seed)
    if spec in FAMILIES:
        return build_family(spec, params, seed)
    shipped = shipped_scenarios()
    if spec in shipped:
        _no_params(spec, params)
        resource = shipped[spec]
        text = resource.read_text(encoding="utf-8")
        return parse_scenario_text(text, str(resource), seed=seed)
    raise ScenarioError(
        f"unknown scenario {spec!r}: not a .toml file, a family ({', '.join(FAMILIES)})"
        f" or a shipped scenario ({', '.join(shipped) or 'none'})"
    )


def _no_params(spec: str, params: dict[str, str] | None) -> None:
    if params:
        raise ScenarioError(
            f"parameters ({', '.join(params)}) apply only to built-in families"
            f" ({', '.join(FAMILIES)}); {spec!r} is a scenario file",
            source=spec,
        )


def list_scenarios() -> list[ScenarioInfo]:
    """Every family (with its parameters) and every shipped file (with its description)."""
    out = [ScenarioInfo(f.name, "family", f.summary, f.params) for f in FAMILIES.values()]
    for stem, resource in shipped_scenarios().items():
        try:
            description = parse_scenario_text(resource.read_text(encoding="utf-8"), str(resource)).description
        except ScenarioError as err:  # listed anyway, so a broken file is visible
            log.warning("shipped scenario %s does not load: %s", stem, err)
            description = f"(does not load: {err.reason})"
        out.append(ScenarioInfo(stem, "file", description))
    return out


def scenario_args(spec: str, params: dict | None = None, seed: int | None = None) -> tuple[str, ...]:
    """The ``SCENARIO [-p KEY=VALUE]... [--seed N]`` arguments that make another process
    load the identical scenario (``swarm sim``/``swarm agent`` take them)."""
    args = [spec]
    for key, value in (params or {}).items():
        args += ["-p", f"{key}={value}"]
    if seed is not None:
        args += ["--seed", str(seed)]
    return tuple(args)
