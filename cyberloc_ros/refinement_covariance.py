"""Calibrated pose covariances of the refinement: variance components and the estimator's sandwich.

The marginals of the M-step graph are the covariance of the poses only if its noise models
were the true measurement noise. They are not: the sigmas are design choices (a prior sigma
for every global pose, the 2D-3D and 2D-2D terms normalised to "pose-prior equivalents" per
frame by sqrt(N / lambda)), so the raw marginals are several times too large or too small
depending on the data. Here the noise level of each *group* of terms (global-pose priors,
2D-3D reprojection, odometry, 2D-2D Sampson) is estimated from the residuals at the solution,
and the covariance of the estimator that was actually run is propagated:

* whitened Jacobians ``A`` at the solution; design information ``H = sum_g H_g``,
  ``Sigma = H^-1``, whitened residuals ``r``, ``Omega_g = |r_g|^2``;
* if group g's true noise is ``s_g^2`` times its design noise, then
  ``E[Omega_g] = sum_h s_h^2 c_gh`` with
  ``c_gh = [g == h] (n_g - 2 tr(Sigma H_g)) + tr(Sigma H_g Sigma H_h)``
  (``n_g`` rows in g), a linear system for the variance factors ``s_h^2`` (MINQUE with the
  design weights as the prior guess; Foerstner's variance-component estimation);
* the estimator ``x = Sigma A^T W z`` then has covariance
  ``Sigma (sum_g s_g^2 H_g) Sigma`` (the sandwich form: the weights the solver used need not
  be optimal for the estimated noise).

Linear factors from marginalised frames (the fixed-lag window) enter ``H`` as a fixed group
(``s = 1``). Long sequences are processed in overlapping windows: each core window of frames is
solved with `margin` frames on either side (their information is included, their own
covariances come from their own window), which changes the marginals by far less than their
precision once the margin spans a few seconds of odometry.
"""
from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import gtsam
import numpy as np
import scipy.linalg
import scipy.sparse

from cyberloc_ros.camera import PinholeCamera
from cyberloc_ros.refinement_factors import reprojection_residuals

__all__ = ["CovarianceError", "GROUPS", "MapErrorShare", "VarianceComponents", "calibrated_covariances",
           "evidence_covariance", "point_keys"]

GROUPS = ("global_pose", "reprojection_2d3d", "odometry", "sampson_2d2d")
FIXED_GROUP = "marginalised"
_DIM = 6
_MIN_ROWS = 12                     # a group with fewer residuals keeps its design noise (s = 1)
_FACTOR_RANGE = (1e-4, 1e4)        # variance factors outside this are clipped (degenerate data)
# A frame's 2D-3D inliers and its global pose P_k are the same PnP evidence. Their error is
# dominated by the map's misalignment around that frame, common to all its points, which the
# within-frame reprojection residuals cannot reveal; so the 2D-3D term keeps its design weight
# relative to the prior (lambda_1) and both are scaled by the factor the priors' residuals give.
TIED = {"reprojection_2d3d": "global_pose"}


_MIN_SHARED = 30                   # shared map points before the map-error share is trusted (else 0)
_MIN_EVIDENCE = 10                 # 2D-3D inliers for a frame's own evidence covariance


class CovarianceError(RuntimeError):
    """The covariance of the refined poses could not be computed."""


@dataclass(frozen=True)
class VarianceComponents:
    """Per group: estimated variance factor s_g^2 (1 = design noise correct), residual rows, Omega_g."""

    factors: dict[str, float] = field(default_factory=dict)
    rows: dict[str, int] = field(default_factory=dict)
    omega: dict[str, float] = field(default_factory=dict)
    method: str = "minque"

    def as_stats(self) -> dict[str, float]:
        """Flat float dict for RefinedPoses.stats."""
        return {f"variance_factor_{g}": float(v) for g, v in self.factors.items()}


@dataclass
class _Linear:
    group: str
    frames: tuple[int, ...]
    info: np.ndarray        # (6m, 6m) whitened information of the factor over `frames`
    omega: float            # squared whitened residual norm at the solution
    rows: int


def _linearize(groups: Mapping[str, Sequence[gtsam.NonlinearFactor]], values: gtsam.Values,
               frame_of_key: Mapping[int, int]) -> list[_Linear]:
    out = []
    for g, factors in groups.items():
        for f in factors:
            lf = f.linearize(values)
            frames = tuple(frame_of_key[k] for k in lf.keys())
            if g == FIXED_GROUP:
                out.append(_Linear(g, frames, np.asarray(lf.information(), dtype=np.float64), 0.0, 0))
                continue
            # Noise-model factors linearise to whitened Jacobians: information A^T A, residual |b|^2.
            a, b = lf.jacobian()
            out.append(_Linear(g, frames, a.T @ a, float(b @ b), int(b.shape[0])))
    return out


class _Blocks:
    """The window's terms as arrays (by arity), to assemble any subset's information quickly."""

    def __init__(self, terms: Sequence[_Linear], col: Mapping[int, int], n: int) -> None:
        self.n = n
        self.parts = []
        by_arity: dict[int, list[int]] = {}
        for i, t in enumerate(terms):
            by_arity.setdefault(len(t.frames), []).append(i)
        for m, members in by_arity.items():
            d = _DIM * m
            base = np.array([[col[fr] * _DIM for fr in terms[i].frames] for i in members], dtype=np.int64)
            idx = (base[:, :, None] + np.arange(_DIM)).reshape(len(members), d)
            lin = (idx[:, :, None] * n + idx[:, None, :]).reshape(len(members), d * d)
            info = np.stack([terms[i].info for i in members]).reshape(len(members), d * d)
            self.parts.append((np.array(members), lin, info))

    def matrix(self, mask: np.ndarray) -> scipy.sparse.csr_matrix:
        """Sparse information of the terms selected by the boolean `mask` (over all terms)."""
        lins, data = [], []
        for members, lin, info in self.parts:
            sel = mask[members]
            lins.append(lin[sel].ravel())
            data.append(info[sel].ravel())
        lin = np.concatenate(lins) if lins else np.zeros(0, np.int64)
        vals = np.concatenate(data) if data else np.zeros(0)
        return scipy.sparse.csr_matrix((vals, (lin // self.n, lin % self.n)), shape=(self.n, self.n))


def _windows(count: int, window: int, margin: int) -> list[tuple[range, range]]:
    """(core, extended) position ranges covering `count` sorted frames."""
    if count <= window + 2 * margin:
        return [(range(count), range(count))]
    return [(range(a, min(a + window, count)), range(max(0, a - margin), min(a + window + margin, count)))
            for a in range(0, count, window)]


def _inverse(h: scipy.sparse.csr_matrix, what: str) -> np.ndarray:
    dense = h.toarray()
    try:
        c = scipy.linalg.cho_factor(dense, lower=True, check_finite=False)
    except np.linalg.LinAlgError as err:
        raise CovarianceError(f"the information matrix of {what} is singular ({err}): a frame is constrained "
                              "by 2D-2D matches only; give it odometry or a global pose") from err
    return scipy.linalg.cho_solve(c, np.eye(dense.shape[0]), check_finite=False)


def _window_system(inside: Sequence[_Linear], own: np.ndarray, ext: list[int], groups: list[str]
                   ) -> tuple[np.ndarray, dict[str, np.ndarray], np.ndarray, dict[str, tuple[float, float]]]:
    """Sigma of the extended window, H_h Sigma per group, and the core's contributions to c and Omega."""
    n = len(ext) * _DIM
    blocks = _Blocks(inside, {fr: i for i, fr in enumerate(ext)}, n)
    label = np.array([t.group for t in inside])
    all_groups = groups + [FIXED_GROUP]
    h_group = {g: blocks.matrix(label == g) for g in all_groups}
    sigma = _inverse(sum(h_group.values(), scipy.sparse.csr_matrix((n, n))), f"frames {ext[0]}..{ext[-1]}")
    x_all = {g: np.asarray(h_group[g] @ sigma) for g in all_groups}      # H_h Sigma
    c = np.zeros((len(groups), len(all_groups)))
    sums = {}
    rows_of = np.array([t.rows for t in inside], dtype=np.float64)
    omega_of = np.array([t.omega for t in inside])
    for i, g in enumerate(groups):
        mine = (label == g) & own
        x_own = x_all[g] if own.all() else np.asarray(blocks.matrix(mine) @ sigma)      # H_g^own Sigma
        for j, h in enumerate(all_groups):
            c[i, j] = float(np.einsum("ij,ji->", x_own, x_all[h]))
        rows = float(rows_of[mine].sum())
        c[i, i] += rows - 2.0 * float(np.trace(x_own))
        sums[g] = (rows, float(omega_of[mine].sum()))
    return sigma, x_all, c, sums


def calibrated_covariances(groups: Mapping[str, Sequence[gtsam.NonlinearFactor]], values: gtsam.Values,
                           key_of_frame: Mapping[int, int], wanted: Sequence[int] | None = None, *,
                           estimate: bool = True, window: int = 60, margin: int = 20,
                           ) -> tuple[dict[int, np.ndarray], VarianceComponents]:
    """Covariances (gtsam order [rot, trans], body frame) of `wanted` frames with estimated group noise levels.

    `groups` maps names of :data:`GROUPS` (and ``"marginalised"`` for fixed linear factors)
    to the factors of the solved graph; `key_of_frame` maps frame index -> gtsam key of its
    Pose3 in `values`. With ``estimate=False`` all variance factors are 1 (the design marginals).
    """
    unknown = set(groups) - set(GROUPS) - {FIXED_GROUP}
    if unknown:
        raise CovarianceError(f"unknown factor groups {sorted(unknown)}; use {GROUPS} or {FIXED_GROUP!r}")
    frame_of_key = {k: fr for fr, k in key_of_frame.items()}
    frames = sorted(key_of_frame)
    pos = {fr: i for i, fr in enumerate(frames)}
    wanted_set = set(frames if wanted is None else wanted)
    terms = _linearize(groups, values, frame_of_key)
    present = [g for g in GROUPS if any(t.group == g for t in terms)]
    lo = np.array([min(pos[fr] for fr in t.frames) for t in terms], dtype=np.int64)
    hi = np.array([max(pos[fr] for fr in t.frames) for t in terms], dtype=np.int64)
    systems = []
    c_total = np.zeros((len(present), len(present) + 1))
    rows = dict.fromkeys(present, 0.0)
    omega = dict.fromkeys(present, 0.0)
    for core, ext in _windows(len(frames), window, margin):
        if not estimate and not any(frames[i] in wanted_set for i in core):
            continue
        sel = np.flatnonzero((lo >= ext.start) & (hi < ext.stop))
        own = (hi[sel] >= core.start) & (hi[sel] < core.stop)    # a term belongs to the window of its last frame
        sigma, x_all, c, sums = _window_system([terms[i] for i in sel], own, [frames[i] for i in ext], present)
        systems.append((core, ext, sigma, x_all))
        c_total += c
        for g in present:
            rows[g] += sums[g][0]
            omega[g] += sums[g][1]
    factors = dict.fromkeys(present, 1.0)
    if estimate and present:
        factors = _solve_factors(present, c_total, rows, omega)
    out = {}
    for core, ext, sigma, x_all in systems:
        # Sigma (sum_g s_g^2 H_g) Sigma, only the diagonal blocks of the wanted core frames.
        m_sigma = x_all[FIXED_GROUP] + sum(factors[g] * x_all[g] for g in present)    # M Sigma
        for i in core:
            if frames[i] not in wanted_set:
                continue
            j = (i - ext.start) * _DIM
            cov = sigma[j:j + _DIM, :] @ m_sigma[:, j:j + _DIM]
            out[frames[i]] = 0.5 * (cov + cov.T)
    comps = VarianceComponents(factors={g: float(v) for g, v in factors.items()},
                               rows={g: int(v) for g, v in rows.items()},
                               omega={g: float(v) for g, v in omega.items()},
                               method="minque" if estimate else "design")
    return out, comps


def _solve_factors(groups: list[str], c: np.ndarray, rows: Mapping[str, float], omega: Mapping[str, float],
                   tied: Mapping[str, str] | None = None) -> dict[str, float]:
    """Solve ``c [s^2; 1] = Omega`` for the variance factors (groups with too few rows keep s^2 = 1).

    A group in `tied` shares the factor of the group it maps to and gives no equation of its own.
    """
    tied = {g: t for g, t in (TIED if tied is None else tied).items() if g in groups and t in groups}
    comps = [g for g in groups if g not in tied and rows[g] >= _MIN_ROWS]
    factors = dict.fromkeys(groups, 1.0)
    if not comps:
        return factors
    comp_of = {g: (tied.get(g, g)) for g in groups}
    # Columns of c summed into components; groups with s fixed at 1 move to the right-hand side.
    lhs = np.zeros((len(comps), len(comps)))
    rhs = np.array([omega[g] for g in comps]) - c[[groups.index(g) for g in comps], -1]
    for r, g in enumerate(comps):
        i = groups.index(g)
        for j, h in enumerate(groups):
            if comp_of[h] in comps:
                lhs[r, comps.index(comp_of[h])] += c[i, j]
            else:
                rhs[r] -= c[i, j]
    try:
        sol = np.linalg.solve(lhs, rhs)
    except np.linalg.LinAlgError:
        sol = np.full(len(comps), np.nan)
    for r, (g, v) in enumerate(zip(comps, sol)):
        if not (math.isfinite(v) and v > 0):
            # Degenerate joint system: the component's own redundancy alone.
            red = float(lhs[r].sum())
            v = omega[g] / red if red > 0 else 1.0
        factors[g] = float(np.clip(v, *_FACTOR_RANGE))
    for g, t in tied.items():
        factors[g] = factors[t]
    return factors


# --------------------------------------------------------------------------------------------
# Map error: the part of a frame's 2D-3D evidence its neighbours cannot average away
# --------------------------------------------------------------------------------------------

def evidence_covariance(world_from_cam: np.ndarray, uv: np.ndarray, points_in_world: np.ndarray,
                        camera: PinholeCamera, *, min_depth_m: float = 0.1,
                        ) -> tuple[np.ndarray, np.ndarray] | None:
    """(gtsam-order 6x6 covariance, (N, 2) pixel residuals) of the pose from this frame's 2D-3D inliers alone.

    ``s^2 (J^T J)^-1`` at the given pose, with ``s^2`` the frame's residual variance per pixel
    coordinate (``|r|^2 / (2N - 6)``); None with fewer than 10 inliers or a degenerate set.
    """
    if len(uv) < _MIN_EVIDENCE:
        return None
    r, jac = reprojection_residuals(world_from_cam, uv, points_in_world, camera, min_depth_m=min_depth_m,
                                    jacobian=True)
    j = jac.reshape(-1, _DIM)
    flat = r.reshape(-1)
    s2 = float(flat @ flat) / max(len(flat) - _DIM, 1)
    try:
        info = scipy.linalg.cho_factor(j.T @ j, lower=True, check_finite=False)
    except np.linalg.LinAlgError:
        return None
    cov = s2 * scipy.linalg.cho_solve(info, np.eye(_DIM), check_finite=False)
    if not np.isfinite(cov).all():
        return None
    return 0.5 * (cov + cov.T), r


def point_keys(points_in_world: np.ndarray) -> list[bytes]:
    """Identity of map points across frames: the exact bytes of their coordinates (one map array row each)."""
    pts = np.ascontiguousarray(points_in_world, dtype=np.float64)
    return [row.tobytes() for row in pts]


class MapErrorShare:
    """Fraction of the 2D-3D residual that persists from frame to frame on the same map point.

    A map point's position error moves its projection the same way in consecutive frames; the
    query's keypoint noise does not. Over points seen in consecutive frames, with residuals
    ``a`` (frame k-1) and ``b`` (frame k), ``rho = sum a.b / sum (|a|^2 + |b|^2) / 2`` is the
    persistent (map) share of the residual variance, clipped to [0, 1]. That share of a
    frame's own evidence covariance does not shrink when the refinement averages neighbouring
    frames (they see the same map error), so it is added to the calibrated covariance.
    It is 0 until `_MIN_SHARED` shared points have been seen (independent errors).
    """

    def __init__(self) -> None:
        self.cross = 0.0
        self.power = 0.0
        self.shared = 0

    def add(self, prev: dict[bytes, np.ndarray] | None, cur: dict[bytes, np.ndarray] | None) -> None:
        """Accumulate the points common to two consecutive frames' {point key: (2,) residual}."""
        if not prev or not cur:
            return
        common = prev.keys() & cur.keys()
        if not common:
            return
        a = np.array([prev[k] for k in common])
        b = np.array([cur[k] for k in common])
        self.cross += float(np.sum(a * b))
        self.power += 0.5 * float(np.sum(a * a) + np.sum(b * b))
        self.shared += len(common)

    @property
    def value(self) -> float:
        """The map share rho in [0, 1] (0 before enough shared points)."""
        if self.shared < _MIN_SHARED or self.power <= 0.0:
            return 0.0
        return float(np.clip(self.cross / self.power, 0.0, 1.0))
