"""The shared Levenberg-Marquardt loop on small dense problems with known minima."""
from __future__ import annotations

import numpy as np

from cyberloc_ros.least_squares import levenberg_marquardt


def _rosenbrock(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Residuals r(x) (0.5 |r|^2 is Rosenbrock's function, minimum at (1, 1)) and their Jacobian."""
    r = np.array([10.0 * (x[1] - x[0] ** 2), 1.0 - x[0]])
    j = np.array([[-20.0 * x[0], 10.0], [-1.0, 0.0]])
    return r, j


def _cost(x: np.ndarray) -> float:
    r, _ = _rosenbrock(x)
    return 0.5 * float(r @ r)


def _dense_solve(max_iterations: int, counter: list[int] | None = None):
    def linearize(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        r, j = _rosenbrock(x)
        return j.T @ j, j.T @ r

    def try_step(x: np.ndarray, normal: tuple[np.ndarray, np.ndarray], lam: float):
        if counter is not None:
            counter[0] += 1
        h, g = normal
        step = np.linalg.solve(h + lam * np.diag(np.diag(h)), -g)
        return x + step, _cost(x + step), step

    x0 = np.array([-1.2, 1.0])
    return levenberg_marquardt(x0, _cost(x0), linearize=linearize, try_step=try_step,
                               converged=lambda decrease, cost, step: float(np.abs(step).max()) < 1e-12,
                               max_iterations=max_iterations, initial_lambda=1e-3, max_tries=20)


def test_levenberg_marquardt_reaches_the_rosenbrock_minimum_from_the_classic_start():
    result = _dense_solve(max_iterations=200)
    np.testing.assert_allclose(result.estimate, [1.0, 1.0], atol=1e-8)
    assert result.cost < 1e-16 and result.iterations < 200


def test_every_accepted_step_lowers_the_cost_and_the_budget_caps_the_iterations():
    costs = [_cost(np.array([-1.2, 1.0]))]
    for n in range(1, 6):
        result = _dense_solve(max_iterations=n)
        assert result.iterations == n
        costs.append(result.cost)
    assert all(b < a for a, b in zip(costs, costs[1:]))


def test_a_step_that_never_lowers_the_cost_ends_the_solve_after_max_tries_with_the_start_unchanged():
    tries = [0]

    def try_step(x: float, linear: None, lam: float) -> tuple[float, float, None]:
        tries[0] += 1
        return x + 1.0, float("nan") if tries[0] % 2 else 5.0, None

    result = levenberg_marquardt(0.0, 1.0, linearize=lambda x: None, try_step=try_step,
                                 converged=lambda d, c, s: False, max_iterations=10, initial_lambda=1e-4, max_tries=7)
    assert (result.estimate, result.cost, result.iterations, tries[0]) == (0.0, 1.0, 1, 7)


def test_an_equal_cost_is_accepted_only_when_asked_and_the_damping_limit_stops_the_search():
    lams: list[float] = []

    def try_step(x: float, linear: None, lam: float) -> tuple[float, float, None]:
        lams.append(lam)
        return x + 1.0, 1.0, None

    kept = levenberg_marquardt(0.0, 1.0, linearize=lambda x: None, try_step=try_step, converged=lambda d, c, s: True,
                               max_iterations=5, initial_lambda=1e-5, max_lambda=1e-2)
    assert kept.estimate == 0.0 and len(lams) == 3          # 1e-5, 1e-4, 1e-3: then lam reaches the limit
    moved = levenberg_marquardt(0.0, 1.0, linearize=lambda x: None, try_step=try_step, converged=lambda d, c, s: True,
                                max_iterations=5, initial_lambda=1e-5, max_lambda=1e-2, accept_equal=True)
    assert moved.estimate == 1.0 and moved.iterations == 1
