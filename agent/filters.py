"""The safety filters by name: the one registry every caller takes the names from.

``sapie`` (the learned SAPIE-CBF, :mod:`agent.sapie`), ``analytic`` (the braking-distance
CBF, :mod:`agent.safety`), ``nominal`` (no filter; it only monitors h), and the peers
users compare with: ``orca`` (ORCA through RVO2, :mod:`agent.orca`) and ``cbf-qp`` (the
classical pairwise CBF-QP, :mod:`agent.cbf_qp`). The order is the order reports list
them in.
"""

from __future__ import annotations

from typing import Callable

from agent.cbf_qp import CbfQpFilter
from agent.config import ControllerConfig
from agent.safety import AnalyticFilter, NominalFilter, SafetyFilter


def _sapie(config: ControllerConfig) -> SafetyFilter:
    from agent.sapie.runtime import SapieFilter  # onnxruntime: loaded only when used

    return SapieFilter(config)


def _orca(config: ControllerConfig) -> SafetyFilter:
    from agent.orca import OrcaFilter  # pyrvo: loaded only when used

    return OrcaFilter(config)


FILTERS: dict[str, Callable[[ControllerConfig], SafetyFilter]] = {
    "sapie": _sapie,
    "analytic": AnalyticFilter,
    "nominal": NominalFilter,
    "orca": _orca,
    "cbf-qp": CbfQpFilter,
}
FILTER_NAMES: tuple[str, ...] = tuple(FILTERS)


def make_filter(name: str, config: ControllerConfig) -> SafetyFilter:
    """The filter called ``name``, built for ``config``."""
    try:
        build = FILTERS[name]
    except KeyError:
        raise ValueError(f"unknown safety filter {name!r}; valid: {', '.join(FILTER_NAMES)}") from None
    return build(config)
