"""
The simulated walker: reduced dynamics (2.10) + kinematics (2.1)/(2.3), RK4, and encoders.

State per walker: pose (x, y, α), wheel angles η = (θ_R, θ_L) and rates η̇. The torque is held
constant over each step (zero-order hold between control samples). Floats or batch arrays.
"""
import math

import numpy as np
from numpy.random import default_rng


class Plant:
    """RK4 integration of M̄ η̈ + C̄ η̇ = τ and ṗ = T η̇ for one walker or a batch."""

    def __init__(self, true_model, pose=(0.0, 0.0, 0.0), batch=None):
        self.model = true_model
        self.r, self.L = true_model.r, true_model.L
        self._modal_of = None
        x, y, a = (float(v) for v in pose)
        if batch is None:
            self.state = [x, y, a, 0.0, 0.0, 0.0, 0.0]
        else:
            self.state = [np.full(batch, v) for v in (x, y, a, 0.0, 0.0, 0.0, 0.0)]

    def _deriv(self, s, tr, tl):
        _, _, a, _, _, wr, wl = s
        v = 0.5 * self.r * (wr + wl)                      # (2.2)
        w = 0.5 * self.r * (wr - wl) / self.L
        if isinstance(a, np.ndarray):
            c, sn = np.cos(a), np.sin(a)
        else:
            c, sn = math.cos(a), math.sin(a)
        ar, al = self.model.accel(wr, wl, tr, tl)        # (2.10)
        return (v * c, v * sn, w, wr, wl, ar, al)        # (2.1)

    def step(self, tau_r, tau_l, dt):
        """Advance by dt with the torque held."""
        s = self.state
        if type(tau_r) is float and type(tau_l) is float and type(s[5]) is float:
            self._step_float(s, tau_r, tau_l, dt)
            return
        k1 = self._deriv(s, tau_r, tau_l)
        s2 = [si + 0.5 * dt * ki for si, ki in zip(s, k1)]
        k2 = self._deriv(s2, tau_r, tau_l)
        s3 = [si + 0.5 * dt * ki for si, ki in zip(s, k2)]
        k3 = self._deriv(s3, tau_r, tau_l)
        s4 = [si + dt * ki for si, ki in zip(s, k3)]
        k4 = self._deriv(s4, tau_r, tau_l)
        h = dt / 6.0
        self.state = [si + h * (a + 2.0 * b + 2.0 * c + d)
                      for si, a, b, c, d in zip(s, k1, k2, k3, k4)]

    def _modal(self):
        """Constants of the wheel dynamics in S = ω_R + ω_L, D = ω_R − ω_L (cached per model)."""
        m = self.model
        if self._modal_of is not m:
            mS, mD = m.theta1 + m.theta2, m.theta1 - m.theta2
            g = m.theta3 * m.r / (2.0 * m.L)
            self._modal_c = (1.0 / mS, 1.0 / mD, m.b / mS, m.b / mD, g / mS, g / mD,
                             0.5 * self.r, 0.5 * self.r / self.L)
            self._modal_of = m
        return self._modal_c

    def _step_float(self, s, tau_r, tau_l, dt):
        """
        Take the RK4 step of :meth:`step` written out for one walker on Python floats.

        M̄ = [[θ1, θ2], [θ2, θ1]] is diagonal in S = ω_R + ω_L, D = ω_R − ω_L:
        (θ1 + θ2) Ṡ = τ_R + τ_L − b S + θ3 c D², (θ1 − θ2) Ḋ = τ_R − τ_L − b D − θ3 c D S with
        c = r/2L, which is (2.10) with half the arithmetic (RK4 is invariant under this change
        of variables).
        """
        x, y, a, er, el, wr, wl = s
        if self._modal_of is self.model:
            iS, iD, bS, bD, gS, gD, hr, cw = self._modal_c
        else:
            iS, iD, bS, bD, gS, gD, hr, cw = self._modal()
        aS, aD = (tau_r + tau_l) * iS, (tau_r - tau_l) * iD
        h2 = 0.5 * dt
        cos, sin = math.cos, math.sin
        S1, D1 = wr + wl, wr - wl
        fS1 = aS - bS * S1 + gS * D1 * D1
        fD1 = aD - bD * D1 - gD * D1 * S1
        S2, D2 = S1 + h2 * fS1, D1 + h2 * fD1
        fS2 = aS - bS * S2 + gS * D2 * D2
        fD2 = aD - bD * D2 - gD * D2 * S2
        S3, D3 = S1 + h2 * fS2, D1 + h2 * fD2
        fS3 = aS - bS * S3 + gS * D3 * D3
        fD3 = aD - bD * D3 - gD * D3 * S3
        S4, D4 = S1 + dt * fS3, D1 + dt * fD3
        fS4 = aS - bS * S4 + gS * D4 * D4
        fD4 = aD - bD * D4 - gD * D4 * S4
        # pose: v = r S / 2, ω = r D / 2L at the stage states, headings a + δ_i
        hc = h2 * cw
        a2, a3, a4 = a + hc * D1, a + hc * D2, a + dt * cw * D3
        h = dt / 6.0
        hv = h * hr
        S2t, S3t = 2.0 * S2, 2.0 * S3
        s[0] = x + hv * (S1 * cos(a) + S2t * cos(a2) + S3t * cos(a3) + S4 * cos(a4))
        s[1] = y + hv * (S1 * sin(a) + S2t * sin(a2) + S3t * sin(a3) + S4 * sin(a4))
        sD = D1 + 2.0 * (D2 + D3) + D4
        s[2] = a + h * cw * sD
        dS = h * (S1 + 2.0 * (S2 + S3) + S4)
        dD = h * sD
        s[3] = er + 0.5 * (dS + dD)
        s[4] = el + 0.5 * (dS - dD)
        S = S1 + h * (fS1 + 2.0 * (fS2 + fS3) + fS4)
        D = D1 + h * (fD1 + 2.0 * (fD2 + fD3) + fD4)
        s[5] = 0.5 * (S + D)
        s[6] = 0.5 * (S - D)

    @property
    def pose(self):
        return self.state[0], self.state[1], self.state[2]

    @property
    def wheels(self):
        """(θ_R, θ_L, θ̇_R, θ̇_L)."""
        return self.state[3], self.state[4], self.state[5], self.state[6]

    def body_velocity(self):
        wr, wl = self.state[5], self.state[6]
        return 0.5 * self.r * (wr + wl), 0.5 * self.r * (wr - wl) / self.L

    def kinetic_energy(self):
        return self.model.kinetic_energy(self.state[5], self.state[6])


class Encoder:
    """
    Wheel angle measurement: quantisation to counts plus per-sample noise (ERRATA 7).

    ``noise`` is the amplitude (rad): uniform in [−noise, noise] or Gaussian with σ = noise.
    Noise is drawn from a seeded generator in blocks (fast for one walker and for batches).
    """

    def __init__(self, counts_per_rev=0, noise=0.0, model='uniform', seed=1, block=4096):
        if model not in ('uniform', 'gaussian'):
            raise ValueError(f"parameter 'sim.noise_model' = {model!r} is invalid: allowed "
                             f"'uniform', 'gaussian'")
        self.q = 2.0 * math.pi / counts_per_rev if counts_per_rev else 0.0
        self.noise, self.model = noise, model
        # one generator per walker: a batch of seeds gives each walker its own noise stream
        self.batch = None if np.ndim(seed) == 0 else len(seed)
        seeds = [int(seed)] if self.batch is None else [int(s) for s in seed]
        self.rngs = [default_rng(s) for s in seeds]
        self.block = block
        self._buf, self._i = None, block

    def _draw(self):
        shape = (self.block, 2)
        self._i = 0
        if self.batch is None:
            if self.model == 'uniform':
                draw = self.rngs[0].uniform(-self.noise, self.noise, size=shape)
            else:
                draw = self.rngs[0].normal(0.0, self.noise, size=shape)
            self._buf = draw.tolist()
            return
        # a batch: the generators of a chunk of walkers fill the rows of a scratch array in
        # place with unit draws, which are copied, transposed, into (step, wheel, walker)
        # while they are in the cache; a sample is lo + span·u as uniform()/normal() make it
        chunk = 64
        if self._buf is None:
            self._raw = np.empty((min(chunk, self.batch),) + shape)
            self._buf = np.empty(shape + (self.batch,))
        raw, buf = self._raw, self._buf
        uniform = self.model == 'uniform'
        for c0 in range(0, self.batch, chunk):
            rows = raw[:min(chunk, self.batch - c0)]
            for g, row in zip(self.rngs[c0:c0 + chunk], rows):
                if uniform:
                    g.random(out=row)
                else:
                    g.standard_normal(out=row)
            np.copyto(buf[:, :, c0:c0 + len(rows)], rows.transpose(1, 2, 0))

    @property
    def lo(self):
        """A noise sample is lo + span·u for the unit draw u (batch: sim's compiled loop)."""
        return -self.noise if self.model == 'uniform' else 0.0

    @property
    def span(self):
        return self.noise - (-self.noise) if self.model == 'uniform' else self.noise

    def measure(self, eta_r, eta_l):
        """Measured (θ_R, θ_L)."""
        if self.q:
            if isinstance(eta_r, np.ndarray):
                eta_r, eta_l = np.floor(eta_r / self.q) * self.q, np.floor(eta_l / self.q) * self.q
            else:
                eta_r = math.floor(eta_r / self.q) * self.q
                eta_l = math.floor(eta_l / self.q) * self.q
        if self.noise > 0.0:
            if self._i >= self.block:
                self._draw()
            nr, nl = self._buf[self._i]
            if self.batch is not None:         # unit draws (see _draw)
                nr, nl = nr * self.span + self.lo, nl * self.span + self.lo
            self._i += 1
            eta_r, eta_l = eta_r + nr, eta_l + nl
        return eta_r, eta_l
