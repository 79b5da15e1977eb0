"""
``iwalker sim``: the closed-loop simulation with the core alone (no ROS).

One walker prints a table of the metrics of DESIGN section 6 (``--json``: one JSON object with
those keys, SI units); ``--batch N`` simulates N walkers with loads spread over 26-46 kg (or
±10 kg around ``--load-mass``) and seeds seed .. seed+N-1 and prints the mean, p95 and worst of
every metric; ``--plot DIR`` writes the thesis-style figures. Bad values exit with status 2 and
a message naming the flag.
"""
import argparse
import json
import math
import os
import sys
import time

import numpy as np

from .core.params import (BACKSTEPPING, DYNAMIC, OBSERVER, ParameterError, PI_BASELINE, RLS,
                          SIM)

TRAJECTORIES = ('straight', 'figure_eight', 'circle', 'waypoints')
SPREAD_KG = 10.0               # --batch: loads spread ±10 kg around --load-mass (26-46 kg)
_SIM = {s.name: s for s in SIM}
_GAINS = {s.name: s for specs in (BACKSTEPPING, DYNAMIC, PI_BASELINE, OBSERVER, RLS)
          for s in specs}
# keys of the per-node YAML sections that are not gains but choices of the simulation
_CHOICES = {'control_law': 'controller', 'observer': 'observer', 'adaptive': 'adaptive'}


class UsageError(Exception):
    """A bad command-line value; the message names the flag."""


def _number(flag, lo=None, hi=None, lo_open=False, kind=float):
    """Make an argparse type: a finite number in a range, with a message naming the flag."""
    def parse(text):
        try:
            v = kind(text)
        except ValueError:
            what = 'an integer' if kind is int else 'a number'
            raise argparse.ArgumentTypeError(f'{text!r} is not {what}')
        if kind is float and not math.isfinite(v):
            raise argparse.ArgumentTypeError(f'{text!r} is not finite')
        low_bad = lo is not None and (v < lo or (lo_open and v == lo))
        if low_bad or (hi is not None and v > hi):
            left = '(' if lo_open else '['
            raise argparse.ArgumentTypeError(
                f'{text} is out of range: allowed {left}{lo if lo is not None else "-inf"}, '
                f'{hi if hi is not None else "inf"}]')
        return v
    parse.__name__ = flag
    return parse


AUTO_WORKERS_FROM = 200       # --workers auto: one process per CPU from this many walkers


def _workers(text):
    if text == 'auto':
        return text
    return _number('--workers', 1, 256, kind=int)(text)


def auto_workers(batch):
    """Count the processes for ``--workers auto``: one per usable CPU (at most 8)."""
    if not batch or batch < AUTO_WORKERS_FROM:
        return 1
    try:
        cpus = len(os.sched_getaffinity(0))
    except AttributeError:
        cpus = os.cpu_count() or 1
    return max(1, min(8, cpus, batch))


def _spec_type(spec):
    return _number(spec.name, spec.min, spec.max, spec.min_exclusive,
                   int if isinstance(spec.default, int) else float)


def build_parser():
    p = argparse.ArgumentParser(
        prog='iwalker sim', description='Closed-loop simulation of the walker with the control '
        'core alone (no ROS): trajectory -> backstepping -> computed torque -> RK4 plant.')
    p.add_argument('--trajectory', choices=TRAJECTORIES, default='figure_eight',
                   help='reference (default figure_eight, one period = 251.3 s)')
    p.add_argument('--controller', choices=('pd', 'smc', 'pi'), default=None,
                   help='dynamic controller: computed-torque PD or SMC, or the model-free PI '
                   'baseline (default smc)')
    p.add_argument('--observer', choices=('none', 'smo', 'hgo', 'differentiator'), default=None,
                   help='velocity observer; none = state feedback (default none)')
    p.add_argument('--adaptive', action=argparse.BooleanOptionalAction, default=None,
                   help='use the RLS-identified model in the controller and observer')
    p.add_argument('--identify', action='store_true',
                   help='run the RLS identifier without feeding it back')
    p.add_argument('--load-mass', type=_spec_type(_SIM['load_mass']), default=None,
                   metavar='KG', help='true load m_c of the simulated walker (default 46)')
    p.add_argument('--cg-offset', type=_spec_type(_SIM['cg_offset']), default=None,
                   metavar='M', help='true CG offset d (default: the thesis pair of the load, '
                   '26/0.18, 36/0.1125, 46/0.0818, else 4.05/m_c)')
    p.add_argument('--duration', type=_number('--duration', 0.0, 1e6, True), default=None,
                   metavar='S', help="simulated seconds (default: the trajectory's)")
    p.add_argument('--rate', type=_number('--rate', 0.0, 1e5, True), default=None,
                   metavar='HZ', help='inner (torque) loop rate (default 1000)')
    p.add_argument('--outer-rate', type=_number('--outer-rate', 0.0, 1e5, True), default=None,
                   metavar='HZ', help='backstepping (kinematic) loop rate (default 100)')
    p.add_argument('--noise', type=_spec_type(_SIM['position_noise']), default=None,
                   metavar='RAD', help='encoder angle noise amplitude per sample (default 0)')
    p.add_argument('--noise-model', choices=('uniform', 'gaussian'), default=None)
    p.add_argument('--encoder-counts', type=_spec_type(_SIM['encoder_counts_per_rev']),
                   default=None, metavar='N', help='encoder counts per revolution (0 = ideal)')
    p.add_argument('--seed', type=_spec_type(_SIM['seed']), default=None,
                   help='noise seed (default 1; --batch uses seed .. seed+N-1)')
    p.add_argument('--pose-source', choices=('odometry', 'truth'), default='odometry',
                   help='pose fed to the kinematic law: dead reckoning as on the robot '
                   '(default) or the true pose as in the thesis')
    p.add_argument('--transient', type=_number('--transient', 0.0, 1e9), default=20.0,
                   metavar='S', help='metrics ignore the first seconds (default 20)')
    p.add_argument('--gain', action='append', default=[], metavar='KEY=VALUE',
                   help='set a controller/observer/RLS gain by its parameter name, e.g. '
                   'hgo_epsilon=0.2 or smc_rate_policy=refuse (repeatable)')
    p.add_argument('--params-file', metavar='YAML',
                   help='read walker.*, gains and sim.* from a ROS parameter file such as '
                   'config/iwalker.yaml (flags override it)')
    p.add_argument('--batch', type=_number('--batch', 1, 1_000_000, kind=int), default=None,
                   metavar='N', help='Monte Carlo: N walkers, loads spread over 26-46 kg (or '
                   f'±{SPREAD_KG:g} kg around --load-mass), seeds seed..seed+N-1')
    p.add_argument('--workers', type=_workers, default='auto', metavar='N',
                   help='processes to spread a --batch over (default auto: one per CPU for '
                   f'{AUTO_WORKERS_FROM} walkers or more, else 1)')
    p.add_argument('--engine', choices=('auto', 'vector', 'loop'), default='auto',
                   help='vector: the compiled loop (numba; one walker too, after ~0.6 s of '
                   'set-up), loop: walker by walker through the component classes; auto: '
                   'vector for batches of 16 or more and for one walker from 60 000 steps, '
                   'else loop')
    p.add_argument('--json', action='store_true', help='print one JSON object (SI units)')
    p.add_argument('--plot', metavar='DIR', help='write PNG figures to DIR')
    p.add_argument('--quiet', action='store_true', help='no progress on stderr')
    return p


# ----------------------------------------------------------------------------- parameters
def read_params_file(path):
    """
    walker.*, gains, sim.* and the choices from a ROS 2 parameter YAML file.

    Every section's ``ros__parameters`` is read (``/**`` first, then the node sections);
    keys that mean nothing to the simulation (rates, timeouts, topic options) are ignored.
    """
    import yaml

    from .config import flatten
    try:
        with open(path) as f:
            doc = yaml.safe_load(f) or {}
    except OSError as e:
        raise UsageError(f'--params-file {path}: {e.strerror}') from None
    except yaml.YAMLError as e:
        raise UsageError(f'--params-file {path}: not valid YAML ({e})') from None
    if not isinstance(doc, dict):
        raise UsageError(f'--params-file {path}: expected a mapping of node sections')
    walker, gains, sim, choices = {}, {}, {}, {}
    sections = sorted(doc.items(), key=lambda kv: kv[0] != '/**')
    for name, section in sections:
        if not isinstance(section, dict):
            continue
        params = section.get('ros__parameters', {})
        if not isinstance(params, dict):
            raise UsageError(f'--params-file {path}: {name}.ros__parameters is not a mapping')
        for key, value in flatten(params).items():
            if key.startswith('walker.'):
                walker[key[len('walker.'):]] = value
            elif key.startswith('sim.'):
                sim[key[len('sim.'):]] = value
            elif key in _CHOICES:
                choices[_CHOICES[key]] = value
            elif key in _GAINS:
                gains[key] = value
    return walker, gains, sim, choices


def _parse_gains(items):
    gains = {}
    for item in items:
        key, sep, text = item.partition('=')
        key = key.strip()
        if not sep or not key:
            raise UsageError(f'--gain {item!r}: expected KEY=VALUE')
        if key not in _GAINS:
            raise UsageError(f'--gain {key}: unknown gain; known: {", ".join(sorted(_GAINS))}')
        default = _GAINS[key].default
        if isinstance(default, bool):
            if text.lower() not in ('true', 'false'):
                raise UsageError(f'--gain {key}={text}: expected true or false')
            gains[key] = text.lower() == 'true'
        elif isinstance(default, str):
            gains[key] = text
        else:
            try:
                gains[key] = float(text) if not isinstance(default, int) else int(text)
            except ValueError:
                raise UsageError(f'--gain {key}={text}: not a number') from None
        try:
            _GAINS[key].check(gains[key])
        except ParameterError as e:
            raise UsageError(f'--gain {key}: {e}') from None
    return gains


def make_config(args):
    """Return the SimConfig (and the list of loads for --batch) the parsed arguments describe."""
    from .core.sim import SimConfig, thesis_cg
    walker, gains, sim, choices = ({}, {}, {}, {}) if not args.params_file else \
        read_params_file(args.params_file)
    gains.update(_parse_gains(args.gain))
    controller = args.controller or choices.get('controller') or 'smc'
    observer = args.observer or choices.get('observer') or 'none'
    adaptive = args.adaptive
    if adaptive is None:
        adaptive = bool(choices.get('adaptive', False))
    if adaptive and controller == 'pi':
        raise UsageError('--adaptive needs --controller pd or smc (the PI baseline has no '
                         'model to adapt)')
    load = args.load_mass if args.load_mass is not None else sim.get('load_mass', 46.0)
    cg = args.cg_offset if args.cg_offset is not None else sim.get('cg_offset')
    if args.load_mass is not None and args.cg_offset is None:
        cg = None                       # the thesis pair of the load given on the command line
    noise = args.noise if args.noise is not None else sim.get('position_noise', 0.0)
    seed = args.seed if args.seed is not None else sim.get('seed', 1)
    counts = args.encoder_counts if args.encoder_counts is not None else \
        sim.get('encoder_counts_per_rev', 0)
    noise_model = args.noise_model or sim.get('noise_model', 'uniform')
    for key, value in (('load_mass', load), ('position_noise', noise), ('seed', seed),
                       ('encoder_counts_per_rev', counts), ('noise_model', noise_model)):
        try:
            _SIM[key].check(value)
        except ParameterError as e:
            raise UsageError(f'--params-file sim.{key}: {e}') from None
    if cg is not None:
        try:
            _SIM['cg_offset'].check(cg)
        except ParameterError as e:
            raise UsageError(f'--params-file sim.cg_offset: {e}') from None
    loads, seeds = load, seed
    if args.batch is not None:
        n = args.batch
        if args.load_mass is None:
            lo, hi = 26.0, 46.0
        else:
            lo = max(_SIM['load_mass'].min, load - SPREAD_KG)
            hi = min(_SIM['load_mass'].max, load + SPREAD_KG)
        loads = np.linspace(lo, hi, n) if n > 1 else np.array([0.5 * (lo + hi)])
        seeds = [int(seed) + i for i in range(n)]
        if cg is None:
            cg = [thesis_cg(m) for m in loads]
        loads = loads.tolist()
        if seeds[-1] > _SIM['seed'].max:
            raise UsageError(f'--seed {seed} + --batch {n} exceeds the largest seed '
                             f'{_SIM["seed"].max}')
    record = 0.01 if args.plot else 0.0
    cfg = SimConfig(trajectory=args.trajectory, controller=controller, observer=observer,
                    adaptive=adaptive, identify=True if args.identify else None,
                    load_mass=loads, cg_offset=cg, duration=args.duration,
                    rate=args.rate or 1000.0, outer_rate=args.outer_rate or 100.0,
                    noise=noise, noise_model=noise_model, counts_per_rev=counts, seed=seeds,
                    pose_source=args.pose_source, transient=args.transient, walker=walker,
                    gains=gains, record_every=record, record_walkers=8, engine=args.engine,
                    workers=auto_workers(args.batch) if args.workers == 'auto' else args.workers)
    if args.outer_rate is not None and args.rate is None and args.outer_rate > 1000.0:
        raise UsageError(f'--outer-rate {args.outer_rate:g} exceeds --rate (1000)')
    if args.outer_rate and args.rate and args.outer_rate > args.rate:
        raise UsageError(f'--outer-rate {args.outer_rate:g} exceeds --rate {args.rate:g}')
    return cfg


# ----------------------------------------------------------------------------- output
ROWS = (  # key, label, scale, unit
    ('rms_position_error_m', 'RMS position error', 1e3, 'mm'),
    ('max_position_error_m', 'max position error', 1e3, 'mm'),
    ('final_position_error_m', 'final position error', 1e3, 'mm'),
    ('rms_heading_error_rad', 'RMS heading error', 1e3, 'mrad'),
    ('max_abs_torque_nm', 'max |torque|', 1.0, 'N m'),
    ('torque_saturation_fraction', 'torque saturated', 100.0, '% of samples'),
    ('torque_total_variation_nm_per_s', 'torque variation (chattering)', 1.0, 'N m/s'),
    ('observer_rms_velocity_error_rad_s', 'observer RMS velocity error', 1.0, 'rad/s'),
    ('identified_load_mass_kg', 'identified load mass', 1.0, 'kg'),
    ('identified_cg_offset_m', 'identified CG offset', 1e3, 'mm'),
)


def _fmt(v, scale):
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return '-'
    x = v * scale
    if x != 0 and (abs(x) >= 1e5 or abs(x) < 1e-3):
        return f'{x:.3e}'
    return f'{x:.4g}' if abs(x) >= 100 else f'{x:.3f}'


def describe(cfg):
    loads = np.atleast_1d(cfg.load_mass)
    what = (f'{cfg.trajectory}, {cfg.controller}'
            f'{" adaptive" if cfg.adaptive else ""}, observer {cfg.observer}, '
            f'noise {cfg.noise:g} rad, pose from {cfg.pose_source}, '
            f'{cfg.rate:g}/{cfg.outer_rate:g} Hz')
    if loads.size > 1:
        return what + f', {loads.size} walkers {loads.min():g}-{loads.max():g} kg'
    cg = cfg.cg_offset if cfg.cg_offset is not None else None
    from .core.sim import thesis_cg
    cg = thesis_cg(float(loads[0])) if cg is None else float(np.atleast_1d(cg)[0])
    return what + f', load {float(loads[0]):g} kg / {cg * 1e3:.1f} mm'


def table_one(m, cfg, messages):
    lines = [f'iwalker sim: {describe(cfg)}',
             f'simulated {m["sim_time_s"]:.1f} s in {m["wall_time_s"]:.2f} s wall '
             f'({m["sim_time_s"] / max(m["wall_time_s"], 1e-9):.0f}x real time); errors over '
             f't >= {cfg.transient:g} s', '']
    w = max(len(r[1]) for r in ROWS)
    for key, label, scale, unit in ROWS:
        if m.get(key) is None:
            continue
        lines.append(f'  {label:<{w}}  {_fmt(m[key], scale):>10}  {unit}')
    if m.get('identified_theta'):
        pairs = zip(m['identified_theta'], m['true_theta'])
        th = ', '.join(f'{a:.5f} ({b:.5f})' for a, b in pairs)
        lines.append(f'  {"theta (truth)":<{w}}  {th}')
    lines += [f'note: {msg}' for msg in messages]
    return '\n'.join(lines)


def table_batch(summary, n, cfg, wall, sim_time, messages):
    procs = f' on {cfg.workers} processes' if cfg.workers > 1 else ''
    lines = [f'iwalker sim --batch {n}: {describe(cfg)}',
             f'simulated {n} x {sim_time:.1f} s in {wall:.2f} s wall{procs} '
             f'({n * sim_time / max(wall, 1e-9):.0f} walker-seconds per second)', '']
    w = max(len(r[1]) for r in ROWS)
    lines.append(f'  {"metric":<{w}}  {"mean":>10}  {"p95":>10}  {"worst":>10}  unit')
    for key, label, scale, unit in ROWS:
        s = summary.get(key)
        if s is None:
            continue
        lines.append(f'  {label:<{w}}  {_fmt(s["mean"], scale):>10}  {_fmt(s["p95"], scale):>10}'
                     f'  {_fmt(s["worst"], scale):>10}  {unit}')
    lines += [f'note: {msg}' for msg in messages]
    return '\n'.join(lines)


class Progress:
    """Progress on stderr, only for runs longer than a couple of seconds."""

    def __init__(self, stream=None, after=2.0):
        self.stream = stream or sys.stderr
        self.t0 = time.perf_counter()
        self.after = after
        self.tty = hasattr(self.stream, 'isatty') and self.stream.isatty()
        self.last = 0.0
        self.shown = False

    def __call__(self, t, duration):
        now = time.perf_counter() - self.t0
        if now < self.after or (not self.tty and now - self.last < 5.0):
            return
        self.last = now
        if math.isnan(t):
            text = f'iwalker sim: running ({now:.0f} s)'
        else:
            frac = min(1.0, max(0.0, t / duration)) if duration > 0 else 1.0
            eta = now * (1.0 - frac) / frac if frac > 0 else float('nan')
            text = (f'iwalker sim: {t:7.1f} / {duration:.1f} s simulated ({100 * frac:3.0f} %)'
                    f', {now:.0f} s elapsed, ~{eta:.0f} s to go')
        self.stream.write(('\r' + text) if self.tty else (text + '\n'))
        self.stream.flush()
        self.shown = True

    def done(self):
        if self.shown and self.tty:
            self.stream.write('\n')
            self.stream.flush()


def write_plots(res, cfg, out_dir):
    from .core.sim import thesis_cg
    from .plots import plot_all
    m = res.metrics
    truth = None
    if 'true_theta' in m:
        loads = np.atleast_1d(cfg.load_mass)
        cgs = np.atleast_1d(cfg.cg_offset) if cfg.cg_offset is not None else \
            np.array([thesis_cg(v) for v in loads])
        k = res.traces['theta1'].shape[1] if np.ndim(res.traces.get('theta1')) == 2 else 1
        truth = {'theta': [np.atleast_1d(v)[:k] for v in m['true_theta']],
                 'load_mass': loads[:k], 'cg_offset': np.broadcast_to(cgs, loads.shape)[:k]}
    from .core.params import WALKER as _W
    limit = cfg.walker.get('torque_limit', {s.name: s for s in _W}['torque_limit'].default)
    return plot_all(res.traces, out_dir, limit=limit, truth=truth, transient=cfg.transient)


def _jsonable(v):
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    if isinstance(v, dict):
        return {k: _jsonable(x) for k, x in v.items()}
    if isinstance(v, np.generic):
        return _jsonable(v.item())
    return v


def main(argv=None):
    """Entry point of ``iwalker sim``; returns the exit code."""
    from .core.metrics import KEYS, summarize
    from .core.sim import simulate
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as e:          # argparse: --help (0) or a bad flag (2, message printed)
        return e.code if isinstance(e.code, int) else 2
    try:
        cfg = make_config(args)
    except UsageError as e:
        parser.print_usage(sys.stderr)
        print(f'iwalker sim: error: {e}', file=sys.stderr)
        return 2
    if args.plot:
        try:
            os.makedirs(args.plot, exist_ok=True)
        except OSError as e:
            print(f'iwalker sim: error: --plot {args.plot}: {e.strerror}', file=sys.stderr)
            return 2
    progress = None if args.quiet else Progress()
    t0 = time.perf_counter()
    try:
        res = simulate(cfg, progress)
    except ParameterError as e:
        if progress:
            progress.done()
        print(f'iwalker sim: error: {e}', file=sys.stderr)
        return 2
    wall = time.perf_counter() - t0
    if progress:
        progress.done()
    m = res.metrics
    files = write_plots(res, cfg, args.plot) if args.plot else []
    if args.batch is None:
        if args.json:
            out = {k: m.get(k) for k in KEYS}
            out.update({k: v for k, v in m.items() if k not in out})
            out['messages'] = res.messages
            if files:
                out['plots'] = files
            print(json.dumps(_jsonable(out), indent=1))
        else:
            print(table_one(m, cfg, res.messages))
            if files:
                print(f'plots: {len(files)} figures in {args.plot}')
        return 0
    n = args.batch
    summary = {k: summarize(m[k]) for k in KEYS
               if k not in ('sim_time_s', 'wall_time_s') and isinstance(m.get(k), list)}
    if args.json:
        out = {k: summary.get(k) for k in KEYS if k not in ('sim_time_s', 'wall_time_s')}
        out.update({'sim_time_s': m['sim_time_s'], 'wall_time_s': wall, 'walkers': n,
                    'workers': cfg.workers,
                    'walker_seconds_per_second': n * m['sim_time_s'] / max(wall, 1e-9),
                    'load_mass_kg': cfg.load_mass,
                    'cg_offset_m': [float(v) for v in np.broadcast_to(
                        np.asarray(cfg.cg_offset, float), (n,))],
                    'seed': cfg.seed,
                    'per_walker': {k: m[k] for k in KEYS if isinstance(m.get(k), list)},
                    'messages': res.messages})
        if files:
            out['plots'] = files
        print(json.dumps(_jsonable(out), indent=1))
    else:
        print(table_batch(summary, n, cfg, wall, m['sim_time_s'], res.messages))
        if files:
            print(f'plots: {len(files)} figures (first {min(n, 8)} walkers) in {args.plot}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
