"""Numerics of the simulated walker (issue 2, item 5): RK4 order, energy, the kinematic law."""
import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from iwalker_ros.core.control import Backstepping
from iwalker_ros.core.model import WalkerParams
from iwalker_ros.core.plant import Encoder, Plant
from iwalker_ros.core.trajectory import make_trajectory

WALKER = WalkerParams().with_load(46.0, 0.0818)
TAU = (0.8, -0.5)                  # N m, held constant
START = dict(pose=(0.3, -0.2, 0.4), wheels=(4.0, 2.5))


def reference_ode(t, s, w=WALKER, tau=TAU):
    """(2.10) + (2.1) written out from the physical parameters, independently of the plant."""
    x, y, a, _, _, wr, wl = s
    t1, t2, t3 = w.theta()
    r, L, b = w.wheel_radius, w.half_track, w.motor_damping
    adot = r * (wr - wl) / (2 * L)
    M = np.array([[t1, t2], [t2, t1]])
    C = np.array([[b, t3 * adot], [-t3 * adot, b]])
    acc = np.linalg.solve(M, np.array(tau) - C @ np.array([wr, wl]))
    v = r * (wr + wl) / 2
    return [v * math.cos(a), v * math.sin(a), adot, wr, wl, acc[0], acc[1]]


def run_plant(dt, duration, model=None, tau=TAU, pose=START['pose'], wheels=START['wheels']):
    p = Plant(model or WALKER.model(), pose)
    p.state[5], p.state[6] = wheels
    for _ in range(int(round(duration / dt))):
        p.step(tau[0], tau[1], dt)
    return np.array(p.state)


def test_rk4_plant_converges_at_fourth_order():
    duration = 2.0
    s0 = list(START['pose']) + [0.0, 0.0] + list(START['wheels'])
    ref = solve_ivp(reference_ode, (0.0, duration), s0, method='DOP853', rtol=1e-13,
                    atol=1e-13).y[:, -1]
    errors = [np.max(np.abs(run_plant(dt, duration) - ref)) for dt in (0.05, 0.025, 0.0125)]
    ratios = [errors[0] / errors[1], errors[1] / errors[2]]
    # halving dt divides the error by 2**4 = 16
    assert all(13.0 < q < 19.0 for q in ratios), (errors, ratios)
    # and the plant integrates (2.10)+(2.1), not some other model
    assert errors[-1] < 1e-6


def test_zero_torque_and_zero_damping_conserve_kinetic_energy():
    walker = WalkerParams(motor_damping=0.0).with_load(46.0, 0.0818)
    model = walker.model()
    p = Plant(model, (0.0, 0.0, 0.0))
    p.state[5], p.state[6] = 5.0, -2.0            # driving and turning hard
    e0 = p.kinetic_energy()
    worst = 0.0
    for _ in range(20):
        for _ in range(1000):
            p.step(0.0, 0.0, 1e-3)
        worst = max(worst, abs(p.kinetic_energy() / e0 - 1.0))
    assert worst < 1e-9
    # the walker did turn (the Coriolis coupling was exercised) ...
    assert abs(p.state[2]) > 1.0
    # ... and with the thesis motor damping the same motion loses energy
    damped = run_plant(1e-3, 5.0, WALKER.model(), tau=(0.0, 0.0), wheels=(5.0, -2.0))
    assert WALKER.model().kinetic_energy(damped[5], damped[6]) < 0.5 * e0


def lyapunov(ex, ey, ea, k_y):
    """V of (3.4)."""
    return 0.5 * (ex * ex + ey * ey) + (1.0 - math.cos(ea)) / k_y


@pytest.mark.parametrize('pose0', [(1.0, 0.01, 0.0), (-0.5, 0.8, 1.0), (0.3, -0.4, -2.0)])
def test_kinematic_law_alone_drives_the_lyapunov_function_down(pose0):
    """Perfect velocity tracking (z = z_d): V of (3.4) never grows and V̇ follows (3.6)."""
    traj = make_trajectory('figure_eight')
    kin = Backstepping(max_linear_speed=1e9, max_angular_speed=1e9)     # no limits: pure (3.3)

    def f(t, p):
        ref = traj.sample(t)
        v, w, _ = kin.command(p[0], p[1], p[2], ref)
        return np.array([v * math.cos(p[2]), v * math.sin(p[2]), w])

    dt, n = 0.01, 6000
    p = np.array(pose0, dtype=float)
    V, vdot_err = [], 0.0
    for k in range(n + 1):
        t = k * dt
        ref = traj.sample(t)
        ex, ey, ea = kin.errors(p[0], p[1], p[2], ref.x, ref.y, ref.alpha)
        V.append(lyapunov(ex, ey, ea, kin.k_y))
        if k % 100 == 0 and k:
            # (3.6): V̇ = −K_x e_x² − K_α v̄_d sin² e_α / K_y, against a central difference
            h = 1e-4
            vp = _v_along(f, traj, kin, p, t, h)
            vm = _v_along(f, traj, kin, p, t, -h)
            fd = (vp - vm) / (2 * h)
            formula = -kin.k_x * ex ** 2 - kin.k_alpha * ref.v * math.sin(ea) ** 2 / kin.k_y
            vdot_err = max(vdot_err, abs(fd - formula) / max(abs(formula), 1e-6))
        if k == n:
            break
        k1 = f(t, p)
        k2 = f(t + dt / 2, p + dt / 2 * k1)
        k3 = f(t + dt / 2, p + dt / 2 * k2)
        k4 = f(t + dt, p + dt * k3)
        p = p + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    V = np.array(V)
    assert np.all(np.diff(V) <= 1e-12 * V[:-1] + 1e-15)
    assert V[-1] < 0.01 * V[0]
    assert vdot_err < 1e-3


def _v_along(f, traj, kin, p, t, h):
    """V after a tiny RK4 step of ±h (to differentiate V along the closed-loop flow)."""
    k1 = f(t, p)
    k2 = f(t + h / 2, p + h / 2 * k1)
    k3 = f(t + h / 2, p + h / 2 * k2)
    k4 = f(t + h, p + h * k3)
    q = p + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    ref = traj.sample(t + h)
    return lyapunov(*kin.errors(q[0], q[1], q[2], ref.x, ref.y, ref.alpha), kin.k_y)


def test_encoder_noise_is_seeded_bounded_zero_mean_and_independent_per_wheel():
    a = Encoder(noise=0.02, seed=7)
    b = Encoder(noise=0.02, seed=7)
    c = Encoder(noise=0.02, seed=8)
    na = np.array([a.measure(1.0, -2.0) for _ in range(20000)]) - [1.0, -2.0]
    nb = np.array([b.measure(1.0, -2.0) for _ in range(20000)]) - [1.0, -2.0]
    nc = np.array([c.measure(1.0, -2.0) for _ in range(20000)]) - [1.0, -2.0]
    assert np.array_equal(na, nb)                      # same seed, same noise
    assert not np.allclose(na, nc)                     # another seed, another noise
    assert np.max(np.abs(na)) <= 0.02                  # uniform in [-0.02, 0.02]
    assert np.max(np.abs(na)) > 0.019
    assert np.all(np.abs(na.mean(axis=0)) < 0.02 / 30)
    assert abs(np.corrcoef(na[:, 0], na[:, 1])[0, 1]) < 0.05
    assert abs(np.corrcoef(na[:-1, 0], na[1:, 0])[0, 1]) < 0.05     # fresh noise per sample


def test_encoder_quantises_to_counts():
    enc = Encoder(counts_per_rev=1000)
    q = 2 * math.pi / 1000
    for angle in (0.0, 0.1234, -3.0, 17.5):
        m, _ = enc.measure(angle, 0.0)
        assert m <= angle < m + q + 1e-12
        assert abs(m / q - round(m / q)) < 1e-9


def test_encoder_refuses_an_unknown_noise_model():
    with pytest.raises(ValueError, match='noise_model'):
        Encoder(noise=0.01, model='pink')


@pytest.mark.parametrize('model', ['uniform', 'gaussian'])
def test_a_batch_encoder_measures_as_one_encoder_per_walker(model):
    seeds = [3, 4, 5]
    batch = Encoder(noise=0.02, model=model, seed=seeds, block=64)
    ones = [Encoder(noise=0.02, model=model, seed=s) for s in seeds]
    er, el = np.array([1.0, 2.0, 3.0]), np.array([-1.0, 0.5, 0.0])
    for _ in range(150):                        # across block boundaries
        br, bl = batch.measure(er, el)
        for i, one in enumerate(ones):
            assert (br[i], bl[i]) == pytest.approx(one.measure(er[i], el[i]), abs=1e-15)
