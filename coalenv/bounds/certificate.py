"""The certificate a bound may be asked to keep: the budgeted switching rule and its argument.

`certificate_allows` is the shield's rule (`coalenv.switching.budget_allows`) for
scalars and arrays; `certificate_budget` reads `best_schedule`'s ``certificate``
argument.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from ..errors import ConfigError, ConfigTypeError
from ..switching import budget_allows, budget_allows_batch

#: Named certificates of `best_schedule`: ``"paper"`` is the budget 0 (``r_new <= r_current``).
CERTIFICATES = ("paper",)


def certificate_allows(r_now, r_new, spent, budget, r0):
    """Whether the certificate allows switching from ``r_now`` to ``r_new``, and the budget spent after.

    The budgeted certificate: a decision may raise the certificate value ``r``
    (`coalenv.switching.SwitchingRule.costs`: the worst case over the ellipsoid's box,
    or the ellipsoid, plus ``κ c |Λ|``) as long as the total of the increases over the
    episode stays within ``budget · r0``; once the budget is spent, the strict rule
    ``r_new <= r_now`` holds. ``budget = 0`` is the paper's rule; ``budget = inf``
    allows every certified topology.

    Parameters
    ----------
    r_now :
        ``r`` of the topology active at the decision (the env's current topology).
    r_new :
        ``r`` of the requested topology at the same decision (a number or an array);
        ``inf`` (a dropped topology) is never allowed.
    spent :
        Total of the increases of ``r`` allowed so far in the episode (0 at the start).
    budget :
        ``B >= 0`` (``math.inf`` allowed).
    r0 :
        ``r(0)``: ``r`` of the topology active at the episode's first decision (every
        link on), evaluated at that decision; ``>= 0``.

    Returns
    -------
    (allowed, spent_after) :
        ``allowed`` when ``r_new <= r_now``, or when ``spent + (r_new - r_now) <= budget · r0``;
        ``spent_after = spent + max(0, r_new - r_now)`` when allowed, else ``spent``.
        Decreases of ``r`` do not refund the budget. Scalars give a bool and a float.
    """
    b = _nonneg_number("budget", budget)
    r0v = _nonneg_number("r0", r0)
    if not math.isfinite(r0v):
        raise ConfigError(f"r0: expected a finite value >= 0 but found {r0!r}")
    if np.ndim(r_now) == 0 and np.ndim(r_new) == 0 and np.ndim(spent) == 0:
        return budget_allows(float(r_now), float(r_new), float(spent), b, r0v)  # the shield's rule itself
    cap = math.inf if math.isinf(b) else b * r0v
    return budget_allows_batch(np.asarray(r_now, float), r_new, spent, cap)


def _nonneg_number(name: str, v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)):
        raise ConfigTypeError(f"{name}: expected a number but found {v!r}")
    f = float(v)
    if not f >= 0:  # NaN too
        raise ConfigError(f"{name}: expected a value >= 0 but found {v!r}")
    return f


def certificate_budget(certificate: Any) -> float | None:
    """The budget ``B`` of a certificate argument: None (free), ``"paper"`` (0.0) or a number ``B >= 0``."""
    if certificate is None:
        return None
    if isinstance(certificate, str):
        if certificate not in CERTIFICATES:
            raise ConfigError(
                f"certificate: expected None, one of {CERTIFICATES} or a budget >= 0 but found {certificate!r}"
            )
        return 0.0
    if isinstance(certificate, bool) or not isinstance(certificate, (int, float, np.integer, np.floating)):
        raise ConfigTypeError(
            f"certificate: expected None, one of {CERTIFICATES} or a budget >= 0 but found {certificate!r}"
        )
    return _nonneg_number("certificate", certificate)


__all__ = ["CERTIFICATES", "certificate_allows", "certificate_budget"]
