"""Vectorised residuals and gtsam factors of the pose-refinement objective (2D-3D, 2D-2D).

Pose conventions: a pose is ``world_from_cam`` (4x4, camera optical frame x right, y down,
z forward). Jacobians are with respect to gtsam's right perturbation ``X * Exp(xi)`` with
``xi = [omega, v]`` (rotation first), the chart gtsam's ``Pose3.retract`` uses.

One factor evaluates *all* matches of a frame (reprojection) or a frame pair (Sampson) in
numpy: a Python ``CustomFactor`` costs a fixed ~10-20 us per call, so one call per match
would be 100x slower than one call per frame.

Robust kernel: per match, a loss ``rho`` (Huber or Cauchy) on the residual norm ``e`` (in pixel sigmas)
is folded into the residual itself, ``e_i -> sqrt(2 rho(|e_i|)) e_i / |e_i|``, with its exact
Jacobian, so ``0.5 * ||residual||^2`` is the robust cost and LM's accept/reject test is
consistent with the linearisation. gtsam's ``noiseModel.Robust`` cannot do this: it applies
the kernel to the norm of the whole stacked (per-frame) residual.
"""
from __future__ import annotations

import gtsam
import numpy as np

from cyberloc_ros.camera import PinholeCamera
from cyberloc_ros.least_squares import levenberg_marquardt

__all__ = [
    "ROBUST_KERNELS",
    "robust_scale",
    "make_reprojection_factor",
    "make_sampson_factor",
    "ReprojectionCallback",
    "reprojection_residuals",
    "sampson_residuals",
    "solve_pose_from_points",
]


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


# Generators [e_j]x of so(3), stacked (3, 3, 3).
_GEN = np.stack([_skew(e) for e in np.eye(3)])


ROBUST_KERNELS = ("huber", "cauchy")


def robust_scale(e: np.ndarray, kernel: str, k: float) -> tuple[np.ndarray, np.ndarray]:
    """Per-match s(e) = sqrt(2 rho(e)) / e and c = s'(e) / e of a robust loss rho, for residual norms e >= 0.

    ``huber``: rho = e^2/2 below k, k e - k^2/2 above. ``cauchy``: rho = k^2/2 log(1 + e^2/k^2),
    redescending, for matches that may contain gross outliers. The robust residual of a
    match is s e and its Jacobian (s I + c e e^T) de.
    """
    if kernel == "huber":
        s = np.ones_like(e)
        c = np.zeros_like(e)
        out = e > k
        if out.any():
            eo = e[out]
            root = np.sqrt(2.0 * k * eo - k * k)
            s[out] = root / eo
            c[out] = -k * (eo - k) / (eo ** 3 * root)
        return s, c
    if kernel == "cauchy":
        # Near e = 0 the numerator of c cancels to ~eps e^2, but c only ever multiplies e e^T.
        es = np.maximum(e, 1e-12 * k)
        e2 = es * es
        q = e2 / (k * k)
        two_rho = (k * k) * np.log1p(q)
        root = np.sqrt(two_rho)
        s = root / es
        c = (e2 / (1.0 + q) - two_rho) / (e2 * es * root)
        return s, c
    raise ValueError(f"unknown robust kernel {kernel!r}; use one of {ROBUST_KERNELS}")


def reprojection_residuals(world_from_cam: np.ndarray, uv: np.ndarray, points_in_world: np.ndarray,
                           camera: PinholeCamera, *, sigma_px: float = 1.0, robust: tuple[str, float] | None = None,
                           min_depth_m: float = 0.1, jacobian: bool = False,
                           ) -> tuple[np.ndarray, np.ndarray | None]:
    """(N, 2) residuals projected - observed in pixels and their (N, 2, 6) Jacobian (if `jacobian`).

    With `robust` = (kernel, threshold in pixel sigmas) the residuals are robustified per match.

    Points closer than `min_depth_m` (or behind the camera) are projected at that depth, so
    the residual stays finite and large; their depth derivative is zero there.
    """
    rot = world_from_cam[:3, :3]
    pc = (points_in_world - world_from_cam[:3, 3]) @ rot
    x, y, z = pc[:, 0], pc[:, 1], pc[:, 2]
    clamped = z < min_depth_m
    any_clamped = bool(clamped.any())
    iz = 1.0 / (np.maximum(z, min_depth_m) if any_clamped else z)
    fx, fy = camera.fx, camera.fy
    xn, yn = x * iz, y * iz
    r = np.empty((len(pc), 2))
    r[:, 0] = fx * xn + (camera.cx - uv[:, 0])
    r[:, 1] = fy * yn + (camera.cy - uv[:, 1])
    jac = None
    if jacobian:
        a, c = fx * iz, fy * iz
        b, d = -fx * xn * iz, -fy * yn * iz
        if any_clamped:
            b[clamped] = 0.0
            d[clamped] = 0.0
        # d(pc) = [pc]x omega - v; d(uv) = [[a, 0, b], [0, c, d]] d(pc).
        jac = np.empty((len(pc), 2, 6))
        jac[:, 0, 0] = -b * y
        jac[:, 0, 1] = b * x - a * z
        jac[:, 0, 2] = a * y
        jac[:, 0, 3] = -a
        jac[:, 0, 4] = 0.0
        jac[:, 0, 5] = -b
        jac[:, 1, 0] = c * z - d * y
        jac[:, 1, 1] = d * x
        jac[:, 1, 2] = -c * x
        jac[:, 1, 3] = 0.0
        jac[:, 1, 4] = -c
        jac[:, 1, 5] = -d
    if robust is not None:
        e = r * (1.0 / sigma_px)
        norm = np.sqrt(e[:, 0] ** 2 + e[:, 1] ** 2)
        if robust[0] == "huber" and not (norm > robust[1]).any():
            return r, jac                     # all matches in Huber's quadratic zone
        s, cc = robust_scale(norm, *robust)
        if jac is not None:
            ce = cc[:, None] * e                                            # (N, 2)
            ej = e[:, 0, None] * jac[:, 0] + e[:, 1, None] * jac[:, 1]      # e^T J, (N, 6)
            jac = s[:, None, None] * jac + ce[:, :, None] * ej[:, None, :]
        r = r * s[:, None]
    return r, jac


def _ad_inverse(rot: np.ndarray, trans: np.ndarray) -> np.ndarray:
    """Adjoint map (6x6, [omega, v] order) of the inverse of the pose (rot, trans)."""
    rt = rot.T
    ad = np.zeros((6, 6))
    ad[:3, :3] = rt
    ad[3:, 3:] = rt
    ad[3:, :3] = _skew(-rt @ trans) @ rt
    return ad


def sampson_residuals(cam_a_from_cam_b: np.ndarray, rays_a: np.ndarray, rays_b: np.ndarray,
                      focal_a: tuple[float, float], focal_b: tuple[float, float], *,
                      sigma_px: float = 1.0, robust: tuple[str, float] | None = None, jacobian: bool = False,
                      outer: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray | None]:
    """(M,) signed pixel Sampson distances of matches (rays K^-1 [u, v, 1]) and (M, 6) Jacobian w.r.t. cam_a_from_cam_b.

    The distance is that of the fundamental matrix F = K_a^-T [t]x R K_b^-1 in pixels
    (exact for any fx, fy); the Jacobian is for a right perturbation of cam_a_from_cam_b.
    E uses t / |t| (Sampson distances are scale invariant); for |t| ~ 0 the residual is
    zero and carries no information. `outer` (M, 9) = rays_a (x) rays_b may be precomputed.
    """
    rot, trans = cam_a_from_cam_b[:3, :3], cam_a_from_cam_b[:3, 3]
    norm_t = float(np.sqrt(trans @ trans))
    m = len(rays_a)
    if norm_t < 1e-9:
        return np.zeros(m), (np.zeros((m, 6)) if jacobian else None)
    ess = _skew(trans / norm_t) @ rot
    if outer is None:
        outer = (rays_a[:, :, None] * rays_b[:, None, :]).reshape(m, 9)
    ia0, ia1 = 1.0 / focal_a[0] ** 2, 1.0 / focal_a[1] ** 2
    ib0, ib1 = 1.0 / focal_b[0] ** 2, 1.0 / focal_b[1] ** 2
    if not jacobian:
        num = outer @ ess.reshape(9)
        lb = rays_b @ ess[:2].T               # first two entries of E x_b (line in a)
        la = rays_a @ ess[:, :2]              # first two entries of E^T x_a (line in b)
        den = lb[:, 0] ** 2 * ia0 + lb[:, 1] ** 2 * ia1 + la[:, 0] ** 2 * ib0 + la[:, 1] ** 2 * ib1
        r = num / np.sqrt(np.maximum(den, 1e-30))
        jac = None
    else:
        # dE = [t]x R [omega]x + R [v]x / |t| (the radial part of dt leaves Sampson unchanged).
        gens = np.concatenate([ess @ _GEN, (rot @ _GEN) * (1.0 / norm_t)])      # (6, 3, 3)
        all_e = np.concatenate([ess[None], gens])                               # (7, 3, 3)
        nums = outer @ all_e.reshape(7, 9).T                                     # (M, 7)
        lbs = rays_b @ all_e[:, :2, :].reshape(14, 3).T                          # (M, 14): [E_j x_b]_{0,1}
        las = rays_a @ all_e[:, :, :2].transpose(0, 2, 1).reshape(14, 3).T       # (M, 14): [E_j^T x_a]_{0,1}
        lb0, lb1, la0, la1 = lbs[:, 0], lbs[:, 1], las[:, 0], las[:, 1]
        den = np.maximum(lb0 ** 2 * ia0 + lb1 ** 2 * ia1 + la0 ** 2 * ib0 + la1 ** 2 * ib1, 1e-30)
        root = np.sqrt(den)
        num = nums[:, 0]
        r = num / root
        d_den = 2.0 * ((lb0 * ia0)[:, None] * lbs[:, 2::2] + (lb1 * ia1)[:, None] * lbs[:, 3::2]
                       + (la0 * ib0)[:, None] * las[:, 2::2] + (la1 * ib1)[:, None] * las[:, 3::2])
        jac = nums[:, 1:] / root[:, None] - (num / (2.0 * den * root))[:, None] * d_den
    if robust is not None:
        e = np.abs(r) * (1.0 / sigma_px)
        if robust[0] == "huber" and not (e > robust[1]).any():
            return r, jac
        s, c = robust_scale(e, *robust)
        if jac is not None:
            jac = jac * (s + c * e * e)[:, None]
        r = r * s
    return r, jac


class ReprojectionCallback:
    """CustomFactor callback of a frame's pose-only 2D-3D term (reusable across noise models).

    With `cache`, every evaluation also computes the Jacobian and keeps it, so LM's
    linearisation at the point it has just evaluated costs nothing (about half the callbacks
    of a warm-started solve), and :meth:`residuals` at that point is free; this holds one
    (2N, 6) array per factor.
    """

    def __init__(self, key: int, uv: np.ndarray, points_in_world: np.ndarray, camera: PinholeCamera, *,
                 sigma_px: float, robust: tuple[str, float] | None, min_depth_m: float, cache: bool = False) -> None:
        self.key = key
        self.uv = np.ascontiguousarray(uv, dtype=np.float64)
        self.points = np.ascontiguousarray(points_in_world, dtype=np.float64)
        self.camera, self.sigma_px, self.robust, self.min_depth_m = camera, sigma_px, robust, min_depth_m
        self.cache = cache
        self._pose: np.ndarray | None = None
        self._r: np.ndarray | None = None
        self._jac: np.ndarray | None = None

    def residuals(self, world_from_cam: np.ndarray, jacobian: bool = False) -> tuple[np.ndarray, np.ndarray | None]:
        """(2N,) robustified pixel residuals and (2N, 6) Jacobian at a pose (cached when `cache`)."""
        if self._pose is not None and np.array_equal(world_from_cam, self._pose) and (self._jac is not None
                                                                                      or not jacobian):
            return self._r, self._jac
        r, jac = reprojection_residuals(world_from_cam, self.uv, self.points, self.camera, sigma_px=self.sigma_px,
                                        robust=self.robust, min_depth_m=self.min_depth_m,
                                        jacobian=self.cache or jacobian)
        r = r.reshape(-1)
        jac = None if jac is None else jac.reshape(-1, 6)
        if self.cache:
            self._pose, self._r, self._jac = world_from_cam, r, jac
        return r, jac

    def __call__(self, this: gtsam.CustomFactor, values: gtsam.Values, jacobians: list | None) -> np.ndarray:
        r, jac = self.residuals(values.atPose3(self.key).matrix(), jacobians is not None)
        if jacobians is not None:
            jacobians[0] = jac
        return r


def make_reprojection_factor(key: int, uv: np.ndarray, points_in_world: np.ndarray, camera: PinholeCamera,
                             noise: gtsam.noiseModel.Base, *, sigma_px: float, robust: tuple[str, float] | None,
                             min_depth_m: float, cache: bool = False) -> gtsam.CustomFactor:
    """Pose-only 2D-3D factor on X(key) = world_from_cam: all N matches of a frame, 2N residual rows."""
    return gtsam.CustomFactor(noise, [key], ReprojectionCallback(
        key, uv, points_in_world, camera, sigma_px=sigma_px, robust=robust, min_depth_m=min_depth_m, cache=cache))


def make_sampson_factor(key_a: int, key_b: int, uv_a: np.ndarray, uv_b: np.ndarray,
                        camera_a: PinholeCamera, camera_b: PinholeCamera, noise: gtsam.noiseModel.Base, *,
                        sigma_px: float, robust: tuple[str, float] | None, cache: bool = False) -> gtsam.CustomFactor:
    """2D-2D factor on (X(key_a), X(key_b)): one signed pixel Sampson distance per match (`cache` as for 2D-3D)."""
    rays_a = np.concatenate([uv_a, np.ones((len(uv_a), 1))], axis=1) @ np.linalg.inv(camera_a.K).T
    rays_b = np.concatenate([uv_b, np.ones((len(uv_b), 1))], axis=1) @ np.linalg.inv(camera_b.K).T
    fa, fb = (camera_a.fx, camera_a.fy), (camera_b.fx, camera_b.fy)
    outer = np.ascontiguousarray((rays_a[:, :, None] * rays_b[:, None, :]).reshape(len(rays_a), 9))
    last: list = [None, None, None, None]

    def error(this: gtsam.CustomFactor, values: gtsam.Values, jacobians: list | None) -> np.ndarray:
        pa, pb = values.atPose3(key_a).matrix(), values.atPose3(key_b).matrix()
        if cache and last[0] is not None and np.array_equal(pa, last[0]) and np.array_equal(pb, last[1]):
            r, ja, jb = last[2], last[3][0], last[3][1]
        else:
            ra, ta, rb, tb = pa[:3, :3], pa[:3, 3], pb[:3, :3], pb[:3, 3]
            rel = np.eye(4)
            rel[:3, :3] = ra.T @ rb
            rel[:3, 3] = ra.T @ (tb - ta)
            r, jac = sampson_residuals(rel, rays_a, rays_b, fa, fb, sigma_px=sigma_px, robust=robust,
                                       jacobian=cache or jacobians is not None, outer=outer)
            ja = jb = None
            if jac is not None:
                # X_a * Exp(xa): rel -> Exp(-xa) rel = rel Exp(-Ad(rel^-1) xa).
                ja, jb = -jac @ _ad_inverse(rel[:3, :3], rel[:3, 3]), jac
            if cache:
                last[:] = [pa, pb, r, (ja, jb)]
        if jacobians is not None:
            jacobians[0] = ja
            jacobians[1] = jb
        return r

    return gtsam.CustomFactor(noise, [key_a, key_b], error)


def solve_pose_from_points(world_from_cam_init: np.ndarray, uv: np.ndarray, points_in_world: np.ndarray,
                           camera: PinholeCamera, *, sigma_px: float = 1.0, robust: tuple[str, float] | None = None,
                           min_depth_m: float = 0.1, max_iterations: int = 20,
                           tol: float = 1e-10) -> tuple[np.ndarray, float]:
    """Pose-only Levenberg-Marquardt on 2D-3D matches from an initial pose; returns (world_from_cam, final cost).

    The cost is 0.5 * sum of squared (robustified) residuals in pixel sigmas.
    """
    pose = gtsam.Pose3(np.asarray(world_from_cam_init, dtype=np.float64))

    def cost_and_jac(p: gtsam.Pose3, jac: bool) -> tuple[float, np.ndarray, np.ndarray | None]:
        r, j = reprojection_residuals(p.matrix(), uv, points_in_world, camera, sigma_px=sigma_px,
                                      robust=robust, min_depth_m=min_depth_m, jacobian=jac)
        r = r.reshape(-1) / sigma_px
        return 0.5 * float(r @ r), r, (None if j is None else j.reshape(-1, 6) / sigma_px)

    def linearize(p: gtsam.Pose3) -> tuple[np.ndarray, np.ndarray]:
        _, r, j = cost_and_jac(p, True)
        return j.T @ j, j.T @ r

    def try_step(p: gtsam.Pose3, normal: tuple[np.ndarray, np.ndarray],
                 lam: float) -> tuple[gtsam.Pose3, float, np.ndarray]:
        h, g = normal
        step = np.linalg.solve(h + lam * np.diag(np.diag(h) + 1e-12), -g)
        cand = p.retract(step)
        return cand, cost_and_jac(cand, False)[0], step

    def converged(decrease: float, cost: float, step: np.ndarray) -> bool:
        return decrease < tol * max(cost, 1.0) or float(np.abs(step).max()) < 1e-12

    result = levenberg_marquardt(pose, cost_and_jac(pose, False)[0], linearize=linearize, try_step=try_step,
                                 converged=converged, max_iterations=max_iterations, initial_lambda=1e-4,
                                 max_tries=10)
    return result.estimate.matrix(), result.cost

