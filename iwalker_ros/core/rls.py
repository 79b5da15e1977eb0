"""
Online identification of the user's load: recursive least squares on (5.5), per ERRATA 13.

Both sides of the parametric model (5.5)

    θ1 η̈_R + θ2 η̈_L + θ3 α̇ η̇_L = τ_R − b_m η̇_R
    θ2 η̈_R + θ1 η̈_L − θ3 α̇ η̇_R = τ_L − b_m η̇_L

are filtered by F(s) = λ³/(s+λ)³ so nothing is differentiated numerically: F[η̇] = s F[η] and
F[η̈] = s² F[η] come from the filter states of the measured wheel angle. One stacked covariance,
normalised (5.11), forgetting factor with a bound on trace(P), a dead zone on the excitation so
estimates stay put without excitation, and projection onto physically possible loads.
The filters run every sample; the least-squares update runs every ``update_period`` seconds (the
filtered signals are band-limited to ~λ, so nothing is lost).

Batch: every input may be a numpy array with a leading batch axis (B,). A batch keeps its samples
until the next least-squares update and filters them then, in one step (the same linear filter,
see ``_run_filters``), so ``filters`` is current only right after an update.
"""
import math

import numpy as np

MOVING_RAD_S = 0.1     # |ω_R| + |ω_L| above which the first sample counts as mid-walk


def regressors(y1r, y2r, y3r, y1l, y2l, y3l, y3_ar, y3_al, y3_tr, y3_tl, lam, b):
    """
    Return the regressors and targets of (5.6)/(5.7) filtered, (5.9).

    φ_R = (F[η̈_R], F[η̈_L], F[α̇ η̇_L]), φ_L = (F[η̈_L], F[η̈_R],
    F[−α̇ η̇_R]) and z = F[τ] − b F[η̇] per wheel, from the three filter stages y1, y2, y3 of
    the wheel angles (F[η̈] = s² F[η], F[η̇] = s F[η]) and the last stage of the others.
    Returns (F[η̈_R], F[η̈_L], F[α̇ η̇_L], F[−α̇ η̇_R], z_R, z_L).
    """
    l2 = lam * lam
    return (l2 * (y1r - 2.0 * y2r + y3r), l2 * (y1l - 2.0 * y2l + y3l), y3_ar, y3_al,
            y3_tr - b * (lam * (y2r - y3r)), y3_tl - b * (lam * (y2l - y3l)))


def least_squares(t0, t1, t2, p00, p01, p02, p11, p12, p22, acc_r, acc_l, f_ar, f_al, z_r,
                  z_l, alpha, forget, p_max):
    """
    Run the least-squares step of one walker.

    The normalised RLS step (5.11) with the right wheel's regressor (acc_r, acc_l, f_ar)
    and target z_r, then the left wheel's (acc_l, acc_r, f_al), z_l; then the forgetting
    factor ``forget`` with the trace of P held at most ``p_max``. Returns θ and P's six
    entries (p00, p01, p02, p11, p12, p22).
    """
    for wheel in range(2):
        if wheel == 0:
            f0, f1, f2, z = acc_r, acc_l, f_ar, z_r
        else:
            f0, f1, f2, z = acc_l, acc_r, f_al, z_l
        inv = 1.0 / math.sqrt(1.0 + alpha * (f0 * f0 + f1 * f1 + f2 * f2))   # 1/m_s (5.11)
        q0, q1, q2 = f0 * inv, f1 * inv, f2 * inv
        g0 = p00 * q0 + p01 * q1 + p02 * q2                    # P φ (P symmetric)
        g1 = p01 * q0 + p11 * q1 + p12 * q2
        g2 = p02 * q0 + p12 * q1 + p22 * q2
        idn = 1.0 / (1.0 + (q0 * g0 + q1 * g1 + q2 * g2))
        c = (z * inv - (q0 * t0 + q1 * t1 + q2 * t2)) * idn    # ε of (5.11) / denom
        t0, t1, t2 = t0 + g0 * c, t1 + g1 * c, t2 + g2 * c
        p00, p01, p02 = p00 - g0 * g0 * idn, p01 - g0 * g1 * idn, p02 - g0 * g2 * idn
        p11, p12, p22 = p11 - g1 * g1 * idn, p12 - g1 * g2 * idn, p22 - g2 * g2 * idn
    f = forget
    tr = (p00 + p11 + p22) * f
    if tr > p_max:
        f *= p_max / tr
    return t0, t1, t2, p00 * f, p01 * f, p02 * f, p11 * f, p12 * f, p22 * f


def project(t1, t2, t3, m_lo, m_hi, d_hi, r, wheel_mass, wheel_inertia, half_track):
    """
    Project θ onto physically possible values (ERRATA 13).

    The load mass from θ1 + θ2 (ERRATA 14) clamped to [m_lo, m_hi], θ1 − θ2 (the inertia)
    kept positive, θ3 in [0, the largest CG offset d_hi].
    """
    r2 = r * r
    s = t1 + t2
    s_lo = (m_lo + 2.0 * wheel_mass) * r2 / 2.0 + wheel_inertia
    s_hi = (m_hi + 2.0 * wheel_mass) * r2 / 2.0 + wheel_inertia
    s = s_hi if s > s_hi else (s_lo if s < s_lo else s)
    dif = max(t1 - t2, wheel_inertia + 1e-6)                  # I > 0, θ1 − |θ2| > 0
    m_c = 2.0 * (s - wheel_inertia) / r2 - 2.0 * wheel_mass
    hi = d_hi * m_c * r2 / (2.0 * half_track)
    t3 = max(t3, 0.0)
    return 0.5 * (s + dif), 0.5 * (s - dif), (hi if t3 > hi else t3)


class RLSIdentifier:
    """Estimates θ = (θ1, θ2, θ3) of (5.2), and from it the load mass and CG offset."""

    def __init__(self, walker, filter_lambda=1.0, forgetting_rate=0.02, initial_covariance=10.0,
                 max_covariance=100.0, normalization=1.0, excitation_threshold=1e-4,
                 min_load_mass=10.0, max_load_mass=150.0, max_cg_offset=0.5,
                 update_period=0.01, theta0=None, batch=None):
        self.walker = walker
        self.lam = filter_lambda
        self.beta = forgetting_rate
        self.p0, self.p_max = initial_covariance, max_covariance
        self.alpha = normalization
        self.threshold = excitation_threshold
        self.m_lo, self.m_hi, self.d_hi = min_load_mass, max_load_mass, max_cg_offset
        self.update_period = update_period
        self.batch = batch
        shape = () if batch is None else (batch,)
        th = np.array(walker.theta() if theta0 is None else theta0, dtype=float)
        self.theta = np.broadcast_to(th, shape + (3,)).copy()
        self.P = np.broadcast_to(np.eye(3) * self.p0, shape + (3, 3)).copy()
        self.filters = None
        self._pending = None       # batch: samples not yet through the filters (see update)
        self._n_pending = 0
        self._blocks = {}
        self.t_since = 0.0
        self.updates = 0
        self.excitation = np.zeros(shape)
        self.time = 0.0
        self.warmup = 0.0
        self._dt = self._a = None
        self._lam_d = filter_lambda
        self._r, self._2L = walker.wheel_radius, 2.0 * walker.half_track

    # One walker keeps θ and the six entries of the symmetric P as Python floats, a batch as
    # (3, B) and (3, 3, B) arrays (the batch axis last, so the least squares are a few
    # contiguous array operations); ``theta`` (…, 3) and ``P`` (…, 3, 3) are views of them.
    @property
    def theta(self):
        """θ̂ = (θ1, θ2, θ3): shape (3,), or (B, 3) for a batch."""
        if self.batch is None:
            return np.array(self._th)
        return self._thb.T

    @theta.setter
    def theta(self, value):
        value = np.asarray(value, dtype=float)
        if self.batch is None:
            self._th = tuple(value.reshape(3).tolist())
        else:
            self._thb = np.array(np.broadcast_to(value, (self.batch, 3)).T)

    @property
    def theta_values(self):
        """θ̂ of one walker as a tuple of floats (cheaper than ``theta`` in a loop)."""
        return self._th if self.batch is None else tuple(self._thb)

    @property
    def P(self):  # noqa: N802 (the thesis symbol)
        """The covariance: shape (3, 3), or (B, 3, 3) for a batch."""
        if self.batch is None:
            p00, p01, p02, p11, p12, p22 = self._p
            return np.array([[p00, p01, p02], [p01, p11, p12], [p02, p12, p22]])
        return self._Pb.transpose(2, 0, 1)

    @P.setter
    def P(self, value):  # noqa: N802
        value = np.asarray(value, dtype=float)
        if self.batch is None:
            v = value.reshape(3, 3)
            self._p = (float(v[0, 0]), float(v[0, 1]), float(v[0, 2]), float(v[1, 1]),
                       float(v[1, 2]), float(v[2, 2]))
        else:
            self._Pb = np.array(np.broadcast_to(value, (self.batch, 3, 3)).transpose(1, 2, 0))

    # ------------------------------------------------------------------ filters
    # Six signals u = (η_R, η_L, α̇ η̇_L, −α̇ η̇_R, τ_R, τ_L), each through three cascaded lags
    # λ/(s+λ) (exact zero-order-hold discretisation per stage); the filter state holds the
    # outputs y1, y2, y3 of every stage (y3 = F[u]). One walker: a flat list of 18 floats
    # (signal-major); a batch: an array (3 stages, 6 signals, B).
    def _init_filters(self, er, el, wr, wl, tr, tl):
        if self.batch is None:
            er, el = float(er), float(el)
            self.filters = [er, er, er, el, el, el] + [0.0] * 12
        else:
            f = np.zeros((3, 6, self.batch))
            f[:, 0], f[:, 1] = er, el
            self.filters = f
        # starting mid-walk: the filters need ~5/λ to forget their initial state. "Moving" is
        # well above the velocity noise of an observer at rest (~0.015 rad/s with the SMO and
        # 0.02 rad of encoder noise) and well below walking (~3 rad/s).
        moving = np.any(np.abs(np.asarray(wr)) + np.abs(np.asarray(wl)) > MOVING_RAD_S)
        torqued = np.any(np.abs(np.asarray(tr)) + np.abs(np.asarray(tl)) > 1e-6)
        self.warmup = 5.0 / self.lam if (moving or torqued) else 0.0

    def update(self, dt, eta_r, eta_l, w_r, w_l, tau_r, tau_l):
        """
        Feed one sample: wheel angles (rad), velocity estimates (rad/s), applied torque (N m).

        Returns True when a least-squares update ran.
        """
        if self.filters is None:
            self._n_pending = 0
            self._init_filters(eta_r, eta_l, w_r, w_l, tau_r, tau_l)
            return False
        if not dt > 0.0:
            return False
        if dt != self._dt:
            self._set_dt(dt)
        if self.batch is None:
            adot = self._r * (w_r - w_l) / self._2L
            self._filter_float(self._a, (eta_r, eta_l, adot * w_l, -adot * w_r, tau_r, tau_l))
        else:
            u = self._slot()
            u[0], u[1], u[2], u[3], u[4], u[5] = eta_r, eta_l, w_r, w_l, tau_r, tau_l
        return self._tick(dt)

    def update_stacked(self, dt, eta, w, tau):
        """:meth:`update` with the wheel pairs stacked: (2,) or (2, B) arrays, rows (R, L)."""
        if self.batch is None or self.filters is None:
            return self.update(dt, eta[0], eta[1], w[0], w[1], tau[0], tau[1])
        if not dt > 0.0:
            return False
        if dt != self._dt:
            self._set_dt(dt)
        u = self._slot()
        u[0:2], u[2:4], u[4:6] = eta, w, tau
        return self._tick(dt)

    def _set_dt(self, dt):
        if self._n_pending:
            self._run_filters()                    # the samples so far, at their dt
        self._dt, self._a = dt, math.exp(-self.lam * dt)
        # Each stage is updated from the already-updated stage before it, so for a ramp
        # input every stage lags by a·dt/(1 − a): the exact derivative gain of these
        # filters is (1 − a)/(a dt) = λ (1 + λ dt/2 + ...). Using λ itself biases F[η̇] by
        # −λ dt/2, which the damping term turns into a constant residual (load mass
        # errors of several % on a straight line).
        self._lam_d = (1.0 - self._a) / (self._a * dt)

    def _tick(self, dt):
        self.time += dt
        self.t_since += dt
        if self.t_since < self.update_period or self.time < self.warmup:
            return False
        elapsed, self.t_since = self.t_since, 0.0
        if self.batch is None:
            self._update_float(elapsed)
            return True
        self.solve(elapsed)
        return True

    def solve(self, elapsed):
        """Run a batch's least-squares step that :meth:`_tick` found due (filters first)."""
        self._run_filters()
        from . import fused                  # the batch least squares, walker by walker
        self._thb, self._Pb = (np.ascontiguousarray(a) for a in (self._thb, self._Pb))
        if fused.rls_update(np.ascontiguousarray(self.filters.transpose(2, 0, 1)), self._thb,
                            self._Pb, self.excitation, fused.rls_params(self), elapsed):
            self.updates += 1

    # A batch does not filter sample by sample: the samples wait in a buffer until the next
    # least-squares update (or until it is full), then go through the filters at once. The
    # cascade is linear, s_k = A s_{k-1} + b u_k with s = (y1, y2, y3), so n samples are
    # s_n = A^n s_0 + Σ A^(n-k) b u_k: two matrix products instead of 9 n array operations.
    _PENDING = 64

    def _slot(self):
        if self._pending is None:
            self._pending = np.empty((self._PENDING, 6, self.batch))
        if self._n_pending == self._PENDING:
            self._run_filters()
        j = self._n_pending
        self._n_pending = j + 1
        return self._pending[j]

    def _block(self, n):
        key = (n, self._a)
        if key not in self._blocks:
            a = self._a
            c = 1.0 - a
            A = np.array([[a, 0.0, 0.0], [c * a, a, 0.0], [c * c * a, c * a, a]])
            cols = [np.array([c, c * c, c * c * c])]
            for _ in range(n - 1):
                cols.append(A @ cols[-1])
            W = np.ascontiguousarray(np.array(cols[::-1]).T)       # column k−1: A^(n−k) b
            self._blocks[key] = (np.linalg.matrix_power(A, n), W)
        return self._blocks[key]

    def _run_filters(self):
        n, self._n_pending = self._n_pending, 0
        if not n:
            return
        U = self._pending[:n]
        w = self.walker
        adot = (U[:, 2] - U[:, 3]) * (w.wheel_radius / (2.0 * w.half_track))
        wr = U[:, 2].copy()
        np.multiply(adot, U[:, 3], out=U[:, 2])        # α̇ η̇_L
        np.multiply(adot, wr, out=U[:, 3])
        np.negative(U[:, 3], out=U[:, 3])              # −α̇ η̇_R
        An, W = self._block(n)
        f = self.filters
        shape = f.shape
        # einsum, not BLAS: a multithreaded BLAS keeps a thread spinning on the other core
        # after each call, which halves the speed of everything else on a 2-core computer
        out = np.einsum('ij,jk->ik', An, f.reshape(3, -1))
        out += np.einsum('ij,jk->ik', W, U.reshape(n, -1))
        self.filters = out.reshape(shape)

    def _filter_float(self, a, u):
        # the six cascades written out (this runs every sample)
        (f0, f1, f2, f3, f4, f5, f6, f7, f8, f9, f10, f11, f12, f13, f14, f15, f16,
         f17) = self.filters
        u0, u1, u2, u3, u4, u5 = u
        f0 = u0 + a * (f0 - u0)
        f1 = f0 + a * (f1 - f0)
        f2 = f1 + a * (f2 - f1)
        f3 = u1 + a * (f3 - u1)
        f4 = f3 + a * (f4 - f3)
        f5 = f4 + a * (f5 - f4)
        f6 = u2 + a * (f6 - u2)
        f7 = f6 + a * (f7 - f6)
        f8 = f7 + a * (f8 - f7)
        f9 = u3 + a * (f9 - u3)
        f10 = f9 + a * (f10 - f9)
        f11 = f10 + a * (f11 - f10)
        f12 = u4 + a * (f12 - u4)
        f13 = f12 + a * (f13 - f12)
        f14 = f13 + a * (f14 - f13)
        f15 = u5 + a * (f15 - u5)
        f16 = f15 + a * (f16 - f15)
        f17 = f16 + a * (f17 - f16)
        self.filters = [f0, f1, f2, f3, f4, f5, f6, f7, f8, f9, f10, f11, f12, f13, f14, f15,
                        f16, f17]

    def _update_float(self, elapsed):
        """Take the least-squares step of one walker on Python floats (:func:`least_squares`)."""
        f = self.filters
        acc_r, acc_l, f_ar, f_al, z_r, z_l = regressors(
            f[0], f[1], f[2], f[3], f[4], f[5], f[8], f[11], f[14], f[17], self._lam_d,
            self.walker.motor_damping)
        ex = (acc_r * acc_r + acc_l * acc_l + f_ar * f_ar) + (acc_l * acc_l + acc_r * acc_r
                                                              + f_al * f_al)
        self.excitation = ex
        if not ex > self.threshold:
            return
        out = least_squares(*self._th, *self._p, acc_r, acc_l, f_ar, f_al, z_r, z_l,
                            self.alpha, math.exp(self.beta * elapsed), self.p_max)
        self._p = out[3:]
        w = self.walker
        self._th = project(out[0], out[1], out[2], self.m_lo, self.m_hi, self.d_hi,
                           w.wheel_radius, w.wheel_mass, w.wheel_inertia, w.half_track)
        self.updates += 1

    # ------------------------------------------------------------------ outputs
    def estimate(self):
        """(θ1, θ2, θ3, load_mass, cg_offset) as floats (or arrays in batch mode)."""
        t = self.theta
        m_c, d, _ = self.walker.physical_from_theta(t[..., 0], t[..., 1], t[..., 2])
        out = (t[..., 0], t[..., 1], t[..., 2], m_c, d)
        if t.ndim == 1:
            return tuple(float(v) for v in out)
        return out

    def covariance_trace(self):
        return np.trace(self.P, axis1=-2, axis2=-1)
