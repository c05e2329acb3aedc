"""nuPlan's LQR trajectory tracker (``tracker/lqr.py``), batched over B reference trajectories.

Reference: rear-axle poses (B, M, 3) at DT. Each reference is fitted once:

  velocity fit   min_z || dt * [cos h; sin h] (A z) - [dx; dy] ||^2 + 1e-4 ||D a||^2,
                 z = [v0, a_0 .. a_{M-3}],  v_k = v0 + dt * sum_{j<k} a_j
  curvature fit  min_w || dt * v (A w) - dh ||^2 + 1e-2 ||kdot||^2 + 1e-10 k0^2,
                 w = [k0, kdot_0 .. kdot_{M-3}]

Then at time index i the commands are

  longitudinal   accel = -Q B (v0 - v_ref) / (B Q B + R),  B = N dt,  v_ref = v(t_i + N dt)
  lateral        x = [e_lat, e_heading, delta];  x_{k+1} = A_k x_k + B_k u + g_k over N steps,
                 u = -(B^T Q B + R)^-1 B^T Q (A x0 + g)

with the stopping controller accel = -0.5 (v0 - v_ref), u = 0 when v_ref and v0 are <= 0.2 m/s.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from .datatypes import DT, StateIndex
from .geometry import wrap_angle


@dataclass(frozen=True)
class LQRConfig:
    q_longitudinal: float = 10.0
    r_longitudinal: float = 1.0
    q_lateral: tuple[float, float, float] = (1.0, 10.0, 0.0)  # lateral error, heading error, steering
    r_lateral: float = 1.0
    horizon: int = 10  # [steps] N, 1 s at 0.1 s
    jerk_penalty: float = 1e-4
    curvature_rate_penalty: float = 1e-2
    initial_curvature_penalty: float = 1e-10
    stopping_gain: float = 0.5
    stopping_velocity: float = 0.2  # [m/s]
    wheelbase: float = 3.089  # [m]
    dt: float = DT  # [s]


@dataclass(frozen=True)
class ReferenceProfiles:
    """Fitted profiles of B references: poses (B, M, 3), velocity (B, M), curvature (B, M).

    moments (B, M, 6): weighted sums of the N curvature values ahead of each index (see
    ``_curvature_moments``) so that the lateral model is a few multiply-adds per tracking step.
    """

    poses: np.ndarray
    velocity: np.ndarray
    curvature: np.ndarray
    moments: np.ndarray | None = None


@lru_cache(maxsize=16)
def _integrator(m: int, dt: float) -> np.ndarray:
    """(m, m) matrix mapping [x0, xdot_0 .. xdot_{m-2}] to the integrated profile x_0 .. x_{m-1}."""
    a = np.zeros((m, m))
    a[:, 0] = 1.0
    for k in range(1, m):
        a[k, 1 : k + 1] = dt
    return a


@lru_cache(maxsize=16)
def _velocity_normal_inverse(m: int, dt: float, jerk_penalty: float) -> np.ndarray:
    # cos^2 + sin^2 = 1 makes the normal matrix independent of the headings: invert it once.
    a = _integrator(m, dt)
    d = np.zeros((m - 2, m))
    for k in range(m - 2):
        d[k, k + 1], d[k, k + 2] = -1.0, 1.0
    return np.linalg.inv(dt**2 * a.T @ a + jerk_penalty * d.T @ d)


def fit_profiles(poses: np.ndarray, cfg: LQRConfig = LQRConfig()) -> ReferenceProfiles:
    """Fit velocity and curvature profiles to reference poses (B, M, 3) (M >= 3)."""
    poses = np.asarray(poses, float)
    b, m1, _ = poses.shape
    m = m1 - 1  # number of displacements
    if m < 2:
        raise ValueError(f"a reference needs at least 3 poses, got {m1}")
    dt = cfg.dt
    dxy = np.diff(poses[..., :2], axis=1)  # (B, m, 2)
    heading = poses[:, :-1, 2]
    rhs = dt * (np.cos(heading) * dxy[..., 0] + np.sin(heading) * dxy[..., 1])  # (B, m)
    a = _integrator(m, dt)
    z = np.einsum("ij,bj->bi", _velocity_normal_inverse(m, dt, cfg.jerk_penalty), rhs @ a)  # (B, m)
    v = z @ a.T  # (B, m) speed during each displacement

    dh = wrap_angle(np.diff(poses[..., 2], axis=1))  # (B, m)
    # normal equations of || dt v (A w) - dh ||^2: A^T diag((dt v)^2) A, batched through BLAS
    dv = dt * v  # (B, m)
    normal = (a.T[None] * (dv**2)[:, None, :]) @ a[None]  # (B, m, m)
    normal += np.diag(np.r_[cfg.initial_curvature_penalty, np.full(m - 1, cfg.curvature_rate_penalty)])
    w = np.linalg.solve(normal, ((dv * dh) @ a)[..., None])[..., 0]  # (B, m)
    kappa = w @ a.T  # (B, m)
    # profiles at every pose: hold the last value for the final pose
    curvature = np.concatenate([kappa, kappa[:, -1:]], 1)
    return ReferenceProfiles(
        poses=poses,
        velocity=np.concatenate([v, v[:, -1:]], 1),
        curvature=curvature,
        moments=_curvature_moments(curvature, cfg.horizon),
    )


@lru_cache(maxsize=4)
def _moment_weights(n: int) -> np.ndarray:
    """(N, 6) weights u_j of the curvature moments K0(N), K1(N), sum_k K0(k), sum_k K1(k), sum_k k K0(k),
    sum_k k K1(k), where K0(k) = sum_{j<k} w_j, K1(k) = sum_{j<k} j w_j and k runs over 0..N-1."""
    j = np.arange(n, dtype=float)
    after = n - 1 - j  # #{k : j < k <= N - 1}
    k_after = np.array([np.arange(i + 1, n).sum() for i in range(n)], float)  # sum of those k
    return np.stack([np.ones(n), j, after, j * after, k_after, j * k_after], -1)


def _curvature_moments(curvature: np.ndarray, n: int) -> np.ndarray:
    m = curvature.shape[1]
    window = curvature[:, np.minimum(np.arange(m)[:, None] + np.arange(n)[None], m - 1)]  # (B, M, N)
    return window @ _moment_weights(n)  # (B, M, 6)


def commands(
    state: np.ndarray, ref: ReferenceProfiles, index, cfg: LQRConfig = LQRConfig()
) -> tuple[np.ndarray, np.ndarray]:
    """Acceleration (B,) and steering-rate (B,) commands for states (B, STATE_DIM) at reference index (B,) or int."""
    state = np.atleast_2d(state)
    b, m = ref.velocity.shape
    rows = np.arange(b)
    i = np.broadcast_to(np.asarray(index), (b,))
    n, dt = cfg.horizon, cfg.dt
    v0 = state[:, StateIndex.VX]
    v_ref = ref.velocity[rows, np.minimum(i + n, m - 1)]

    accel = -cfg.q_longitudinal * n * dt * (v0 - v_ref) / ((n * dt) ** 2 * cfg.q_longitudinal + cfg.r_longitudinal)

    # lateral: errors against the reference pose at the current index
    pose = ref.poses[rows, np.minimum(i, m - 1)]
    dx, dy = state[:, StateIndex.X] - pose[:, 0], state[:, StateIndex.Y] - pose[:, 1]
    sin_r, cos_r = np.sin(pose[:, 2]), np.cos(pose[:, 2])
    x_lat = -dx * sin_r + dy * cos_r  # lateral error
    x_head = wrap_angle(state[:, StateIndex.HEADING] - pose[:, 2])  # heading error
    x_steer = state[:, StateIndex.STEERING]
    a01, a02, a12, b0, b1, b2, g0, g1 = _lateral_terms(v0, accel, ref.moments[rows, np.minimum(i, m - 1)], n, cfg)
    # x_N = A x0 + g with A unipotent upper triangular, written out; heading and steering wrapped
    e_lat = x_lat + a01 * x_head + a02 * x_steer + g0
    e_head = wrap_angle(x_head + a12 * x_steer + g1)
    e_steer = wrap_angle(x_steer)
    q0, q1, q2 = cfg.q_lateral
    num = b0 * q0 * e_lat + b1 * q1 * e_head + b2 * q2 * e_steer
    den = q0 * b0**2 + q1 * b1**2 + q2 * b2**2 + cfg.r_lateral
    steer_rate = -num / den

    stopping = (v_ref <= cfg.stopping_velocity) & (v0 <= cfg.stopping_velocity)
    accel = np.where(stopping, -cfg.stopping_gain * (v0 - v_ref), accel)
    steer_rate = np.where(stopping, 0.0, steer_rate)
    return accel, steer_rate


def lateral_model(v0: np.ndarray, accel: np.ndarray, kappa: np.ndarray, cfg: LQRConfig = LQRConfig()):
    """Compose the N-step lateral error dynamics into x_N = A x0 + B u + g, in closed form.

    Per step k (v_k = v0 + k dt accel):  delta += dt u;  psi += (v_k dt / L) delta - v_k kappa_k dt;
    e += v_k dt psi. The matrices are unipotent upper triangular, so the product reduces to sums:
    returns A (B, 3, 3), B (B, 3), g (B, 3).
    """
    n, dt = kappa.shape[1], cfg.dt
    k = np.arange(n)
    v = v0[:, None] + k[None] * dt * accel[:, None]  # (B, N)
    a = v * dt  # e <- psi gain
    b = v * dt / cfg.wheelbase  # psi <- delta gain
    gk = -v * kappa * dt  # psi offset
    zero = np.zeros((len(v0), 1))
    s_b = np.concatenate([zero, np.cumsum(b, 1)], 1)  # (B, N + 1) sum_{j<k} b_j
    s_jb = np.concatenate([zero, np.cumsum(b * k * dt, 1)], 1)  # sum_{j<k} b_j j dt
    s_g = np.concatenate([zero, np.cumsum(gk, 1)], 1)  # sum_{j<k} g_j
    big_a = np.zeros((len(v0), 3, 3))
    big_a[:, 0, 0] = big_a[:, 1, 1] = big_a[:, 2, 2] = 1.0
    big_a[:, 0, 1] = a.sum(1)
    big_a[:, 0, 2] = (a * s_b[:, :n]).sum(1)
    big_a[:, 1, 2] = s_b[:, n]
    big_b = np.stack([(a * s_jb[:, :n]).sum(1), s_jb[:, n], np.full(len(v0), n * dt)], -1)
    g = np.stack([(a * s_g[:, :n]).sum(1), s_g[:, n], np.zeros(len(v0))], -1)
    return big_a, big_b, g


@lru_cache(maxsize=4)
def _power_sums(n: int) -> tuple[float, ...]:
    k = np.arange(n, dtype=float)
    t1 = k * (k - 1) / 2  # sum_{j<k} j
    t2 = (k - 1) * k * (2 * k - 1) / 6  # sum_{j<k} j^2
    return (
        k.sum(),
        (k**2).sum(),
        t1.sum(),
        (k * t1).sum(),
        t2.sum(),
        (k * t2).sum(),
        t1[-1] + (n - 1),
        t2[-1] + (n - 1) ** 2,
    )


def _lateral_terms(v0, accel, moments, n: int, cfg: LQRConfig):
    """Non-trivial entries of ``lateral_model`` from the curvature moments: with v_k = v0 + k c (c = dt accel)
    every sum over the horizon is a polynomial in v0 and c whose coefficients are power sums of k or
    curvature moments. Returns (A01, A02, A12, B0, B1, B2, g0, g1), each (B,)."""
    dt, wb = cfg.dt, cfg.wheelbase
    p1, p2, st1, skt1, st2, skt2, t1n, t2n = _power_sums(n)
    c = dt * accel
    vv, vc, cc = v0 * v0, v0 * c, c * c
    lin = n * v0 + c * t1n
    return (
        dt * lin,
        dt**2 / wb * (vv * p1 + vc * (st1 + p2) + cc * skt1),
        dt / wb * lin,
        dt**3 / wb * (vv * st1 + vc * (st2 + skt1) + cc * skt2),
        dt**2 / wb * (v0 * t1n + c * t2n),
        n * dt,
        -(dt**2) * (vv * moments[:, 2] + vc * (moments[:, 3] + moments[:, 4]) + cc * moments[:, 5]),
        -dt * (v0 * moments[:, 0] + c * moments[:, 1]),
    )


def _lateral_from_moments(v0, accel, moments, n: int, cfg: LQRConfig):
    """``lateral_model``'s (A, B, g) assembled from ``_lateral_terms`` (for tests and introspection)."""
    a01, a02, a12, b0, b1, b2, g0, g1 = _lateral_terms(v0, accel, moments, n, cfg)
    b = len(v0)
    big_a = np.broadcast_to(np.eye(3), (b, 3, 3)).copy()
    big_a[:, 0, 1], big_a[:, 0, 2], big_a[:, 1, 2] = a01, a02, a12
    return big_a, np.stack([b0, b1, np.full(b, b2)], -1), np.stack([g0, g1, np.zeros(b)], -1)
