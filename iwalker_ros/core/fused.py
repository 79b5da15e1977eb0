"""
The closed loop of a batch of walkers as one compiled loop over the walkers (numba).

The batch engine of :mod:`.sim` keeps the right/left wheel pair stacked in (2, B) arrays.
Written as numpy array operations, a control step was ~100 calls of a microsecond that each
pass over the whole batch; here the same equations, in the same order, run walker by walker
in loops that numba compiles (:func:`run`: the steps between blocks; :func:`poses`, the
dead reckoning and the least squares; ``iwalker bench``: README, Performance). The formulas
are those of :mod:`.observers`, :mod:`.control`, :mod:`.odometry`, :mod:`.rls` (whose
least-squares step and projection are used as they are) and :class:`.plant.Plant`, in the
modal coordinates S = R + L, D = R − L where M̄ is diagonal (m_S = θ1 + θ2, m_D = θ1 − θ2).

``available()`` says whether numba is installed; without it these functions run as Python
(the same results, slowly) and ``SimConfig.engine = 'auto'`` runs a batch walker by walker.
"""
import math

import numpy as np

from . import rls

try:                                   # pragma: no cover - which branch depends on the install
    import numba
except ImportError:                    # pragma: no cover
    numba = None


def _njit(f):
    """Compile f with numba (cached on disk), or keep it as it is without numba."""
    return f if numba is None else numba.njit(cache=True, nogil=True)(f)


# the identifier's scalar maths (one home, rls.py), for the compiled batch loop below
_least_squares, _project, _regressors = (
    _njit(f) for f in (rls.least_squares, rls.project, rls.regressors))

OBSERVERS = {'none': 0, 'hgo': 1, 'smo': 2, 'differentiator': 3}
LAWS = {'pd': 0, 'smc': 1, 'pi': 2}

# the model coefficients (rows of MODEL, model_rows)
M_IM, M_BIM, M_NIM, M_MH, M_NH = range(5)


def available():
    return numba is not None


def model_rows(t1, t2, t3, b, r, L, B):
    """
    Return the (5, 2, B) coefficients of the nominal/identified model M̄, C̄ (ReducedModel).

    accel: η̈ = ½ M̄⁻¹ (τ − C̄ η̇) in (S, D); torque: ½ (M̄ u + C̄ η̇) in (S, D); with
    C̄ η̇ = (b S − c D², b D + c D S), c = θ3 r / 2L.
    """
    TH = np.empty((3, B))
    TH[0], TH[1], TH[2] = t1, t2, t3
    out = np.empty((5, 2, B))
    _model_rows_into(out, TH, b, r, L)
    return out


def gains(kp=0.0, kd=0.0, lam=0.0, k1=0.0, inv_eps=0.0, lim=0.0, max_lead=0.0,
          pi_kp=0.0, pi_ki=0.0):
    """Return the controller gains as the float array :func:`run` takes."""
    return np.array([kp, kd, lam, k1, inv_eps, lim, max_lead, pi_kp, pi_ki], dtype=float)


def observer_gains(obs, dt):
    """
    Return the gains of an observer of :mod:`.observers` (None: 'none') as the array run takes.

    hgo: (l1, l2), smo: (a1, a2, k1, k2, boundary), differentiator: the low-pass
    coefficient 1 − exp(−ω_c dt) of its step.
    """
    out = np.zeros(5)
    kind = None if obs is None else obs.kind
    if kind == 'hgo':
        out[:2] = obs.l1, obs.l2
    elif kind == 'smo':
        out[:] = obs.a1, obs.a2, obs.k1, obs.k2, obs.boundary
    elif kind == 'differentiator':
        out[0] = 1.0 - math.exp(-obs.wc * dt)
    return out


# the identifier's settings (rows of RP, rls_params)
(R_A, R_LAM, R_B, R_ALPHA, R_THRESHOLD, R_BETA, R_PMAX, R_MLO, R_MHI, R_DHI, R_R, R_WM, R_WI,
 R_HT, R_ADOT) = range(15)


def rls_params(ident):
    """Return the settings of an RLSIdentifier (its filter at its dt) as the array RP."""
    w = ident.walker
    return np.array([ident._a, ident._lam_d, w.motor_damping, ident.alpha, ident.threshold,
                     ident.beta, ident.p_max, ident.m_lo, ident.m_hi, ident.d_hi,
                     w.wheel_radius, w.wheel_mass, w.wheel_inertia, w.half_track,
                     w.wheel_radius / (2.0 * w.half_track)])


@_njit
def _accel(im0, im1, bim0, bim1, nim0, nim1, V0, V1, T0, T1):
    """η̈ = M̄⁻¹ (τ − C̄ η̇) (ReducedModel.accel) from the MODEL rows; T = (τ_R ± τ_L)."""
    m0, m1 = V0 + V1, V0 - V1
    H0 = T0 * im0 - m0 * bim0 + (m1 * m1) * nim0
    H1 = T1 * im1 - m1 * bim1 + (m1 * m0) * nim1
    return H0 + H1, H0 - H1


@_njit
def _torque(mh0, mh1, nh0, nh1, half_b, U0, U1, V0, V1):
    """M̄ U + C̄(V) V (ReducedModel.mass_times + coriolis) from the MODEL rows."""
    m0, m1 = V0 + V1, V0 - V1
    H0 = (U0 + U1) * mh0 + m0 * half_b + (m1 * m1) * nh0
    H1 = (U0 - U1) * mh1 + m1 * half_b + (m1 * m0) * nh1
    return H0 + H1, H0 - H1


@_njit
def _f(S, D, A0, A1, b0, b1, g0, g1):
    """(Ṡ, Ḋ) of the plant (2.10): A − β (S, D) + G (D², D S)."""
    return (D * D) * g0 - b0 * S + A0, (D * S) * g1 - b1 * D + A1


@_njit
def run(n, k0, drive, obs_init, pose_given, obs, law, has_noise, q, noise, n_lo, n_span,
        i_noise, Y, OB, og, MOD, half_b, dt, SC, WD, AD, ED, LAST, G, INTEG, KIN, REF, n_outer,
        OD, i_od, ODS, OPOSE, POSE, OPU, ERR, PL, PX, PHI, E, TM, w, RAW, TAU, VEL, WDB, ERRB,
        OPB, j0, st, sums, feed, adaptive, F, TH, PB, EX, RP, RS, nom_b, nom_r, nom_L):
    """
    Run n control steps k0, k0 + 1, ... of B walkers in one loop: the closed loop of sim.

    Each step, per walker: measure (Encoder.measure: Y = floor(E/q) q + n_lo + n_span u
    with the unit draws u = noise[i_noise + s, wheel, walker]) and observe (observer ``obs`` of
    OBSERVERS, state OB = (P, V, X), gains ``og``, from the angles E, the last torque
    TM = (τ_R + τ_L, τ_R − τ_L) and, for 'none', the plant state PX = (S, D); ``obs_init``:
    the first step starts it at Y, at rest). If
    ``drive``: the angles into the odometry buffer OD (rows from i_od); at the outer rate
    (every n_outer steps) the pose (POSE if ``pose_given`` at the first step, else the dead
    reckoning of OD from ODS = (S, D), OPOSE), the errors (3.1) into ERR and the kinematic
    law (3.3) (Backstepping.command: gains and limits KIN, last command LAST) with the wheel
    reference's command (WheelReference.set_command: WD, AD; SC = (since, interval, t_cmd,
    has t_cmd, has a last command)); η̇_d = WD + AD h, η_d (ED, at most max_lead ahead, from P
    at step 0), the torque law ``law`` (LAWS, gains G, INTEG the PI integrator) into the
    rows j0 + s of RAW and the saturated TAU, VEL (if it has rows), and for the first walkers
    WDB, ERRB, OPB (η̇_d, errors, pose used); RK4 of the plant (2.10) in (S, D) (Plant.step:
    PX, the wheel angle sum/difference PHI, E, TM; the stage states into st and their RK4
    sums, weights w, into sums for sim._BatchPlant.poses). If ``feed``: the identifier's
    sample (η, η̇, τ) through its filters F (walker, stage, signal) and, when its clock
    RS = (time, t_since, update_period, warmup) is due (RLSIdentifier._tick), the least
    squares on TH, PB, EX (RP: :func:`rls_params`) and, if ``adaptive``, the MODEL rows from
    the new θ (nominal b, r, L). Returns (the odometry rows now in OD, least-squares updates).
    """
    ks = np.empty(n)                    # the reference phase h of each step
    ad = np.empty(n, np.bool_)          # whether its η̈_d feeds forward
    outer = np.zeros(n, np.bool_)
    iv = np.zeros(n)                    # the command interval at an outer step (0: none)
    hl = np.zeros(n, np.bool_)          # whether the kinematic law has a last command
    orow = np.zeros(n, np.int64)
    ndr = np.zeros(n, np.int64)
    due = np.zeros(n, np.bool_)
    el = np.zeros(n)
    since, interval, t_cmd = SC[0], SC[1], SC[2]
    has_cmd, has_last = SC[3] != 0.0, SC[4] != 0.0
    o = i_od
    for s in range(n):
        k = k0 + s
        if drive and k % n_outer == 0:
            outer[s] = True
            t = k * dt
            if has_cmd and t > t_cmd:                       # WheelReference.set_command
                interval = t - t_cmd
                iv[s] = interval
            else:
                interval = 0.0
            t_cmd, has_cmd, since = t, True, 0.0
            hl[s] = has_last
            has_last = True
        ks[s] = since if since < interval else interval     # WheelReference.advance
        since += dt
        ad[s] = since < interval
        if drive:
            orow[s] = o
            o += 1
            if outer[s]:
                ndr[s], o = o, 0
        if feed:                                            # RLSIdentifier._tick
            RS[0] += dt
            RS[1] += dt
            if not (RS[1] < RS[2] or RS[0] < RS[3]):
                due[s], el[s], RS[1] = True, RS[1], 0.0
    if drive:
        SC[0], SC[1], SC[2], SC[3], SC[4] = since, interval, t_cmd, has_cmd, has_last
    kp, kd, lam, k1, inv_eps, lim, max_lead, pi_kp, pi_ki = (G[0], G[1], G[2], G[3], G[4],
                                                             G[5], G[6], G[7], G[8])
    kx, ky, ka, v_max, w_max = KIN[0], KIN[1], KIN[2], KIN[3], KIN[4]
    a_lim, aw_lim, rw, Lw, cw, hr = KIN[5] * KIN[7], KIN[6] * KIN[7], KIN[8], KIN[9], KIN[10], \
        KIN[11]
    fa, adot_c = RP[R_A], RP[R_ADOT]
    h2 = 0.5 * dt
    nw = WDB.shape[2]
    has_vel = VEL.shape[0] > 0
    n_ls = 0
    for s in range(n):
        j, r = j0 + s, i_noise + s
        h, k = ks[s], k0 + s
        any_ls = False
        for i in range(PX.shape[1]):
            # the encoder (Encoder.measure)
            y0, y1 = E[0, i], E[1, i]
            if q != 0.0:
                y0 = math.floor(y0 / q) * q
                y1 = math.floor(y1 / q) * q
            if has_noise:                       # (step, wheel, walker) unit draws
                y0 = y0 + (noise[r, 0, i] * n_span + n_lo)
                y1 = y1 + (noise[r, 1, i] * n_span + n_lo)
            Y[0, i], Y[1, i] = y0, y1
            # the observer (observers.py)
            if obs == 0:
                P0, P1 = y0, y1
                V0 = 0.5 * PX[0, i] + 0.5 * PX[1, i]          # the true velocities
                V1 = 0.5 * PX[0, i] - 0.5 * PX[1, i]
            elif obs_init and s == 0:
                P0, P1, V0, V1 = y0, y1, 0.0, 0.0
                OB[2, 0, i], OB[2, 1, i] = 0.0, 0.0
            else:
                P0, P1, V0, V1 = OB[0, 0, i], OB[0, 1, i], OB[1, 0, i], OB[1, 1, i]
                X0, X1 = OB[2, 0, i], OB[2, 1, i]
                if obs == 1 or obs == 2:
                    A0, A1 = _accel(MOD[M_IM, 0, i], MOD[M_IM, 1, i], MOD[M_BIM, 0, i],
                                    MOD[M_BIM, 1, i], MOD[M_NIM, 0, i], MOD[M_NIM, 1, i],
                                    V0, V1, TM[0, i], TM[1, i])
                if obs == 1:                                    # HGO (4.4)
                    P0 = P0 + (V0 - X0 * og[0]) * dt
                    P1 = P1 + (V1 - X1 * og[0]) * dt
                    V0 = V0 + (X0 * -og[1] + A0) * dt
                    V1 = V1 + (X1 * -og[1] + A1) * dt
                elif obs == 2:                                  # SMO (4.1), ERRATA 2
                    if og[4] <= 0.0:
                        s0 = (X0 > 0.0) - (X0 < 0.0) + 0.0      # np.sign
                        s1 = (X1 > 0.0) - (X1 < 0.0) + 0.0
                    else:
                        s0 = min(max(X0 / og[4], -1.0), 1.0)
                        s1 = min(max(X1 / og[4], -1.0), 1.0)
                    dP0 = ((X0 * -og[0] + V0) - s0 * og[2]) * dt
                    dP1 = ((X1 * -og[0] + V1) - s1 * og[2]) * dt
                    dV0 = ((X0 * -og[1] + A0) - og[3] * s0) * dt
                    dV1 = ((X1 * -og[1] + A1) - og[3] * s1) * dt
                    P0, P1, V0, V1 = P0 + dP0, P1 + dP1, V0 + dV0, V1 + dV1
                else:                                           # first-order differentiator
                    V0 = V0 + og[0] * ((y0 - P0) / dt - V0)
                    V1 = V1 + og[0] * ((y1 - P1) / dt - V1)
                    P0, P1 = y0, y1
                OB[2, 0, i] = P0 - y0
                OB[2, 1, i] = P1 - y1
            OB[0, 0, i], OB[0, 1, i], OB[1, 0, i], OB[1, 1, i] = P0, P1, V0, V1
            u0 = u1 = 0.0
            if drive:
                if OD.shape[0]:
                    OD[orow[s], 0, i], OD[orow[s], 1, i] = P0, P1
                if outer[s]:
                    # the pose: given (the truth), or dead reckoning (2.3) since the last one
                    if pose_given and s == 0:
                        x, y, a = POSE[0, i], POSE[1, i], POSE[2, i]
                    else:
                        _dr_walker(OD, ndr[s], i, ODS[0], ODS[1], OPOSE[0], OPOSE[1],
                                   OPOSE[2], cw, hr)
                        x, y, a = OPOSE[0, i], OPOSE[1, i], OPOSE[2, i]
                    OPU[0, i], OPU[1, i], OPU[2, i] = x, y, a
                    # the errors (3.1) and the kinematic law (3.3) (Backstepping.command)
                    xr, yr, ar, vr, wr = REF[0, k], REF[1, k], REF[2, k], REF[3, k], REF[4, k]
                    c, sn = math.cos(a), math.sin(a)
                    dx, dy, da = xr - x, yr - y, ar - a
                    ea = math.atan2(math.sin(da), math.cos(da))
                    ex, ey = c * dx + sn * dy, -sn * dx + c * dy
                    v = vr * math.cos(ea) + kx * ex
                    om = wr + vr * (ky * ey + ka * math.sin(ea))
                    sc = v_max / abs(v) if abs(v) > v_max else 1.0  # keep the curvature
                    sw = w_max / abs(om) if abs(om) > w_max else 1.0
                    sc = sc if sc < sw else sw
                    v, om = v * sc, om * sc
                    if KIN[7] > 0.0 and hl[s]:                      # acceleration limits
                        v = LAST[0, i] + min(max(v - LAST[0, i], -a_lim), a_lim)
                        om = LAST[1, i] + min(max(om - LAST[1, i], -aw_lim), aw_lim)
                    LAST[0, i], LAST[1, i] = v, om
                    ERR[0, i], ERR[1, i], ERR[2, i] = ex, ey, ea
                    # WheelReference.set_command: η̇_d = R⁻¹ z_d, η̈_d its backward difference
                    n0, n1 = (v + Lw * om) / rw, (v - Lw * om) / rw
                    if iv[s] != 0.0:
                        AD[0, i], AD[1, i] = (n0 - WD[0, i]) / iv[s], (n1 - WD[1, i]) / iv[s]
                    else:
                        AD[0, i], AD[1, i] = 0.0 * n0, 0.0 * n1
                    WD[0, i], WD[1, i] = n0, n1
                # η̇_d (WheelReference.advance) and η_d, at most max_lead ahead
                wd0, wd1 = WD[0, i], WD[1, i]
                if h != 0.0:
                    wd0 = AD[0, i] * h + wd0
                    wd1 = AD[1, i] * h + wd1
                if k == 0:
                    e0, e1 = P0, P1
                else:
                    e0 = min(max(ED[0, i] + wd0 * dt - P0, -max_lead), max_lead) + P0
                    e1 = min(max(ED[1, i] + wd1 * dt - P1, -max_lead), max_lead) + P1
                ED[0, i], ED[1, i] = e0, e1
                # the torque law (ComputedTorque.torque / PIBaseline.torque)
                if law == 2:
                    d0, d1 = wd0 - V0, wd1 - V1
                    r0 = pi_kp * d0 + pi_ki * INTEG[0, i]
                    r1 = pi_kp * d1 + pi_ki * INTEG[1, i]
                    u0 = min(max(r0, -lim), lim)
                    u1 = min(max(r1, -lim), lim)
                    if not (r0 != u0 and r0 * d0 > 0.0):           # anti-windup
                        INTEG[0, i] = INTEG[0, i] + d0 * dt
                    if not (r1 != u1 and r1 * d1 > 0.0):
                        INTEG[1, i] = INTEG[1, i] + d1 * dt
                else:
                    ep0, ep1 = e0 - P0, e1 - P1                     # e = η_d − η   (3.7)
                    de0, de1 = wd0 - V0, wd1 - V1                   # ė             (3.8)
                    if law == 0:
                        U0 = de0 * kd + ep0 * kp                    # (3.15)
                        U1 = de1 * kd + ep1 * kp
                    else:
                        s0 = min(max((ep0 * lam + de0) * inv_eps, -1.0), 1.0)  # sat (3.22)
                        s1 = min(max((ep1 * lam + de1) * inv_eps, -1.0), 1.0)
                        U0 = s0 * k1 + de0 * lam                    # (3.27)-(3.29), ERRATA 3
                        U1 = s1 * k1 + de1 * lam
                    if ad[s]:
                        U0 = U0 + AD[0, i]
                        U1 = U1 + AD[1, i]
                    r0, r1 = _torque(MOD[M_MH, 0, i], MOD[M_MH, 1, i], MOD[M_NH, 0, i],
                                     MOD[M_NH, 1, i], half_b, U0, U1, V0, V1)
                    u0 = min(max(r0, -lim), lim)
                    u1 = min(max(r1, -lim), lim)
                RAW[j, 0, i], RAW[j, 1, i], TAU[j, 0, i], TAU[j, 1, i] = r0, r1, u0, u1
                if has_vel:
                    VEL[j, 0, i], VEL[j, 1, i] = V0, V1
                if i < nw:
                    WDB[j, 0, i], WDB[j, 1, i] = wd0, wd1
                    ERRB[j, 0, i], ERRB[j, 1, i], ERRB[j, 2, i] = ERR[0, i], ERR[1, i], ERR[2, i]
                    OPB[j, 0, i], OPB[j, 1, i], OPB[j, 2, i] = OPU[0, i], OPU[1, i], OPU[2, i]
                # the plant: RK4 of (2.10) in (S, D) (Plant.step; the pose: sim._BatchPlant)
                T0, T1 = u0 + u1, u0 - u1
                TM[0, i], TM[1, i] = T0, T1
                A0, A1 = T0 * PL[0, 0, i], T1 * PL[0, 1, i]
                b0, b1, g0, g1 = PL[1, 0, i], PL[1, 1, i], PL[2, 0, i], PL[2, 1, i]
                S1, D1 = PX[0, i], PX[1, i]
                k10, k11 = _f(S1, D1, A0, A1, b0, b1, g0, g1)
                S2, D2 = k10 * h2 + S1, k11 * h2 + D1
                k20, k21 = _f(S2, D2, A0, A1, b0, b1, g0, g1)
                S3, D3 = k20 * h2 + S1, k21 * h2 + D1
                k30, k31 = _f(S3, D3, A0, A1, b0, b1, g0, g1)
                S4, D4 = k30 * dt + S1, k31 * dt + D1
                k40, k41 = _f(S4, D4, A0, A1, b0, b1, g0, g1)
                st[j, 0, 0, i], st[j, 0, 1, i], st[j, 1, 0, i], st[j, 1, 1, i] = S1, D1, S2, D2
                st[j, 2, 0, i], st[j, 2, 1, i], st[j, 3, 0, i], st[j, 3, 1, i] = S3, D3, S4, D4
                dS = w[0] * S1 + w[1] * S2 + w[2] * S3 + w[3] * S4  # ΔΦ = (h/6) Σ b_i X_i
                dD = w[0] * D1 + w[1] * D2 + w[2] * D3 + w[3] * D4
                sums[j, 0, i], sums[j, 1, i] = dS, dD
                F0 = PHI[0, i] + dS
                F1 = PHI[1, i] + dD
                PHI[0, i], PHI[1, i] = F0, F1
                PX[0, i] = S1 + (w[0] * k10 + w[1] * k20 + w[2] * k30 + w[3] * k40)
                PX[1, i] = D1 + (w[0] * k11 + w[1] * k21 + w[2] * k31 + w[3] * k41)
                E[0, i] = (F0 + F1) * 0.5                           # (θ_R, θ_L)
                E[1, i] = (F0 - F1) * 0.5
            if feed:
                # the identifier's filters: three lags λ/(s+λ) per signal (RLSIdentifier)
                adot = (V0 - V1) * adot_c
                for g in range(6):
                    if g < 2:
                        u = y0 if g == 0 else y1
                    elif g == 2:
                        u = adot * V1                               # α̇ η̇_L
                    elif g == 3:
                        u = -(adot * V0)                            # −α̇ η̇_R
                    else:
                        u = u0 if g == 4 else u1
                    f1 = u + fa * (F[i, 0, g] - u)
                    f2 = f1 + fa * (F[i, 1, g] - f1)
                    F[i, 0, g], F[i, 1, g] = f1, f2
                    F[i, 2, g] = f2 + fa * (F[i, 2, g] - f2)
                if due[s]:
                    if _ls_walker(i, F, TH, PB, EX, RP, el[s]):
                        any_ls = True
                        if adaptive:
                            _model_walker(i, MOD, TH, nom_b, nom_r, nom_L)
        n_ls += any_ls
    return o if drive else i_od, n_ls


@_njit
def cos_sin_small(phi, m):
    """
    (cos φ, sin φ) by their series, for |φ| <= m: exact to rounding up to m = 0.1 rad.

    The series is cut where its next term is below 1e-16 for |φ| = m; a third of the cost of
    cos and sin. Larger m go to math.cos and math.sin.
    """
    if m > 0.1:
        return math.cos(phi), math.sin(phi)
    p2 = phi * phi
    if m <= 0.0065:                 # next terms φ⁶/720, φ⁷/5040 below 1e-16 (relative)
        c = p2 * (1.0 / 24.0)
        sn = p2 * (1.0 / 120.0)
    elif m <= 0.037:                # φ⁸/40320, φ⁹/362880
        c = (p2 * (-1.0 / 720.0) + 1.0 / 24.0) * p2
        sn = (p2 * (-1.0 / 5040.0) + 1.0 / 120.0) * p2
    else:
        c = ((p2 * (1.0 / 40320.0) - 1.0 / 720.0) * p2 + 1.0 / 24.0) * p2
        sn = ((p2 * (1.0 / 362880.0) - 1.0 / 5040.0) * p2 + 1.0 / 120.0) * p2
    return (c - 0.5) * p2 + 1.0, ((sn - 1.0 / 6.0) * p2 + 1.0) * phi


@_njit
def poses(st, sums, n, x0, y0, a0, cw, hr, dt, hi, xs, ys, al):
    """
    Integrate the plant's pose over n buffered steps into xs, ys, al (n + 1, B).

    (sim._BatchPlant.poses.)

    RK4 for ṗ = (v cos α, v sin α, ω), v = (r/2) S, ω = c_w D, at the RK4 stage states st
    (step, stage, (S, D), walker) with their sums ``sums`` (h/6) Σ b_i X_i: α advances by
    c_w ΔΦ_D and the stage headings α_n + δ_i (δ = 0, h/2 ω_1, h/2 ω_2, h ω_3) enter through
    cos(α_n + δ) = cos α_n (1 − δ²/2) − sin α_n (δ − δ³/6) (+ the δ⁴, δ⁵ terms if ``hi``),
    exact to rounding for the |δ| < 2e-3 rad of a 1 kHz loop; cos α_n, sin α_n are the
    block's first heading rotated by the small angle α_n − α_0.
    """
    B = x0.shape[0]
    h2, h6 = 0.5 * dt, dt / 6.0
    for b in range(B):
        a = a0[b]
        al[0, b] = a
        acc, m = 0.0, 0.0
        for k in range(n):
            acc = acc + sums[k, 1, b]
            al[k + 1, b] = acc * cw + a
            if k + 1 < n:
                m = max(m, abs(al[k + 1, b] - a))
        c0, s0 = math.cos(a), math.sin(a)
        x, y = 0.0, 0.0
        xs[0, b], ys[0, b] = x0[b], y0[b]
        for k in range(n):
            im, r2 = 0.0, 0.0
            for i in range(1, 4):
                wgt, hh = (2.0, h2) if i < 3 else (1.0, dt)
                dw = st[k, i - 1, 1, b] * (wgt * hh * cw)           # b δ
                u = st[k, i, 0, b] * dw                             # b S δ
                t = u * dw                                          # b² S δ²
                im = im + u
                r2 = r2 + t * (0.5 / wgt)                           # Σ b S δ²/2
                t = t * dw                                          # b³ S δ³
                if hi:
                    t = t * (1.0 - dw * dw * (1.0 / (20.0 * wgt * wgt)))
                    r2 = r2 - u * dw * dw * dw * (1.0 / (24.0 * wgt ** 3))
                im = im - t * (1.0 / (6.0 * wgt * wgt))             # Σ b S (δ − δ³/6)
            cphi, sphi = cos_sin_small(al[k, b] - a, m)
            ca = cphi * c0 - sphi * s0
            sa = sphi * c0 + cphi * s0
            r2 = r2 * -h6 + sums[k, 0, b]                           # (h/6) Σ b S cos δ
            im = im * h6                                            # (h/6) Σ b S sin δ
            x = x + (ca * r2 - sa * im)
            y = y + (sa * r2 + ca * im)
            xs[k + 1, b] = x * hr + x0[b]
            ys[k + 1, b] = y * hr + y0[b]


@_njit
def _dr_walker(P, n, b, S0, D0, x, y, alpha, cw, hr):
    """Dead reckoning (2.3) of walker b over the samples P[:n] (see :func:`dead_reckoning`)."""
    Sp, Dp, d0 = S0[b], D0[b], D0[b]
    m = 0.0
    for k in range(n):                 # the largest |φ| of the block, for the series
        Dk = P[k, 0, b] - P[k, 1, b]
        m = max(m, abs((Dk + Dp) * (0.5 * cw) - cw * d0))
        Dp = Dk
    Dp = d0
    sc, ss = 0.0, 0.0
    for k in range(n):
        Sk, Dk = P[k, 0, b] + P[k, 1, b], P[k, 0, b] - P[k, 1, b]
        c, s = cos_sin_small((Dk + Dp) * (0.5 * cw) - cw * d0, m)
        sc = sc + (Sk - Sp) * c        # Σ Δs cos φ, Σ Δs sin φ
        ss = ss + (Sk - Sp) * s
        Sp, Dp = Sk, Dk
    ca, sa = math.cos(alpha[b]), math.sin(alpha[b])
    x[b] = x[b] + hr * (ca * sc - sa * ss)
    y[b] = y[b] + hr * (sa * sc + ca * ss)
    alpha[b] = alpha[b] + cw * (Dp - d0)
    S0[b], D0[b] = Sp, Dp


@_njit
def dead_reckoning(P, S0, D0, x, y, alpha, cw, hr):
    """
    odometry.DeadReckoning (2.3) over n samples P (n, 2, B) of the wheel angles (R, L).

    In the wheel-angle sum S and difference D the dead reckoning telescopes: after each
    sample α = α_0 + c_w (D − D_0) and the increment is (r/2) ΔS at the mid-heading
    α_0 + c_w ((D_k−1 + D_k)/2 − D_0). Updates S0, D0, x, y, alpha (B,) in place.
    """
    for b in range(P.shape[2]):
        _dr_walker(P, P.shape[0], b, S0, D0, x, y, alpha, cw, hr)


@_njit
def _ls_walker(i, F, TH, PB, EX, RP, elapsed):
    """Run the least-squares step of walker i (:func:`rls_update`); True if it updated."""
    acc_r, acc_l, f_ar, f_al, z_r, z_l = _regressors(
        F[i, 0, 0], F[i, 1, 0], F[i, 2, 0], F[i, 0, 1], F[i, 1, 1], F[i, 2, 1],
        F[i, 2, 2], F[i, 2, 3], F[i, 2, 4], F[i, 2, 5], RP[R_LAM], RP[R_B])
    ex = (acc_r * acc_r + acc_l * acc_l + f_ar * f_ar) + (acc_l * acc_l + acc_r * acc_r
                                                          + f_al * f_al)
    EX[i] = ex
    if not ex > RP[R_THRESHOLD]:
        return False
    t0, t1, t2, p00, p01, p02, p11, p12, p22 = _least_squares(
        TH[0, i], TH[1, i], TH[2, i], PB[0, 0, i], PB[0, 1, i], PB[0, 2, i], PB[1, 1, i],
        PB[1, 2, i], PB[2, 2, i], acc_r, acc_l, f_ar, f_al, z_r, z_l, RP[R_ALPHA],
        math.exp(RP[R_BETA] * elapsed), RP[R_PMAX])
    TH[0, i], TH[1, i], TH[2, i] = _project(t0, t1, t2, RP[R_MLO], RP[R_MHI], RP[R_DHI],
                                            RP[R_R], RP[R_WM], RP[R_WI], RP[R_HT])
    PB[0, 0, i], PB[1, 1, i], PB[2, 2, i] = p00, p11, p22
    PB[0, 1, i], PB[0, 2, i], PB[1, 2, i] = p01, p02, p12
    PB[1, 0, i], PB[2, 0, i], PB[2, 1, i] = p01, p02, p12
    return True


@_njit
def rls_update(F, TH, PB, EX, RP, elapsed):
    """
    Run the least-squares step of a batch RLS identifier (:class:`.rls.RLSIdentifier`).

    For each walker the regressors from the filter state F (walker, stage, signal), its
    excitation into EX and, above the threshold, :func:`.rls.least_squares` and
    :func:`.rls.project` on θ̂ (3, B) and P (3, 3, B) in place (RP: :func:`rls_params`).
    Returns how many updated.
    """
    n = 0
    for i in range(F.shape[0]):
        n += _ls_walker(i, F, TH, PB, EX, RP, elapsed)
    return n


@_njit
def _model_rows_into(MOD, TH, b, r, L):
    """Set the MODEL rows of every walker from θ (3, B) (:func:`model_rows`)."""
    for i in range(TH.shape[1]):
        _model_walker(i, MOD, TH, b, r, L)


@_njit
def _model_walker(i, MOD, TH, b, r, L):
    """Set the MODEL rows of walker i from its identified θ (:func:`model_rows`)."""
    mS, mD = TH[0, i] + TH[1, i], TH[0, i] - TH[1, i]
    c = TH[2, i] * r / (2.0 * L)
    MOD[M_IM, 0, i], MOD[M_IM, 1, i] = 0.5 / mS, 0.5 / mD
    MOD[M_NIM, 0, i], MOD[M_NIM, 1, i] = 0.5 * c / mS, -0.5 * c / mD
    MOD[M_MH, 0, i], MOD[M_MH, 1, i] = 0.5 * mS, 0.5 * mD
    MOD[M_NH, 0, i], MOD[M_NH, 1, i] = -0.5 * c, 0.5 * c
    MOD[M_BIM, 0, i], MOD[M_BIM, 1, i] = MOD[M_IM, 0, i] * b, MOD[M_IM, 1, i] * b
