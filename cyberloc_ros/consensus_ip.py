"""Integer programs of the consensus stage, solved with PuLP and its bundled CBC.

:func:`solve_paper_ip` is the report's program, Eqs. (1)-(3): binary edges e_{k,i,j}
between consecutive frames, exactly one edge per consecutive pair, flow conservation at
every inner node. :func:`solve_skip_ip` adds skip edges k -> l (2 <= l - k): binary node
variables x_{k,i} (one per frame) and pair variables y_{k,i,l,j} in [0, 1] linearising
x_{k,i} x_{l,j} by transportation constraints (sum_j y = x_{k,i}, sum_i y = x_{l,j}), which
force y to the product for one-hot x. All segments go into one model (independent blocks);
single-frame segments take the candidate with most inliers, as in the DP.
"""
from __future__ import annotations

import time

import numpy as np
import pulp
from pulp.apis import coin_api

from cyberloc_ros.consensus_chain import (
    ChainProblem,
    ChainSolution,
    ConsensusError,
    best_single,
    chain_segments,
    segment_scores,
)

__all__ = ["solve_paper_ip", "solve_skip_ip"]


def _expr(terms: list[tuple[pulp.LpVariable, float]]) -> pulp.LpAffineExpression:
    return pulp.LpAffineExpression(terms)


def _cbc(threads: int, time_limit_s: float | None) -> pulp.LpSolver:
    """CBC as a command: PuLP's bundled binary if present, else `cbc` on PATH."""
    kw = {"msg": False, "threads": threads, "timeLimit": time_limit_s, "gapRel": 0.0}
    # COIN_CMD pointed at the bundled binary is PULP_CBC_CMD without its PuLP-4 deprecation warning.
    bundled_path = getattr(coin_api, "pulp_cbc_path", None)
    if bundled_path is not None:
        bundled = pulp.COIN_CMD(path=bundled_path, **kw)
        if bundled.available():
            return bundled
    solver = pulp.COIN_CMD(**kw)
    if not solver.available():
        raise ConsensusError("no CBC binary: PuLP's bundled CBC is missing and `cbc` is not on PATH; "
                             "install pulp with its CBC or use solver='dp'")
    return solver


def _solve(model: pulp.LpProblem, threads: int, time_limit_s: float | None,
           timings: dict[str, float] | None) -> None:
    solver = _cbc(threads, time_limit_s)
    t0 = time.perf_counter()
    try:
        model.solve(solver)
    except pulp.PulpSolverError as exc:
        raise ConsensusError(f"CBC failed on the consensus program {model.name!r}: {exc}") from exc
    if timings is not None:
        timings["solve_s"] = time.perf_counter() - t0       # MPS write + CBC process + read back
    if model.status != pulp.LpStatusOptimal or model.sol_status != pulp.LpSolutionOptimal:
        raise ConsensusError(f"CBC did not prove optimality ({pulp.LpStatus[model.status]}, "
                             f"solution status {model.sol_status}); raise ip_time_limit_s or use solver='dp'")


def _finish(problem: ChainProblem, choice: np.ndarray, objective: float,
            segs: tuple[tuple[int, int], ...]) -> ChainSolution:
    seg_scores = segment_scores(problem, choice, segs)
    score = float(sum(seg_scores))
    if abs(score + objective) > 1e-6 * max(1.0, abs(score)):
        raise ConsensusError(f"IP objective {-objective} disagrees with its selection's score {score}")
    return ChainSolution(choice=choice, score=score, segments=segs, segment_scores=seg_scores)


def solve_paper_ip(problem: ChainProblem, *, threads: int = 1, time_limit_s: float | None = None,
                   timings: dict[str, float] | None = None) -> ChainSolution:
    """The report's integer program, Eqs. (1)-(3), per segment (minimise -sum e S)."""
    if problem.skip_scores:
        raise ConsensusError("solve_paper_ip handles consecutive edges only; use solve_skip_ip for skip edges")
    t_start = time.perf_counter()
    segs = chain_segments(problem)
    choice = np.full(problem.num_frames, -1, dtype=np.int64)
    model = pulp.LpProblem("consensus_paper", pulp.LpMinimize)
    objective: list[tuple[pulp.LpVariable, float]] = []
    edges: dict[int, list[tuple[int, int, pulp.LpVariable]]] = {}
    for a, b in segs:
        if b - a == 1:
            choice[a] = best_single(problem, a)
            continue
        for k in range(a, b - 1):
            vi, vj = np.flatnonzero(problem.valid[k]), np.flatnonzero(problem.valid[k + 1])
            edges[k] = [(int(i), int(j), model.add_variable(f"e_{k}_{i}_{j}", cat=pulp.LpBinary))
                        for i in vi for j in vj]
            objective += [(e, -float(problem.scores[k][i, j])) for i, j, e in edges[k]]
            model.addConstraint(_expr([(e, 1.0) for _, _, e in edges[k]]) == 1, f"one_edge_{k}")     # Eq. (2)
        for m in range(a + 1, b - 1):
            for j in np.flatnonzero(problem.valid[m]):
                into = [(e, 1.0) for _, jj, e in edges[m - 1] if jj == j]
                out = [(e, -1.0) for ii, _, e in edges[m] if ii == j]
                model.addConstraint(_expr(into + out) == 0, f"flow_{m}_{j}")                          # Eq. (3)
    if not edges:
        return _finish(problem, choice, 0.0, segs)
    model.setObjective(_expr(objective))                                                               # Eq. (1)
    if timings is not None:
        timings["build_s"] = time.perf_counter() - t_start
    _solve(model, threads, time_limit_s, timings)
    for k, ek in edges.items():
        chosen = [(i, j) for i, j, e in ek if e.varValue is not None and e.varValue > 0.5]
        if len(chosen) != 1 or (choice[k] >= 0 and choice[k] != chosen[0][0]):
            raise ConsensusError(f"IP solution is not a path at frame {k}: edges {chosen}, node {choice[k]}")
        choice[k], choice[k + 1] = chosen[0]
    return _finish(problem, choice, float(pulp.value(model.objective) or 0.0), segs)


def solve_skip_ip(problem: ChainProblem, *, threads: int = 1, time_limit_s: float | None = None,
                  timings: dict[str, float] | None = None) -> ChainSolution:
    """Consensus with consecutive and skip edges as a binary program with linearised pair variables."""
    t_start = time.perf_counter()
    segs = chain_segments(problem)
    choice = np.full(problem.num_frames, -1, dtype=np.int64)
    model = pulp.LpProblem("consensus_skip", pulp.LpMinimize)
    objective: list[tuple[pulp.LpVariable, float]] = []
    x: dict[tuple[int, int], pulp.LpVariable] = {}
    pairs = [(k, k + 1, s) for k, s in enumerate(problem.scores)] + [(k, l, s) for (k, l), s in
                                                                       problem.skip_scores.items()]
    linked = [(k, l, s) for k, l, s in pairs if problem.valid[k].any() and problem.valid[l].any()]
    in_ip = np.zeros(problem.num_frames, dtype=bool)
    for a, b in segs:
        if sum(problem.valid[k].any() for k in range(a, b)) == 1:
            choice[a] = best_single(problem, a)
            continue
        for k in range(a, b):
            vk = np.flatnonzero(problem.valid[k])
            if not len(vk):
                continue
            in_ip[k] = True
            for i in vk:
                x[(k, int(i))] = model.add_variable(f"x_{k}_{i}", cat=pulp.LpBinary)
            model.addConstraint(_expr([(x[(k, int(i))], 1.0) for i in vk]) == 1, f"one_node_{k}")
    for k, l, s in linked:
        if not in_ip[k]:
            continue
        vi, vj = np.flatnonzero(problem.valid[k]), np.flatnonzero(problem.valid[l])
        y = {(int(i), int(j)): model.add_variable(f"y_{k}_{i}_{l}_{j}", lowBound=0.0, upBound=1.0)
             for i in vi for j in vj}
        objective += [(v, -float(s[i, j])) for (i, j), v in y.items()]
        for i in vi:
            model.addConstraint(_expr([(y[(int(i), int(j))], 1.0) for j in vj] + [(x[(k, int(i))], -1.0)]) == 0,
                                f"row_{k}_{i}_{l}")
        for j in vj:
            model.addConstraint(_expr([(y[(int(i), int(j))], 1.0) for i in vi] + [(x[(l, int(j))], -1.0)]) == 0,
                                f"col_{k}_{l}_{j}")
    if not x:
        return _finish(problem, choice, 0.0, segs)
    model.setObjective(_expr(objective))
    if timings is not None:
        timings["build_s"] = time.perf_counter() - t_start
    _solve(model, threads, time_limit_s, timings)
    chosen: dict[int, list[int]] = {int(k): [] for k in np.flatnonzero(in_ip)}
    for (k, i), v in x.items():
        if v.varValue is not None and v.varValue > 0.5:
            chosen[k].append(i)
    for k, picked in chosen.items():
        if len(picked) != 1:
            raise ConsensusError(f"IP solution picks {len(picked)} candidates at frame {k}")
        choice[k] = picked[0]
    return _finish(problem, choice, float(pulp.value(model.objective) or 0.0), segs)
