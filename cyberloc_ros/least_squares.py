"""One Levenberg-Marquardt loop for every nonlinear least-squares solve of the refinement.

The loop owns the schedule: linearise at the current estimate, try damped steps with a growing
damping until one does not raise the cost, shrink the damping after a success, stop on the
caller's convergence test, a failed search or the iteration budget. What a step is (a dense
normal-equation solve, a gtsam factor graph with damping priors) stays with the caller, behind
``linearize`` and ``try_step``, so both the batch pose graph and the pose-only solver run the
same accept/reject rule.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Generic, TypeVar

__all__ = ["LMResult", "levenberg_marquardt"]

X = TypeVar("X")   # the estimate (a gtsam.Values, a gtsam.Pose3, ...)
L = TypeVar("L")   # what `linearize` returns and `try_step` consumes
S = TypeVar("S")   # what `try_step` reports about its step (for the convergence test)

MIN_LAMBDA = 1e-12  # the damping never shrinks below this after a success


@dataclass(frozen=True)
class LMResult(Generic[X]):
    """The final estimate, its cost and the number of linearisations (outer iterations)."""

    estimate: X
    cost: float
    iterations: int


def levenberg_marquardt(estimate: X, cost: float, *, linearize: Callable[[X], L],
                        try_step: Callable[[X, L, float], tuple[X, float, S]],
                        converged: Callable[[float, float, S], bool], max_iterations: int,
                        initial_lambda: float, max_lambda: float = math.inf, max_tries: int | None = None,
                        accept_equal: bool = False) -> LMResult[X]:
    """Minimise a cost from `estimate` (whose cost is `cost`) by Levenberg-Marquardt.

    Per outer iteration: ``linearize(estimate)`` once, then ``try_step(estimate, linear, lam)``
    returns (candidate, its cost, step info) for damping ``lam``. A finite candidate cost below
    the current one (or equal, with `accept_equal`) is accepted and ``lam`` divided by 10
    (not below ``MIN_LAMBDA``); otherwise ``lam`` is multiplied by 10 and the step retried,
    while ``lam < max_lambda`` and at most `max_tries` times. No accepted step ends the solve,
    as does ``converged(decrease, new_cost, step_info)`` after an accepted one.
    """
    lam = initial_lambda
    iterations = 0
    while iterations < max_iterations:
        iterations += 1
        linear = linearize(estimate)
        accepted = False
        tries = 0
        while lam < max_lambda and (max_tries is None or tries < max_tries):
            tries += 1
            candidate, new_cost, info = try_step(estimate, linear, lam)
            if math.isfinite(new_cost) and (new_cost <= cost if accept_equal else new_cost < cost):
                accepted = True
                lam = max(lam / 10.0, MIN_LAMBDA)
                break
            lam *= 10.0
        if not accepted:
            break
        decrease = cost - new_cost
        estimate, cost = candidate, new_cost
        if converged(decrease, cost, info):
            break
    return LMResult(estimate=estimate, cost=cost, iterations=iterations)
