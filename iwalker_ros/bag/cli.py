"""``iwalker record``, ``replay``, ``report``, ``identify``: argparse front ends (exit codes)."""
import argparse
import datetime
import json
import math
import signal
import sys
import time

from .reader import BagError


def _record_parser():
    p = argparse.ArgumentParser(
        prog='iwalker record',
        description='Record topics into a rosbag2 MCAP bag (metadata.yaml v9 + <dir>_N.mcap). '
                    'Stop with Ctrl-C or SIGTERM; the bag is then finalised. A bag left by a '
                    'killed recorder is rebuilt with --recover DIR.')
    p.add_argument('topics', nargs='*', help='topics to record (relative names are resolved '
                   'in the recorder node namespace)')
    p.add_argument('-a', '--all', action='store_true', help='record every topic')
    p.add_argument('-e', '--regex', help='also record topics matching this regular expression')
    p.add_argument('-x', '--exclude', help='do not record topics matching this expression')
    p.add_argument('--include-hidden-topics', action='store_true',
                   help='with --all/--regex, include hidden topics (a name part starting "_")')
    p.add_argument('-o', '--output', help='bag directory to create (default: '
                   'iwalker_bag_<date>-<time>)')
    p.add_argument('--compression', choices=('zstd', 'lz4', 'none'), default='zstd',
                   help='chunk compression (default zstd)')
    p.add_argument('--compression-level', type=int, default=None,
                   help='compression level (default: zstd 3, lz4 0)')
    p.add_argument('--chunk-size', type=int, default=1 << 20,
                   help='close a chunk at this many uncompressed bytes (default 1 MiB)')
    p.add_argument('--chunk-interval', type=float, default=1.0,
                   help='close a chunk when its first message is this old, s (default 1): a '
                        'killed recorder loses at most this much')
    p.add_argument('-b', '--max-bag-size', type=int, default=0,
                   help='split into <dir>_1.mcap, ... at this many bytes (0 = never)')
    p.add_argument('-d', '--max-bag-duration', type=float, default=0.0,
                   help='split after this many seconds per file (0 = never)')
    p.add_argument('--no-fsync', action='store_true',
                   help='do not fsync closed chunks (faster on slow storage; a power cut may '
                        'then lose more than the open chunk)')
    p.add_argument('--qos-depth', type=int, default=1000,
                   help='subscription queue depth (default 1000)')
    p.add_argument('--discovery-period', type=float, default=0.2,
                   help='seconds between polls of the graph for new topics (default 0.2)')
    p.add_argument('--stop-after', type=float, default=0.0,
                   help='stop and finalise after this many seconds (0 = until signalled)')
    p.add_argument('--node-name', default='iwalker_recorder', help='recorder node name')
    p.add_argument('--use-sim-time', action='store_true',
                   help='log times from /clock (use_sim_time) instead of reception times')
    p.add_argument('--recover', metavar='DIR',
                   help='instead of recording: rebuild the unfinished bag DIR (a recorder was '
                        'killed) into a readable, indexed bag; originals are kept as '
                        '*.mcap.truncated')
    return p


def _parse(parser, argv):
    try:
        return parser.parse_args(argv), None
    except SystemExit as exc:
        return None, int(exc.code or 0)


class _StopFlag:
    """Set by SIGINT/SIGTERM; restores the previous handlers on exit."""

    def __init__(self):
        self.stop = False
        self._old = {}

    def __call__(self, *_):
        return self.stop

    def _handler(self, signum, frame):
        self.stop = True

    def __enter__(self):
        for s in (signal.SIGINT, signal.SIGTERM):
            self._old[s] = signal.signal(s, self._handler)
        return self

    def __exit__(self, *exc):
        for s, h in self._old.items():
            signal.signal(s, h)


def _drain(executor, recorder, quiet=0.25, limit=5.0):
    """
    Take what is still queued in the recorder's readers before it stops.

    What the graph sent before the stop signal must be in the bag: spin until nothing has
    arrived for ``quiet`` s (at most ``limit`` s).
    """
    end = time.monotonic() + limit
    last, quiet_end = None, 0.0
    while time.monotonic() < end:
        n = sum(recorder.received.values())
        if n != last:
            last, quiet_end = n, time.monotonic() + quiet
        elif time.monotonic() >= quiet_end:
            return
        executor.spin_once(timeout_sec=0.02)


def _error(prog, msg):
    print(f'{prog}: error: {msg}', file=sys.stderr)
    return 1


def _init_rclpy():
    import rclpy
    from rclpy.context import Context
    from rclpy.signals import SignalHandlerOptions
    from ..nodes.common import init_ros
    context = Context()
    init_ros(context=context, signal_handler_options=SignalHandlerOptions.NO)
    return rclpy, context


def record_main(argv=None):
    """``iwalker record``: record (or ``--recover``) a bag; returns an exit code."""
    args, code = _parse(_record_parser(), argv)
    if args is None:
        return code
    if args.recover:
        from .recover import recover_bag
        try:
            report = recover_bag(args.recover)
        except (BagError, OSError) as exc:
            return _error('iwalker record --recover', exc)
        print(f"recovered {report['message_count']} messages; wrote {report['metadata']}")
        return 0
    if not (args.topics or args.all or args.regex):
        return _error('iwalker record', 'nothing to record: give topic names, --all or --regex')
    for name, val in (('--chunk-size', args.chunk_size), ('--chunk-interval', args.chunk_interval),
                      ('--qos-depth', args.qos_depth),
                      ('--discovery-period', args.discovery_period)):
        if not val > 0:
            return _error('iwalker record', f'{name} must be > 0, got {val}')
    for name, val in (('--max-bag-size', args.max_bag_size),
                      ('--max-bag-duration', args.max_bag_duration),
                      ('--stop-after', args.stop_after)):
        if val < 0:
            return _error('iwalker record', f'{name} must be >= 0, got {val}')
    out = args.output or datetime.datetime.now().strftime('iwalker_bag_%Y_%m_%d-%H_%M_%S')
    writer_options = {
        'compression': args.compression, 'compression_level': args.compression_level,
        'chunk_size': args.chunk_size, 'chunk_interval': args.chunk_interval,
        'max_file_size': args.max_bag_size, 'max_file_duration': args.max_bag_duration,
        'fsync': not args.no_fsync,
    }
    rclpy, context = _init_rclpy()
    from rclpy.executors import SingleThreadedExecutor
    from .record import Recorder
    from rclpy.parameter import Parameter
    node = rclpy.create_node(args.node_name, context=context, parameter_overrides=[
        Parameter('use_sim_time', Parameter.Type.BOOL, bool(args.use_sim_time))])
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    recorder = None
    try:
        with _StopFlag() as stop:
            try:
                recorder = Recorder(node, out, topics=args.topics, all_topics=args.all,
                                    regex=args.regex, exclude=args.exclude,
                                    include_hidden=args.include_hidden_topics,
                                    discovery_period=args.discovery_period,
                                    qos_depth=args.qos_depth, writer_options=writer_options)
                recorder.start()
            except (ValueError, OSError, BagError) as exc:
                recorder = None
                return _error('iwalker record', exc)
            print(f"recording to '{out}' (Ctrl-C to stop)", flush=True)
            deadline = time.monotonic() + args.stop_after if args.stop_after else None
            while not stop() and (deadline is None or time.monotonic() < deadline):
                executor.spin_once(timeout_sec=0.1)
            _drain(executor, recorder)
            counts = recorder.stop()
            recorder = None
        total = sum(counts.values())
        for topic in sorted(counts):
            print(f'  {topic}: {counts[topic]}')
        print(f"recorded {total} messages on {len(counts)} topics to '{out}'", flush=True)
        return 0
    finally:
        if recorder is not None:
            recorder.stop()
        executor.shutdown()
        node.destroy_node()
        rclpy.shutdown(context=context)


def _replay_parser():
    p = argparse.ArgumentParser(
        prog='iwalker replay',
        description="Replay a rosbag2 MCAP bag (ours, rosbag2's or rosbags') with the recorded "
                    'timing, publishing the raw serialized messages.')
    p.add_argument('bag', help='bag directory (or one .mcap file)')
    p.add_argument('-r', '--rate', type=float, default=1.0, help='playback rate (default 1)')
    p.add_argument('--fast', action='store_true', help='publish as fast as possible')
    p.add_argument('-l', '--loop', action='store_true', help='start again at the end')
    p.add_argument('--topics', nargs='+', help='replay only these topics')
    p.add_argument('-m', '--remap', nargs='+', default=[], metavar='OLD:=NEW',
                   help='publish topic OLD as NEW')
    p.add_argument('--start-offset', type=float, default=0.0,
                   help='skip this many seconds from the bag start')
    p.add_argument('--clock', type=float, nargs='?', const=100.0, default=None, metavar='HZ',
                   help='publish /clock from bag time (default 100 Hz) for use_sim_time nodes')
    p.add_argument('--wait-for-subscribers', type=float, default=0.0, metavar='SEC',
                   help='before playing, wait up to SEC until every topic has a subscriber')
    p.add_argument('--delay', type=float, default=0.0, help='sleep SEC before playing')
    p.add_argument('--qos-depth', type=int, default=1000,
                   help='publisher queue depth for volatile topics (default 1000)')
    p.add_argument('--node-name', default='iwalker_player', help='player node name')
    p.add_argument('--info', action='store_true', help='print topics and counts, do not play')
    return p


def replay_main(argv=None):
    """``iwalker replay``: replay a bag; returns an exit code."""
    args, code = _parse(_replay_parser(), argv)
    if args is None:
        return code
    from .reader import BagReader
    try:
        reader = BagReader(args.bag)
    except BagError as exc:
        return _error('iwalker replay', exc)
    if args.info:
        with reader:
            print(f"bag '{args.bag}': {reader.message_count} messages")
            for name, t in sorted(reader.topics.items()):
                print(f'  {name} [{t.type}]: {t.count}')
        return 0
    if not args.qos_depth > 0:
        reader.close()
        return _error('iwalker replay', f'--qos-depth must be > 0, got {args.qos_depth}')
    rclpy, context = _init_rclpy()
    from .replay import Player
    node = rclpy.create_node(args.node_name, context=context)
    player = None
    try:
        with _StopFlag() as stop:
            try:
                player = Player(node, reader, rate=args.rate, fast=args.fast, loop=args.loop,
                                topics=args.topics, remap=args.remap,
                                start_offset=args.start_offset, clock=args.clock is not None,
                                clock_rate=args.clock or 100.0,
                                wait_for_subscribers=args.wait_for_subscribers,
                                delay=args.delay, qos_depth=args.qos_depth)
            except (ValueError, BagError) as exc:
                reader.close()
                return _error('iwalker replay', exc)
            counts = player.play(stop)
        total = sum(counts.values())
        print(f'published {total} messages on {len(counts)} topics', flush=True)
        return 0
    finally:
        if player is not None:
            player.close()
        node.destroy_node()
        rclpy.shutdown(context=context)


def _walk_parser(prog, description, plot_help, params_help):
    """Return a parser with the options of the commands that read a walk (report, identify)."""
    p = argparse.ArgumentParser(prog=prog, description=description)
    p.add_argument('bag', help='bag directory (or one .mcap file)')
    p.add_argument('--json', action='store_true', help='print one JSON object')
    p.add_argument('--plot', metavar='DIR', help=plot_help)
    p.add_argument('--namespace', metavar='NS',
                   help="the walker's namespace in the bag (default: the only one)")
    p.add_argument('--params-file', metavar='YAML',
                   help='parameter file laid over config/iwalker.yaml (' + params_help + ')')
    return p


def _report_parser():
    p = _walk_parser(
        'iwalker report',
        'Tracking metrics (DESIGN section 6, the keys of iwalker sim --json) and '
        'thesis-style plots from a recorded walk: ground_truth (or odom) against '
        'reference, torques from wheel_effort_cmd, the observer against '
        'joint_states velocity, the last identified_params.',
        'write the figures to DIR', 'walker.torque_limit for the saturation fraction')
    p.add_argument('--transient', type=float, default=None, metavar='S',
                   help='RMS/max errors over t >= S of the reference clock (default 20)')
    p.add_argument('--until', type=float, default=None, metavar='S',
                   help='only samples up to S s of reference time (e.g. the demo --duration)')
    return p


def _open(prog, args):
    """(walk, params) or an exit code after printing the reason."""
    from .analysis import AnalysisError, load_parameters, open_walk
    from ..config import ConfigError
    try:
        params = load_parameters(args.params_file, args.namespace or '')
    except ConfigError as exc:
        return None, None, _error(prog, exc) + 1
    try:
        walk = open_walk(args.bag, args.namespace)
    except (BagError, AnalysisError, OSError) as exc:
        return None, None, _error(prog, exc)
    return walk, params, None


def _fmt(v, scale=1.0, unit='', digits=3):
    return 'n/a' if v is None else f'{v * scale:.{digits}f}{unit}'


def _print_report(res, notes, transient):
    print(f"bag '{res['bag']}': {res['samples']} {res['pose_source']} samples against the "
          f"reference, {res['sim_time_s']:.2f} s of reference time (t = 0 from the "
          f"{res['time_origin']})")
    print(f'  position error after {transient:g} s: RMS '
          f"{_fmt(res['rms_position_error_m'], 1e3, ' mm')}, max "
          f"{_fmt(res['max_position_error_m'], 1e3, ' mm')}; final "
          f"{_fmt(res['final_position_error_m'], 1e3, ' mm')}")
    print(f"  heading error after {transient:g} s: RMS "
          f"{_fmt(res['rms_heading_error_rad'], 1e3, ' mrad')}")
    if res['max_abs_torque_nm'] is not None:
        print(f"  torque ({res['torque_samples']} commands): max |tau| "
              f"{_fmt(res['max_abs_torque_nm'], 1, ' N m')}, saturated "
              f"{_fmt(res['torque_saturation_fraction'], 100, ' %', 2)} of steps, total "
              f"variation {_fmt(res['torque_total_variation_nm_per_s'], 1, ' N m/s', 2)}")
    else:
        print('  torque: no wheel_effort_cmd')
    print(f"  observer RMS velocity error after {transient:g} s: "
          f"{_fmt(res['observer_rms_velocity_error_rad_s'], 1, ' rad/s', 4)}")
    if res['identified_load_mass_kg'] is not None:
        print(f"  identified load {res['identified_load_mass_kg']:.2f} kg, CG offset "
              f"{res['identified_cg_offset_m'] * 1e3:.1f} mm (last identified_params)")
    for n in notes:
        print(f'  note: {n}')


def report_main(argv=None):
    """``iwalker report BAG``: DESIGN section 6 metrics and plots of a recorded walk."""
    args, code = _parse(_report_parser(), argv)
    if args is None:
        return code
    prog = 'iwalker report'
    if args.transient is not None and not (args.transient >= 0 and
                                           math.isfinite(args.transient)):
        return _error(prog, f'--transient must be a finite number >= 0, got {args.transient}')
    if args.until is not None and not (args.until >= 0 and math.isfinite(args.until)):
        return _error(prog, f'--until must be a finite number >= 0, got {args.until}')
    transient = 20.0 if args.transient is None else args.transient
    walk, params, code = _open(prog, args)
    if walk is None:
        return code
    from .analysis import AnalysisError, report, write_report_plots
    limit = params['dynamic_controller']['walker.torque_limit']
    try:
        with walk:
            res, traces, notes = report(walk, transient, limit, args.until)
    except (BagError, AnalysisError) as exc:
        return _error(prog, exc)
    if args.plot:
        try:
            paths = write_report_plots(args.plot, traces, res, limit, transient)
        except Exception as exc:  # noqa: B902 - the metrics stand; plotting is extra
            print(f'{prog}: plots not written: {exc}', file=sys.stderr)
            paths = None
        if paths and not args.json:
            notes = notes + [f"plots: {', '.join(paths)}"]
    if args.json:
        res['notes'] = notes
        print(json.dumps(res))
    else:
        _print_report(res, notes, transient)
    return 0


def _identify_parser():
    return _walk_parser(
        'iwalker identify',
        "The RLS identifier run offline over a recorded walk's joint_states, "
        'wheel_states and wheel_effort_cmd (the stamp pairing and core of the '
        'rls_identifier node): the load mass and CG offset with their convergence, '
        'and the online estimate recorded on identified_params. Walker parameters '
        'and RLS gains: config/iwalker.yaml, then --params-file (a bag does not '
        'record parameters).',
        'write the figure of the estimates to DIR',
        'walker.* and the rls_identifier gains the walk was recorded with')


def _print_identify(res, notes):
    c = res['convergence']

    def conv(key):
        return (f"within 5 % from t = {_fmt(c[key]['within_5pct_s'], 1, ' s', 1)}, "
                f"2 % from {_fmt(c[key]['within_2pct_s'], 1, ' s', 1)}")
    off = res['offline']
    span = ''
    if res['identified_from_s'] is not None:
        span = (f" over t = {res['identified_from_s']:.2f}..{res['identified_until_s']:.2f} s "
                f"(t = 0 from the {res['time_origin']})")
    print(f"bag '{res['bag']}': {off['samples']} samples, {off['least_squares_updates']} "
          f'least-squares updates{span}')
    print(f"  load mass  {res['load_mass_kg']:8.3f} kg   ({conv('load_mass_kg')}; nominal "
          f"{res['nominal_load_mass_kg']:.3f} kg)")
    print(f"  CG offset  {res['cg_offset_m'] * 1e3:8.3f} mm   ({conv('cg_offset_m')}; nominal "
          f"{res['nominal_cg_offset_m'] * 1e3:.3f} mm)")
    print('  theta      ' + ', '.join(f'{v:.6g}' for v in res['theta']))
    on = res['online']
    if on is None:
        print('  online: no identified_params in the bag')
    else:
        d = on['difference_pct']
        print(f"  online (last of {on['messages']} identified_params): load "
              f"{on['load_mass_kg']:.3f} kg, CG {on['cg_offset_m'] * 1e3:.3f} mm; offline "
              f"at the same sample {on['offline_load_mass_kg']:.3f} kg, "
              f"{on['offline_cg_offset_m'] * 1e3:.3f} mm: difference "
              f"{_fmt(d['load_mass_kg'], 1, ' %', 3)} / {_fmt(d['cg_offset_m'], 1, ' %', 3)}"
              f" (paired by {on['compared_with']})")
    for n in notes:
        print(f'  note: {n}')


def identify_main(argv=None):
    """``iwalker identify BAG``: the RLS identifier run offline over a recorded walk."""
    args, code = _parse(_identify_parser(), argv)
    if args is None:
        return code
    prog = 'iwalker identify'
    walk, params, code = _open(prog, args)
    if walk is None:
        return code
    from .analysis import AnalysisError, identify, write_identify_plot
    from ..core.params import ParameterError
    try:
        with walk:
            res, series, notes = identify(walk, params['rls_identifier'])
    except (BagError, AnalysisError) as exc:
        return _error(prog, exc)
    except ParameterError as exc:
        return _error(prog, f'the rls_identifier refuses these parameters: {exc}') + 1
    if args.plot:
        try:
            paths = write_identify_plot(args.plot, series, res)
            if not args.json:
                notes = notes + [f"plot: {', '.join(paths)}"]
        except Exception as exc:  # noqa: B902 - the estimate stands; plotting is extra
            print(f'{prog}: plot not written: {exc}', file=sys.stderr)
    if args.json:
        res['notes'] = notes
        print(json.dumps(res))
    else:
        _print_identify(res, notes)
    return 0
