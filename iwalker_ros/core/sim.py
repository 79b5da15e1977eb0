"""
Closed-loop simulator: the components the ROS nodes wrap, at a control rate.

Trajectory -> backstepping -> computed torque -> plant, with observers and the RLS identifier.

One walker runs on Python floats through the component classes themselves (``Plant``,
``Encoder``, the observers, ``Backstepping``, ``WheelReference``, ``ComputedTorque``,
``RLSIdentifier``, ``DeadReckoning``). A batch (a list of loads and/or seeds) runs through a
vector engine that keeps the right/left wheel pair stacked in (2, B) arrays: each control step
is a compiled loop over the walkers (:mod:`.fused`, numba), the plant's RK4 in the
wheel-sum/difference coordinates (where M̄ is diagonal), and the poses and metrics follow after
the fact over blocks of steps: the same equations; ``test_core_sim`` checks that both give the
same results. Without numba, 'auto' runs a batch walker by walker.
"""
from dataclasses import dataclass, field, replace
import math
import time

import numpy as np

from .control import Backstepping, check_smc_rate, ComputedTorque, PIBaseline, WheelReference
from .metrics import Metrics
from .model import WalkerParams
from .observers import make_observer
from .odometry import DeadReckoning
from .params import (BACKSTEPPING, check_all, DYNAMIC, OBSERVER, ParameterError, PI_BASELINE,
                     RLS, SIM, Spec, WALKER)
from .plant import Encoder, Plant
from .rls import RLSIdentifier
from .trajectory import make_trajectory


@dataclass
class SimConfig:
    """Everything one simulation needs. Gains use the keys of :mod:`.params`."""

    trajectory: str = 'figure_eight'
    trajectory_params: dict = field(default_factory=dict)
    controller: str = 'smc'              # pd | smc | pi
    observer: str = 'none'               # none | smo | hgo | differentiator
    adaptive: bool = False
    identify: bool = None                # run the RLS (default: when adaptive)
    load_mass: object = 46.0             # true load(s); a list/array means a batch
    cg_offset: object = None             # default: the thesis pair of the load (ERRATA 15)
    duration: float = None               # default: the trajectory's
    rate: float = 1000.0                 # inner (torque) loop, Hz
    outer_rate: float = 100.0            # backstepping loop, Hz
    noise: float = 0.0                   # encoder noise amplitude, rad
    noise_model: str = 'uniform'
    counts_per_rev: int = 0
    seed: object = 1                     # int, or a list for a batch
    initial_pose: tuple = None           # default: the trajectory's start pose
    transient: float = 20.0
    pose_source: str = 'odometry'        # odometry (dead reckoning, as the node graph) | truth
    preroll: float = 1.0                 # s at rest before t = 0 (observer settles, odom anchors)
    anchor_time: float = 0.5             # s of rest the odometry averages its start angles over
    walker: dict = field(default_factory=dict)       # walker.* overrides (nominal model)
    gains: dict = field(default_factory=dict)        # backstepping/dynamic/observer/rls keys
    record_every: float = 0.01           # s between recorded samples (plots); 0 = none
    record_walkers: int = 64             # a batch records traces of its first walkers only
    engine: str = 'auto'                 # 'vector' (stacked arrays, compiled; one walker
    #                                      too), 'loop' (one walker at a time, the component
    #                                      classes), 'auto' (if numba is installed: vector
    #                                      from 16 walkers up, and for one walker from
    #                                      60 000 steps)
    workers: int = 1                     # batch: processes to split the walkers over


THESIS_PAIRS = {26.0: 0.18, 36.0: 0.1125, 46.0: 0.0818}

TRACE_KEYS = ('t', 'x', 'y', 'alpha', 'xr', 'yr', 'alphar', 'ex', 'ey', 'ea', 'tau_r', 'tau_l',
              'w_r', 'w_l', 'west_r', 'west_l', 'wd_r', 'wd_l', 'theta1', 'theta2', 'theta3',
              'load_mass', 'cg_offset', 'ox', 'oy', 'oa')


def thesis_cg(load):
    """Return the CG offset of a thesis (m_c, d) pair, or d = 4.14/m_c scaled between them."""
    return THESIS_PAIRS.get(float(load), 36.0 * 0.1125 / float(load))


def _split_gains(gains):
    groups = {}
    for name, specs in (('backstepping', BACKSTEPPING), ('dynamic', DYNAMIC),
                        ('pi', PI_BASELINE), ('observer', OBSERVER), ('rls', RLS)):
        keys = {s.name for s in specs}
        groups[name] = check_all(specs, {k: v for k, v in gains.items() if k in keys})
    known = set().union(*({s.name for s in sp} for sp in
                          (BACKSTEPPING, DYNAMIC, PI_BASELINE, OBSERVER, RLS)))
    for k in gains:
        if k not in known:
            raise ParameterError(f"unknown gain '{k}'; known: {', '.join(sorted(known))}")
    return groups


class Result:
    """Metrics, traces and final estimates of one run."""

    def __init__(self, metrics, traces, config, messages):
        self.metrics, self.traces, self.config, self.messages = metrics, traces, config, messages


# ------------------------------------------------------------------------------ validation
_SIM_SPECS = {s.name: s for s in SIM}
_FIELD_SPECS = {
    'rate': Spec('rate', 1000.0, 'inner loop rate (Hz)', 0.0, 1e6, min_exclusive=True),
    'outer_rate': Spec('outer_rate', 100.0, 'backstepping rate (Hz)', 0.0, 1e6,
                       min_exclusive=True),
    'noise': _SIM_SPECS['position_noise'],
    'noise_model': _SIM_SPECS['noise_model'],
    'counts_per_rev': _SIM_SPECS['encoder_counts_per_rev'],
    'transient': Spec('transient', 20.0, 'metrics skip the first seconds', 0.0, 1e9),
    'preroll': Spec('preroll', 1.0, 'rest before t = 0 (s)', 0.0, 600.0),
    'anchor_time': Spec('anchor_time', 0.5, 'odometry anchor window (s)', 0.0, 600.0),
    'record_every': Spec('record_every', 0.01, 'trace period (s)', 0.0, 1e9),
    'record_walkers': Spec('record_walkers', 64, 'walkers with traces', 0, 1_000_000),
    'engine': Spec('engine', 'auto', 'batch engine', choices=('auto', 'vector', 'loop')),
    'workers': Spec('workers', 1, 'processes for a batch', 1, 256),
}


def _field(cfg, name):
    value = getattr(cfg, name)
    if isinstance(value, np.generic):
        value = value.item()
    try:
        return _FIELD_SPECS[name].check(value)
    except ParameterError:
        raise ParameterError(f"simulation setting '{name}' = {value!r} is invalid: allowed "
                             f'{_FIELD_SPECS[name].range_text()}') from None


def _numbers(name, value, lo, hi):
    try:
        a = np.atleast_1d(np.asarray(value, dtype=float))
    except (TypeError, ValueError):
        raise ParameterError(f"simulation setting '{name}' = {value!r} is not a number or a "
                             f'list of numbers') from None
    if a.ndim != 1 or a.size == 0 or not np.all(np.isfinite(a)) or np.any(a < lo) \
            or np.any(a > hi):
        raise ParameterError(f"simulation setting '{name}' = {value!r} is invalid: allowed "
                             f'numbers in [{lo:g}, {hi:g}] (one, or one per walker)')
    return a


class _Setup:
    """The validated configuration of one run (shared by the one-walker and batch runners)."""

    def __init__(self, cfg):
        self.cfg = cfg
        if cfg.controller not in ('pd', 'smc', 'pi'):
            raise ParameterError(f"simulation setting 'controller' = {cfg.controller!r} is "
                                 f"invalid: allowed 'pd', 'smc', 'pi'")
        if cfg.observer not in ('none', 'smo', 'hgo', 'differentiator'):
            raise ParameterError(f"simulation setting 'observer' = {cfg.observer!r} is "
                                 f"invalid: allowed 'none', 'smo', 'hgo', 'differentiator'")
        if cfg.pose_source not in ('odometry', 'truth'):
            raise ParameterError(f"simulation setting 'pose_source' = {cfg.pose_source!r} is "
                                 f"invalid: allowed 'odometry', 'truth'")
        for name in ('adaptive',):
            if not isinstance(getattr(cfg, name), bool):
                raise ParameterError(f"simulation setting '{name}' = {getattr(cfg, name)!r} "
                                     f'is invalid: allowed True, False')
        if cfg.identify is not None and not isinstance(cfg.identify, bool):
            raise ParameterError(f"simulation setting 'identify' = {cfg.identify!r} is invalid: "
                                 f'allowed None, True, False')
        v = {k: _field(cfg, k) for k in _FIELD_SPECS}
        self.rate, self.outer_rate = v['rate'], v['outer_rate']
        if self.outer_rate > self.rate:
            raise ParameterError(f"simulation setting 'outer_rate' = {cfg.outer_rate!r} is "
                                 f"invalid: must not exceed 'rate' = {cfg.rate!r}")
        self.noise, self.noise_model, self.counts = v['noise'], v['noise_model'], \
            v['counts_per_rev']
        self.transient, self.preroll, self.anchor_time = (v['transient'], v['preroll'],
                                                          v['anchor_time'])
        self.record_every, self.record_walkers = v['record_every'], v['record_walkers']
        self.engine, self.workers = v['engine'], v['workers']
        if cfg.adaptive and cfg.controller == 'pi':
            raise ParameterError("simulation setting 'adaptive' needs a model-based controller "
                                 "(pd or smc), not 'pi'")
        self.g = _split_gains(dict(cfg.gains))
        self.walker = WalkerParams.from_dict(cfg.walker)
        try:
            self.traj = make_trajectory(cfg.trajectory, **dict(cfg.trajectory_params))
        except ValueError as e:
            raise ParameterError(str(e)) from None
        if cfg.duration is None:
            self.duration = float(self.traj.default_duration)
        else:
            self.duration = float(_numbers('duration', cfg.duration, 0.0, 1e7)[0])
        if not (self.duration > 0 and np.ndim(cfg.duration) == 0):
            raise ParameterError(f"simulation setting 'duration' = {cfg.duration!r} is invalid: "
                                 f'must be one number > 0 (s)')
        if cfg.initial_pose is None:
            self.pose0 = tuple(float(p) for p in self.traj.default_start_pose)
        else:
            p = _numbers('initial_pose', cfg.initial_pose, -1e6, 1e6)
            if p.size != 3:
                raise ParameterError(f"simulation setting 'initial_pose' = {cfg.initial_pose!r} "
                                     f'is invalid: need [x, y, alpha]')
            self.pose0 = tuple(float(q) for q in p)
        ranges = {sp.name: (sp.min, sp.max) for sp in WALKER}
        loads = _numbers('load_mass', cfg.load_mass, *ranges['load_mass'])
        seeds = np.atleast_1d(np.asarray(cfg.seed))
        if seeds.ndim != 1 or seeds.size == 0 or not all(
                isinstance(s, (int, np.integer)) and not isinstance(s, (bool, np.bool_))
                and 0 <= s <= 2 ** 31 - 1 for s in seeds.tolist()):
            raise ParameterError(f"simulation setting 'seed' = {cfg.seed!r} is invalid: allowed "
                                 f'integers in [0, 2147483647] (one, or one per walker)')
        self.batched = loads.size > 1 or seeds.size > 1 or np.ndim(cfg.load_mass) > 0 \
            or np.ndim(cfg.seed) > 0
        sizes = {n for n in (loads.size, seeds.size) if n > 1}
        if len(sizes) > 1:
            raise ParameterError(f"simulation settings 'load_mass' ({loads.size} values) and "
                                 f"'seed' ({seeds.size} values) need the same length")
        B = max(loads.size, seeds.size)
        if cfg.cg_offset is None:
            cgs = np.array([thesis_cg(m) for m in loads])
            lo, hi = ranges['cg_offset']
            if np.any(cgs < lo) or np.any(cgs > hi):
                raise ParameterError(f"simulation setting 'load_mass' = {cfg.load_mass!r}: the "
                                     f'default CG offset 4.05/m_c leaves [{lo:g}, {hi:g}] m; '
                                     f"give 'cg_offset'")
        else:
            cgs = _numbers('cg_offset', cfg.cg_offset, *ranges['cg_offset'])
            if cgs.size not in (1, B, loads.size):
                raise ParameterError(f"simulation setting 'cg_offset' has {cgs.size} values for "
                                     f'{B} walkers')
        loads, cgs = np.broadcast_to(loads, (B,)).copy(), np.broadcast_to(cgs, (B,)).copy()
        self.seeds = [int(s) for s in np.broadcast_to(seeds, (B,))]
        # (each load and CG offset was checked against the walker.load_mass/cg_offset ranges)
        self.B = B if self.batched else None
        self.loads, self.cgs = loads, cgs
        if self.batched:
            self.true_walker = self.walker.with_load(loads, cgs)
        else:
            self.true_walker = self.walker.with_load(float(loads[0]), float(cgs[0]))
        self.true_model = self.true_walker.model()
        self.nominal = self.walker.model()
        self.dt = 1.0 / self.rate
        self.n_steps = int(round(self.duration * self.rate))
        self.n_outer = max(1, int(round(self.rate / self.outer_rate)))
        self.dt_outer = self.n_outer * self.dt
        self.n_pre = int(round(self.preroll * self.rate))
        self.r, self.L = self.walker.wheel_radius, self.walker.half_track
        self.identify = cfg.adaptive if cfg.identify is None else cfg.identify
        self.pose_truth = cfg.pose_source == 'truth'
        self.rec_every = (int(round(self.record_every * self.rate))
                          if self.record_every > 0 else 0)
        if self.rec_every == 0 and self.record_every > 0:
            self.rec_every = 1
        self.messages = []
        d = self.g['dynamic']
        self.smc_eps = d['smc_epsilon']
        if cfg.controller == 'smc':
            self.smc_eps, msg = check_smc_rate(d['smc_k1'], d['smc_epsilon'], self.dt,
                                               d['smc_rate_policy'], d['smc_lambda'])
            if msg:
                self.messages.append(msg)
        ref = self.traj.sample(np.arange(self.n_steps) * self.dt)
        self.ref = ref

    def controller(self, model):
        if self.cfg.controller == 'pi':
            p = self.g['pi']
            return PIBaseline(p['pi_kp'], p['pi_ki'], self.walker.torque_limit)
        d = self.g['dynamic']
        return ComputedTorque(model, self.cfg.controller, d['kp'], d['kd'], d['smc_lambda'],
                              d['smc_k1'], self.smc_eps, self.walker.torque_limit)

    def result(self, metrics, rls, est, traces, wall):
        identified = None if rls is None else (est[3], est[4])
        res = metrics.result(identified, wall)
        res['sim_time_s'] = self.duration
        if rls is not None:
            res['identified_theta'] = [np.asarray(v).tolist() for v in est[:3]]
            res['true_theta'] = [np.asarray(v).tolist() for v in self.true_walker.theta()]
        return Result(res, traces, self.cfg, list(self.messages))


VECTOR_FROM = 16     # 'auto' engine: below this many walkers one-at-a-time loops are faster
# 'auto', one walker: the compiled loop from this many steps, where its set-up (~0.6 s to
# load it in a new process) costs less than it saves (~10 µs a step)
ONE_COMPILED_FROM = 60_000


def one_walker_engine(setup):
    """Return the engine that runs one walker: 'vector' (compiled) or 'loop' (classes)."""
    if setup.engine != 'auto':
        return setup.engine
    return 'vector' if setup.n_pre + setup.n_steps >= ONE_COMPILED_FROM and compiled() \
        else 'loop'


def compiled():
    """Return whether numba compiles the vector engine's loops (else 'auto' loops)."""
    from . import fused
    return fused.available()


def simulate(cfg, progress=None):
    """
    Run one closed-loop simulation (or a batch). Returns a :class:`Result`.

    ``progress(t, duration)``, if given, is called about twice a second of wall time.
    Invalid settings raise :class:`~iwalker_ros.core.params.ParameterError` naming them.
    A batch gives every metric as a list (one value per walker) and traces shaped
    (samples, walkers).
    """
    setup = _Setup(cfg)
    if not setup.batched:
        if one_walker_engine(setup) == 'vector':
            return _one_compiled(cfg, progress)
        return _run_one(setup, progress)
    t0 = time.perf_counter()
    workers = min(setup.workers, setup.B)
    if workers > 1:
        res = _run_workers(setup, workers, progress)
    elif setup.engine == 'vector' or (setup.engine == 'auto' and setup.B >= VECTOR_FROM
                                      and compiled()):
        res = _run_batch(setup, progress)
    else:
        res = _run_loops(setup, progress)
    res.metrics['wall_time_s'] = time.perf_counter() - t0
    return res


def _one_compiled(cfg, progress):
    """One walker through the compiled vector engine: a batch of one, given back as one."""
    res = simulate(replace(cfg, load_mass=[cfg.load_mass], seed=[cfg.seed],
                           cg_offset=None if cfg.cg_offset is None else [cfg.cg_offset]),
                   progress)
    metrics = {k: ([x[0] for x in v] if k in ('identified_theta', 'true_theta') else
                   v[0] if isinstance(v, list) else v) for k, v in res.metrics.items()}
    traces = {k: v[:, 0] if v.ndim == 2 else v for k, v in res.traces.items()}
    return Result(metrics, traces, cfg, res.messages)


def _sub_config(cfg, idx, **changes):
    """Return the configuration of the walkers idx of a batch (or of one walker)."""
    S = _Setup(cfg)
    one = len(idx) == 1 and 'batch' not in changes
    changes.pop('batch', None)
    pick = (lambda a: float(a[idx[0]])) if one else (lambda a: [float(a[i]) for i in idx])
    seeds = S.seeds[idx[0]] if one else [S.seeds[i] for i in idx]
    return replace(cfg, load_mass=pick(S.loads), cg_offset=pick(S.cgs), seed=seeds,
                   workers=1, **changes)


def _run_loops(S, progress):
    """Run a batch as one-walker runs (faster than the vector engine for a few walkers)."""
    parts = []
    for i in range(S.B):
        sub = _Setup(_sub_config(S.cfg, [i]))
        if progress is not None:
            def prog(t, d, i=i):
                progress((i * S.duration + t) / S.B, S.duration)
        else:
            prog = None
        parts.append(_run_one(sub, prog))
    return _merge(S, parts, [1] * S.B)


def _worker(args):
    cfg, idx = args
    sub = _sub_config(cfg, idx, batch=True)
    return simulate(sub)


def _run_workers(S, workers, progress):
    """Run a batch split over processes (each runs the vector engine or loops on its share)."""
    import concurrent.futures as cf
    import multiprocessing as mp
    groups = [list(g) for g in np.array_split(np.arange(S.B), workers) if len(g)]
    ctx = mp.get_context('fork') if 'fork' in mp.get_all_start_methods() else None
    with cf.ProcessPoolExecutor(len(groups), mp_context=ctx) as pool:
        futures = [pool.submit(_worker, (S.cfg, g)) for g in groups]
        t_last = time.perf_counter()
        while progress is not None and not all(f.done() for f in futures):
            cf.wait(futures, timeout=0.5)
            if time.perf_counter() - t_last > 0.5:
                progress(float('nan'), S.duration)
                t_last = time.perf_counter()
        parts = [f.result() for f in futures]
    return _merge(S, parts, [len(g) for g in groups])


def _merge(S, parts, sizes):
    """One batch Result from the Results of consecutive groups of walkers."""
    def as_list(v, n):
        if v is None:
            return [None] * n
        return list(v) if isinstance(v, list) else [v]

    metrics = {}
    for key in parts[0].metrics:
        if key in ('sim_time_s', 'wall_time_s'):
            metrics[key] = parts[0].metrics[key]
        elif key in ('identified_theta', 'true_theta'):
            cols = [np.asarray(p.metrics[key], dtype=float).reshape(3, -1) for p in parts]
            metrics[key] = np.concatenate(cols, axis=1).tolist()
        else:
            metrics[key] = [v for p, n in zip(parts, sizes) for v in as_list(p.metrics[key], n)]
    traces = {}
    for key in parts[0].traces:
        arrs = [p.traces[key] for p in parts if key in p.traces]
        if key in ('t', 'xr', 'yr', 'alphar'):
            traces[key] = arrs[0]
        else:
            cols = [a if a.ndim > 1 else a[:, None] for a in arrs]
            n = min(len(c) for c in cols)
            traces[key] = np.concatenate([c[:n] for c in cols], axis=1)[:, :S.record_walkers]
    messages = []
    for p in parts:
        messages += [m for m in p.messages if m not in messages]
    return Result(metrics, traces, S.cfg, messages)


def _bulk_errors(x, y, a, xr, yr, ar):
    """Position error |p_d − p| and heading error wrapped to [−π, π] (arrays)."""
    dx, dy = xr - x, yr - y
    pe = np.sqrt(dx * dx + dy * dy)
    d = ar - a
    he = d - (2.0 * math.pi) * np.rint(d * (0.5 / math.pi))
    return pe, he


# ------------------------------------------------------------------------------ one walker
def _run_one(S, progress):
    cfg, dt = S.cfg, S.dt
    plant = Plant(S.true_model, S.pose0)
    encoder = Encoder(S.counts, S.noise, S.noise_model, S.seeds[0])
    kin = Backstepping(**S.g['backstepping'])
    wref = WheelReference(S.r, S.L, S.g['dynamic']['max_reference_lead'])
    ctrl = S.controller(S.nominal)
    is_pi = cfg.controller == 'pi'
    obs = None if cfg.observer == 'none' else make_observer(cfg.observer, S.nominal,
                                                            **S.g['observer'])
    rls = RLSIdentifier(S.walker, **S.g['rls']) if S.identify else None
    adaptive = cfg.adaptive
    odom = DeadReckoning(S.r, S.L, S.pose0, anchor_time=S.anchor_time)
    st = plant.state
    measure = encoder.measure
    nominal_type = type(S.nominal)
    b, r, L = S.walker.motor_damping, S.r, S.L

    def identified():
        th = rls.theta_values
        m = nominal_type(th[0], th[1], th[2], b, r, L)
        ctrl.set_model(m)
        if obs is not None:
            obs.set_model(m)

    # pre-roll at rest (zero torque): the observer converges, the odometry anchors on it and
    # the identifier starts on a walker at rest (so its filters need no warm-up)
    for k in range(S.n_pre):
        yr, yl = measure(st[3], st[4])
        t = (k - S.n_pre) * dt
        vr = vl = 0.0
        if obs is None:
            odom.update(t, yr, yl)
        else:
            pr, pl, vr, vl = obs.update(yr, yl, 0.0, 0.0, dt)
            # anchor on the mean of the raw angles, then integrate the observer's
            odom.update(t, *((pr, pl) if odom.anchored else (yr, yl)))
        if rls is not None and rls.update(dt, yr, yl, vr, vl, 0.0, 0.0) and adaptive:
            identified()
        plant.step(0.0, 0.0, dt)

    ref = S.ref
    rx, ry, ra = ref.x.tolist(), ref.y.tolist(), ref.alpha.tolist()
    rv, rw = ref.v.tolist(), ref.omega.tolist()
    rs = _RefSample()
    metrics = Metrics(S.transient, S.walker.torque_limit)
    rec_every = S.rec_every
    rec = {k: [] for k in TRACE_KEYS}
    rows = []
    flush_every = 1 << 15
    tau_r = tau_l = 0.0
    errs = (0.0, 0.0, 0.0)
    obs_update = None if obs is None else obs.update
    odom_update = odom.update
    wref_advance = wref.advance
    torque = ctrl.torque
    plant_step = plant.step
    rls_update = None if rls is None else rls.update
    rows_append = rows.append
    pose_truth = S.pose_truth
    n_outer = S.n_outer
    t_wall = last_progress = time.perf_counter()
    k0 = 0
    for k in range(S.n_steps):
        t = k * dt
        x, y, a, er, el, wr, wl = st
        yr, yl = measure(er, el)
        if obs_update is None:
            pr, pl, vr, vl = yr, yl, wr, wl
        else:
            pr, pl, vr, vl = obs_update(yr, yl, tau_r, tau_l, dt)
        if pose_truth:
            ox, oy, oa = x, y, a
        else:
            ox, oy, oa = odom_update(t, pr, pl)
        if k % n_outer == 0:
            rs.x, rs.y, rs.alpha, rs.v, rs.omega = rx[k], ry[k], ra[k], rv[k], rw[k]
            v_d, w_d, errs = kin.command(ox, oy, oa, rs, S.dt_outer)
            wref.set_command(v_d, w_d, t)
        wheel_ref = wref_advance(pr, pl, dt)
        if is_pi:
            tau_r, tau_l, raw_r, raw_l = torque(wheel_ref, pr, pl, vr, vl, dt)
        else:
            tau_r, tau_l, raw_r, raw_l = torque(wheel_ref, pr, pl, vr, vl)
        if rls_update is not None and rls_update(dt, yr, yl, vr, vl, tau_r, tau_l) and adaptive:
            identified()
        rows_append((x, y, a, tau_r, tau_l, raw_r, raw_l, vr - wr, vl - wl))
        if rec_every and k % rec_every == 0:
            _record(rec, t, x, y, a, rx[k], ry[k], ra[k], errs, tau_r, tau_l, wr, wl, vr, vl,
                    wheel_ref, rls, (ox, oy, oa))
        plant_step(tau_r, tau_l, dt)
        if len(rows) == flush_every:
            _flush_one(metrics, rows, k0, S, obs is not None)
            k0, rows = k + 1, []
            rows_append = rows.append
        if progress is not None and (k & 1023) == 0:
            now = time.perf_counter()
            if now - last_progress > 0.5:
                progress(t, S.duration)
                last_progress = now
    if rows:
        _flush_one(metrics, rows, k0, S, obs is not None)
    wall = time.perf_counter() - t_wall
    est = rls.estimate() if rls is not None else None
    traces = {k: np.asarray(v) for k, v in rec.items() if v}
    return S.result(metrics, rls, est, traces, wall)


class _RefSample:
    __slots__ = ('x', 'y', 'alpha', 'v', 'omega')


def _flush_one(metrics, rows, k0, S, with_obs):
    a = np.array(rows)
    k1 = k0 + len(rows)
    t = np.arange(k0, k1) * S.dt
    pe, he = _bulk_errors(a[:, 0], a[:, 1], a[:, 2], S.ref.x[k0:k1], S.ref.y[k0:k1],
                          S.ref.alpha[k0:k1])
    if with_obs:
        metrics.add(t, pe, he, a[:, 3], a[:, 4], a[:, 5], a[:, 6], a[:, 7], a[:, 8])
    else:
        metrics.add(t, pe, he, a[:, 3], a[:, 4], a[:, 5], a[:, 6])


def _record(rec, t, x, y, a, xr, yr, ar, errs, tr, tl, wr, wl, vr, vl, wheel_ref, rls, odom):
    rec['t'].append(t)
    for k, v in (('x', x), ('y', y), ('alpha', a), ('xr', xr), ('yr', yr), ('alphar', ar),
                 ('ex', errs[0]), ('ey', errs[1]), ('ea', errs[2]), ('tau_r', tr), ('tau_l', tl),
                 ('w_r', wr), ('w_l', wl), ('west_r', vr), ('west_l', vl),
                 ('wd_r', wheel_ref[2]), ('wd_l', wheel_ref[3]), ('ox', odom[0]),
                 ('oy', odom[1]), ('oa', odom[2])):
        rec[k].append(np.copy(v) if isinstance(v, np.ndarray) else v)
    if rls is not None:
        est = rls.estimate()
        for k, v in zip(('theta1', 'theta2', 'theta3', 'load_mass', 'cg_offset'), est):
            rec[k].append(np.copy(v) if isinstance(v, np.ndarray) else v)


# ------------------------------------------------------------------------------ a batch
class _BatchPlant:
    """
    RK4 of (2.10)+(2.1) for B walkers in the modal coordinates S = ω_R + ω_L, D = ω_R − ω_L.

    With M̄ = [[θ1, θ2], [θ2, θ1]] the dynamics decouple into
    (θ1 + θ2) Ṡ = τ_R + τ_L − b S + θ3 c D² and (θ1 − θ2) Ḋ = τ_R − τ_L − b D − θ3 c D S
    (c = r/2L); RK4 is invariant under this linear change of variables. Per step only the wheel
    states are integrated (:func:`.fused.run`, into the arrays of this object); the RK4 stage
    states are kept so that the pose (x, y, α) is integrated afterwards, in bulk, with the same
    RK4 weights (:meth:`poses`).
    """

    def __init__(self, walker, B, pose0, n_buf, dt):
        from . import fused                # (numba, imported only for a batch)
        self._poses = fused.poses
        t1, t2, t3 = (np.broadcast_to(np.asarray(v, dtype=float), (B,)).copy()
                      for v in walker.theta())
        b, r, L = walker.motor_damping, walker.wheel_radius, walker.half_track
        c = r / (2.0 * L)
        mS, mD = t1 + t2, t1 - t2
        # Ṡ, Ḋ = M⁻¹ τ − β (S, D) + G (D², D S): the rows (M⁻¹, β, G) for (S, D)
        self.PL = np.stack([np.stack([1.0 / mS, 1.0 / mD]), np.stack([b / mS, b / mD]),
                            np.stack([t3 * c / mS, -t3 * c / mD])])
        self.r, self.L = r, L
        self.X = np.zeros((2, B))          # (S, D)
        self.PHI = np.zeros((2, B))        # (θ_R + θ_L, θ_R − θ_L)
        self.E = np.zeros((2, B))          # (θ_R, θ_L)
        self.TM = np.zeros((2, B))         # the last torque, (τ_R + τ_L, τ_R − τ_L)
        self.pose = tuple(np.full(B, float(v)) for v in pose0)
        self.buf = np.empty((n_buf, 4, 2, B))      # step, RK4 stage, (S, D), walker
        self.sums = np.empty((n_buf, 2, B))        # step, (ΔΦ_S, ΔΦ_D)
        self.n = 0
        self.w = np.array([1.0, 2.0, 2.0, 1.0]) * (dt / 6.0)     # the RK4 weights

    def poses(self, dt):
        """
        Integrate the pose over the buffered steps; returns (x, y, α) at each step start.

        :func:`.fused.poses`: RK4 for ṗ = (v cos α, v sin α, ω) at the stage states kept by
        :meth:`step`, in bulk.
        """
        n = self.n
        x0, y0, a0 = self.pose
        xs, ys, al = (np.empty((n + 1,) + a0.shape) for _ in range(3))
        cw = 0.5 * self.r / self.L
        self._poses(self.buf, self.sums, n, x0, y0, a0, cw, 0.5 * self.r, dt,
                    dt * abs(cw) * 50.0 > 2e-3, xs, ys, al)     # a rough bound of |δ| > 2e-3
        self.pose = (xs[-1].copy(), ys[-1].copy(), al[-1].copy())
        self.n = 0
        return xs[:-1], ys[:-1], al[:-1]


class _BatchOdometry:
    """
    :class:`~iwalker_ros.core.odometry.DeadReckoning` (anchored) for a batch, per block.

    In the wheel-angle sum P_S and difference P_D the dead reckoning (2.3) telescopes: after
    each sample α = α_0 + c_w (P_D − P_D,0) and the increment is (r/2) ΔP_S at the mid-heading
    α_0 + c_w ((P_D,k−1 + P_D,k)/2 − P_D,0) (:func:`.fused.dead_reckoning`); only the pose
    after a block of samples is returned.
    """

    def __init__(self, odom):
        from . import fused
        self._dead_reckoning = fused.dead_reckoning
        self.x, self.y, self.alpha = (np.array(v, dtype=float) for v in odom.pose())
        lr, ll = (np.asarray(v, dtype=float) for v in odom.last)
        self.S, self.D = lr + ll, lr - ll
        self.hr, self.cw = 0.5 * odom.r, 0.5 * odom.r / odom.L

    def update(self, P):
        """Advance over P: (n, 2, B) wheel angles (R, L) of n samples."""
        self._dead_reckoning(np.ascontiguousarray(P), self.S, self.D, self.x, self.y,
                             self.alpha, self.cw, self.hr)


def _run_batch(S, progress):
    from . import fused
    cfg, dt, B = S.cfg, S.dt, S.B
    r, L = S.r, S.L
    n_outer = S.n_outer
    # steps per block of bulk work: its (steps, walkers) arrays stay in the cache (~128 kB)
    block = max(4, min(64, 16384 // B))
    plant = _BatchPlant(S.true_walker, B, S.pose0, block, dt)
    # noise drawn ~1000 steps at a time (a call per walker), at most ~16 MB of it
    encoder = Encoder(S.counts, S.noise, S.noise_model, S.seeds,
                      block=max(64, min(1024, (1 << 20) // B)))
    q, has_noise = encoder.q, S.noise > 0.0
    no_noise = np.zeros((0, 2, 0))
    nom = S.nominal
    MOD, half_b = fused.model_rows(nom.theta1, nom.theta2, nom.theta3, nom.b, nom.r, nom.L,
                                   B), 0.5 * nom.b
    law = fused.LAWS[cfg.controller]
    d, p, kg = S.g['dynamic'], S.g['pi'], S.g['backstepping']
    G = fused.gains(kp=d['kp'], kd=d['kd'], lam=d['smc_lambda'], k1=d['smc_k1'],
                    inv_eps=1.0 / S.smc_eps, lim=S.walker.torque_limit,
                    max_lead=d['max_reference_lead'], pi_kp=p['pi_kp'], pi_ki=p['pi_ki'])
    KIN = np.array([kg['k_x'], kg['k_y'], kg['k_alpha'], kg['max_linear_speed'],
                    kg['max_angular_speed'], kg['max_linear_accel'], kg['max_angular_accel'],
                    S.dt_outer, r, L, 0.5 * r / L, 0.5 * r])
    integ = np.zeros((2, B))
    rls = RLSIdentifier(S.walker, batch=B, **S.g['rls']) if S.identify else None
    odom = DeadReckoning(r, L, S.pose0, anchor_time=S.anchor_time)
    # the observer (its state OB = (P, V, X)); 'none' passes the angles and the true velocity
    obs_kind = fused.OBSERVERS[cfg.observer]
    og = fused.observer_gains(None if cfg.observer == 'none' else make_observer(
        cfg.observer, S.nominal, **S.g['observer']), dt)
    OB = np.zeros((3, 2, B))
    P, V = OB[0], OB[1]
    Y = np.empty((2, B))
    nrec = min(B, S.record_walkers) if S.rec_every else 0
    bufs = {'tau': np.empty((block, 2, B)), 'raw': np.empty((block, 2, B))}
    if obs_kind:
        bufs['vel'] = np.empty((block, 2, B))
    for key, n in (('wd', 2), ('errs', 3), ('odom', 3)):
        bufs[key] = np.zeros((block, n, nrec))
    # the closed loop's state (fused.run)
    WD = np.zeros((2, B))            # η̇_d of the last command
    AD = np.zeros((2, B))            # its backward difference over the command interval
    ED = np.zeros((2, B))            # η_d (from the first step on)
    LAST = np.zeros((2, B))          # the last (v_d, ω_d), for the acceleration limits
    ERR = np.zeros((3, B))           # the tracking errors (3.1) of the last command
    OPU = np.zeros((3, B))           # the pose they were computed from
    SC = np.zeros(5)                 # (since, interval, t_cmd, has t_cmd, has last command)
    RS = np.zeros(4)                 # the identifier's clock
    REF = np.stack([S.ref.x, S.ref.y, S.ref.alpha, S.ref.v, S.ref.omega])
    none3, none2 = np.zeros((3, 0)), np.zeros((2, 0))
    od_buf = np.empty((0 if S.pose_truth else n_outer + 1, 2, B))
    empty = np.empty((0, 2, B))
    no_params = np.zeros(15)
    # the identifier's state in fused.run: empty until its filters run sample by sample
    F, TH, PB, EX, RP = np.zeros((0, 3, 6)), none3, np.zeros((3, 3, 0)), np.zeros(0), None
    started = False                  # the observer starts at the first measurement
    OPOSE, ODS = none3, none2        # the dead reckoning's (x, y, α) and (S, D)

    def noise_rows():
        """Rows of unit draws left for the steps (drawn anew when none are)."""
        if encoder._i >= encoder.block:
            encoder._draw()
        return encoder.block - encoder._i

    def steps(n, k, drive, n_od, pose_given=False, j=0):
        """Run n steps from k (fused.run); returns the odometry rows then in od_buf."""
        nonlocal started, F, TH, PB, EX, RP
        if has_noise:
            noise_rows()
        feed = rls is not None and rls.filters is not None
        if feed and RP is None:
            if rls._dt != dt:
                rls._set_dt(dt)
            rls._run_filters()            # from here on the filters run sample by sample
            rls._thb, rls._Pb = (np.ascontiguousarray(a) for a in (rls._thb, rls._Pb))
            # (the filter state walker by walker while the loop runs; rls sees it by a view)
            F = np.ascontiguousarray(rls.filters.transpose(2, 0, 1))
            rls.filters = F.transpose(1, 2, 0)
            TH, PB, EX, RP = rls._thb, rls._Pb, rls.excitation, fused.rls_params(rls)
        if feed:
            RS[:] = rls.time, rls.t_since, rls.update_period, rls.warmup
        n_od, ls = fused.run(
            n, k, drive, not started, pose_given, obs_kind, law, has_noise, q,
            encoder._buf if has_noise else no_noise, encoder.lo, encoder.span, encoder._i, Y,
            OB, og, MOD, half_b, dt, SC, WD, AD, ED, LAST, G, integ, KIN, REF, n_outer,
            od_buf if drive else empty, n_od, ODS, OPOSE,
            np.stack(plant.pose) if pose_given else none3, OPU, ERR, plant.PL, plant.X,
            plant.PHI, plant.E, plant.TM, plant.w, bufs['raw'], bufs['tau'],
            bufs.get('vel', empty), bufs['wd'], bufs['errs'], bufs['odom'], j, plant.buf,
            plant.sums, feed, bool(cfg.adaptive), F, TH, PB, EX, RP if feed else no_params, RS,
            nom.b, nom.r, nom.L)
        started = True
        if has_noise:
            encoder._i += n
        if feed:
            rls.time, rls.t_since = RS[0], RS[1]
            rls.updates += ls
        elif rls is not None:            # the identifier's first sample starts its filters
            rls.update_stacked(dt, Y, V, bufs['tau'][j] if drive else np.zeros((2, B)))
        return n_od

    # pre-roll at rest (zero torque), as in the one-walker runner (the plant does not move):
    # the odometry anchors on the raw angles, then integrates the observer's
    n_pre = S.n_pre
    pre_t = (np.arange(n_pre) - n_pre) * dt
    n_raw = 0
    while n_raw < n_pre and not pre_t[n_raw] - pre_t[0] >= S.anchor_time:
        n_raw += 1
    # the odometry takes the pre-roll in chunks: the anchoring window sample by sample, then
    # (observer angles) in bulk
    m_anchor = min(n_pre, n_raw + 1)
    pre_in = np.empty((block, 2, B))
    fast_odom = None
    j = k0 = 0
    for k in range(n_pre):
        steps(1, k - n_pre, False, 0)
        np.copyto(pre_in[j], P if k > n_raw else Y)
        j += 1
        if j == block or k + 1 == m_anchor or k + 1 == n_pre:
            if fast_odom is None:
                odom.update_series(pre_t[k0:k + 1], pre_in[:j, 0], pre_in[:j, 1])
                if odom.anchored:
                    fast_odom = _BatchOdometry(odom)
            else:
                fast_odom.update(pre_in[:j])
            j, k0 = 0, k + 1
    if fast_odom is not None:
        OPOSE = np.stack([fast_odom.x, fast_odom.y, fast_odom.alpha])
        ODS = np.stack([fast_odom.S, fast_odom.D])
    elif not S.pose_truth:
        # the odometry anchors after the pre-roll: that phase runs walker by walker
        return _run_loops(S, progress)

    metrics = Metrics(S.transient, S.walker.torque_limit)
    rec = {k: [] for k in TRACE_KEYS}
    rec_rls = bool(nrec and rls is not None)
    n_steps = S.n_steps
    j = k0 = k = n_od = 0
    t_wall = last_progress = time.perf_counter()
    # Python runs between the steps only the bulk work of a block and the recording
    while k < n_steps:
        if j == block or (S.pose_truth and j and k % n_outer == 0):
            _flush_batch(metrics, plant, S, k0, j, bufs, rec, nrec)
            k0, j = k, 0
        n = min(n_steps - k, block - j)
        if S.pose_truth:                 # each outer step starts with the pose of the flush
            n = min(n, n_outer - k % n_outer)
        if has_noise:
            n = min(n, noise_rows())
        if rec_rls:
            n = min(n, (-k) % S.rec_every + 1)
        if rls is not None and rls.filters is None:
            n = 1
        n_od = steps(n, k, True, n_od, S.pose_truth and k % n_outer == 0, j)
        k += n
        j += n
        plant.n = j
        if rec_rls and (k - 1) % S.rec_every == 0:
            for key, v in zip(('theta1', 'theta2', 'theta3', 'load_mass', 'cg_offset'),
                              rls.estimate()):
                rec[key].append(np.array(v[:nrec]))
        if progress is not None:
            now = time.perf_counter()
            if now - last_progress > 0.5:
                progress(k * dt, S.duration)
                last_progress = now
    if j:
        _flush_batch(metrics, plant, S, k0, j, bufs, rec, nrec)
    wall = time.perf_counter() - t_wall
    est = rls.estimate() if rls is not None else None
    traces = {k: np.concatenate(v) if k not in _RLS_KEYS else np.asarray(v)
              for k, v in rec.items() if v}
    return S.result(metrics, rls, est, traces, wall)


_RLS_KEYS = ('theta1', 'theta2', 'theta3', 'load_mass', 'cg_offset')


def _flush_batch(metrics, plant, S, k0, n, bufs, rec, nrec):
    """Poses, metrics and traces of the n buffered steps k0 .. k0 + n − 1."""
    st = plant.buf[:n, 0].transpose(1, 0, 2)          # (2, n, B) state (S, D) at step start
    xs, ys, als = plant.poses(S.dt)
    k1 = k0 + n
    ref = S.ref
    pe, he = _bulk_errors(xs, ys, als, ref.x[k0:k1, None], ref.y[k0:k1, None],
                          ref.alpha[k0:k1, None])
    tau, raw = bufs['tau'][:n], bufs['raw'][:n]
    t = np.arange(k0, k1) * S.dt
    W = None
    if 'vel' in bufs or nrec:
        W = 0.5 * np.stack([st[0] + st[1], st[0] - st[1]], axis=1)
    if 'vel' in bufs:
        ve = bufs['vel'][:n] - W
        metrics.add(t, pe, he, tau[:, 0], tau[:, 1], raw[:, 0], raw[:, 1], ve[:, 0], ve[:, 1])
    else:
        metrics.add(t, pe, he, tau[:, 0], tau[:, 1], raw[:, 0], raw[:, 1])
    if not nrec:
        return
    sel = np.nonzero(np.arange(k0, k1) % S.rec_every == 0)[0]
    if not sel.size:
        return
    m = slice(0, nrec)
    west = bufs['vel'][:n] if 'vel' in bufs else W
    errs, od, wd = bufs['errs'][:n], bufs['odom'][:n], bufs['wd'][:n]
    for key, v in (('t', t), ('x', xs[:, m]), ('y', ys[:, m]), ('alpha', als[:, m]),
                   ('xr', ref.x[k0:k1]), ('yr', ref.y[k0:k1]), ('alphar', ref.alpha[k0:k1]),
                   ('ex', errs[:, 0]), ('ey', errs[:, 1]), ('ea', errs[:, 2]),
                   ('tau_r', tau[:, 0, m]), ('tau_l', tau[:, 1, m]),
                   ('w_r', W[:, 0, m]), ('w_l', W[:, 1, m]),
                   ('west_r', west[:, 0, m]), ('west_l', west[:, 1, m]),
                   ('wd_r', wd[:, 0]), ('wd_l', wd[:, 1]),
                   ('ox', od[:, 0]), ('oy', od[:, 1]), ('oa', od[:, 2])):
        rec[key].append(np.array(v[sel]))
