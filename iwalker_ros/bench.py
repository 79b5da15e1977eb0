"""
``iwalker bench``: loop rate, latency, jitter and CPU of the node graph, and simulator speed.

Measured on this computer, in one run:

1. ``floor``: the raw rclpy round trip of a ``JointState`` between two processes (ping-pong),
   with the SingleThreadedExecutor and the EventsExecutor: the smallest latency any rclpy graph
   can have here. ``raw`` is the same with serialized messages (no (de)serialization in Python).
2. ``realtime``: the whole node graph on the wall clock (``sim_plant`` with ``lockstep: false``,
   ``publish_clock: false``) at each inner-loop rate, with each executor, one process per node
   and all nodes in one process: achieved rate, missed cycles, ``joint_states`` ->
   ``wheel_effort_cmd`` latency and CPU of each node and of the graph.
3. ``lockstep``: the graph in lockstep on sim time: simulated seconds per wall second.
4. ``core``: the core simulator alone, one walker (x real time) and batched (walker-seconds/s).

The graph runs under a private namespace, on a private ROS domain and with discovery limited to
this computer, so it can never command a real walker on the network.

Timing of a graph: the plant's process logs the wall time (``time.time_ns``) at which it
publishes each ``joint_states`` step and at which each ``wheel_effort_cmd`` reaches it; a probe
subscriber in this process records every ``joint_states`` and ``wheel_effort_cmd`` with its
receive time. ``wheel_effort_cmd`` carries the stamp of the step it answers, so ``latency`` =
time the command reached the plant - publication time of the step (the loop as the plant, or
the drives, see it); ``probe_latency`` is the same at the probe (one more hop) and
``probe_delay`` (receive time of the step at the probe - its publication) the probe's own share.
A cycle is missed when the plant step did not happen on time (``skipped``) or its command
reached the plant later than one period after the step.
"""
import argparse
import json
import math
import os
import platform
import signal
import struct
import subprocess
import sys
import tempfile
import time

from .nodes.inner_loop import NAMES as INNER_LOOP

SECTIONS = ('floor', 'realtime', 'lockstep', 'core')
EXECUTORS = ('single_threaded', 'events')
MODES = ('per_node', 'inner_loop', 'one_process')
# inner_loop: the controllers of the 1 kHz loop in one process (INNER_LOOP), the plant (the
# hardware's stand-in) and the outer loop in their own: the loop still crosses processes
GRAPH_NODES = ('sim_plant', 'velocity_observer', 'dynamic_controller',
               'backstepping_controller', 'trajectory_generator', 'rls_identifier')
NAMESPACE = '/iwalker_bench'
_TICK = os.sysconf('SC_CLK_TCK') if hasattr(os, 'sysconf') else 100


class BenchError(RuntimeError):
    """A measurement could not be made; the text says why."""


# ----------------------------------------------------------------------------- statistics

def percentiles(values):
    """p50, p99 and max of a list of seconds (nearest-rank), or None values when empty."""
    if not values:
        return {'p50_s': None, 'p99_s': None, 'max_s': None, 'samples': 0}
    v = sorted(values)
    n = len(v)

    def rank(q):
        return v[min(n - 1, max(0, int(math.ceil(q * n)) - 1))]

    return {'p50_s': rank(0.50), 'p99_s': rank(0.99), 'max_s': v[-1], 'samples': n}


def cpu_seconds(pid):
    """User + system CPU time (s) of a process from /proc/<pid>/stat (all its threads)."""
    with open(f'/proc/{pid}/stat', 'rb') as f:
        data = f.read()
    fields = data[data.rindex(b')') + 2:].split()
    return (int(fields[11]) + int(fields[12])) / _TICK


def stamp_ns(data):
    """header.stamp (ns) of a serialized message that starts with a std_msgs/Header."""
    little = data[1] == 1
    sec, nsec = struct.unpack_from('<iI' if little else '>iI', data, 4)
    return sec * 1_000_000_000 + nsec


# ----------------------------------------------------------------------------- processes

def _child_env(domain_id):
    env = dict(os.environ)
    env['ROS_DOMAIN_ID'] = str(domain_id)
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    env['PYTHONUNBUFFERED'] = '1'
    # the children import this very package, installed or not
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env['PYTHONPATH'] = os.pathsep.join([root] + [p for p in env.get('PYTHONPATH', '').split(
        os.pathsep) if p])
    return env


class Children:
    """Child processes that are always stopped (SIGINT, then SIGKILL) and whose logs are kept."""

    def __init__(self, env, logdir):
        self.env, self.logdir, self.procs = env, logdir, []

    def start(self, name, spec, tag=''):
        log = open(os.path.join(self.logdir, f'{tag}{name}.log'), 'w+b')
        spec = dict(spec, parent=os.getpid())
        cmd = [sys.executable, '-m', 'iwalker_ros.bench', '--child', json.dumps(spec)]
        proc = subprocess.Popen(cmd, env=self.env, stdout=log, stderr=subprocess.STDOUT,
                                stdin=subprocess.DEVNULL)
        self.procs.append((name, proc, log))
        return proc

    def check_alive(self):
        for name, proc, _ in self.procs:
            if proc.poll() is not None:
                raise BenchError(f'{name} exited with code {proc.returncode}:\n'
                                 f'{self.tail(name)}')

    def tail(self, name, n=2000):
        for nm, _, log in self.procs:
            if nm == name:
                log.flush()
                log.seek(0)
                return log.read().decode(errors='replace')[-n:]
        return ''

    def stop(self, timeout=5.0):
        for _, proc, _ in self.procs:
            if proc.poll() is None:
                proc.send_signal(signal.SIGINT)
        deadline = time.monotonic() + timeout
        for _, proc, _ in self.procs:
            try:
                proc.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        for _, _, log in self.procs:
            log.close()
        self.procs = []

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.stop()


def _make_executor(name):
    from .core.params import ParameterError
    from .nodes.common import make_executor
    try:
        return make_executor(name)
    except ParameterError as exc:
        raise BenchError(str(exc)) from None


def spin_forever(executor):
    """Spin until shutdown (spin_once in a loop: see :func:`iwalker_ros.nodes.common.spin`)."""
    context = executor.context
    while context.ok():
        executor.spin_once(timeout_sec=0.5)


def _spin_until(executor, done, timeout):
    deadline = time.monotonic() + timeout
    while not done():
        left = deadline - time.monotonic()
        if left <= 0:
            return False
        executor.spin_once(timeout_sec=min(left, 0.1))
    return True


def _instrument(nodes, path):
    """
    Log when each plant step happened and when its answer reached the plant.

    (stamp, wall time) of every joint_states publication and of every wheel_effort_cmd the
    plant receives; returns the two logs (written to ``path`` and ``path + '.cmd'``).
    """
    from array import array
    pub_log, cmd_log = array('q'), array('q')
    for node in nodes:
        pubs = [p for p in node.publishers if p.topic_name.endswith('/joint_states')]
        subs = [s for s in node.subscriptions if s.topic_name.endswith('/wheel_effort_cmd')]
        if not pubs:
            continue
        pub = pubs[0]
        publish, append, now = pub.publish, pub_log.append, time.time_ns

        def logged(msg, publish=publish, append=append, now=now):
            st = msg.header.stamp
            append(st.sec * 1_000_000_000 + st.nanosec)
            append(now())
            publish(msg)
        pub.publish = logged
        if subs:                      # raw (subscribe_decoded): the callback takes CDR bytes
            take, append_cmd = subs[0].callback, cmd_log.append

            def received(data, take=take, append=append_cmd, now=now):
                append(stamp_ns(data))
                append(now())
                take(data)
            subs[0].callback = received
        return pub_log, cmd_log
    raise BenchError(f'no joint_states publisher in {[n.get_name() for n in nodes]} ({path})')


def read_publish_log(path):
    """[(stamp_ns, wall_ns), ...] written by an instrumented plant (``.cmd``: its commands)."""
    from array import array
    log = array('q')
    try:
        with open(path, 'rb') as f:
            log.frombytes(f.read())
    except OSError as exc:
        raise BenchError(f'the plant left no publication log ({exc}); did it crash?') from None
    return list(zip(log[0::2], log[1::2]))


def _die_with_parent(parent):
    """Ask Linux for SIGTERM when the bench dies, so no node outlives it (no orphans)."""
    try:
        import ctypes
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)   # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass
    if parent and os.getppid() != parent:
        sys.exit(1)                          # the bench is already gone


def _child(spec):
    """Run a bench child process: the floor's echo, or graph nodes on one executor."""
    _die_with_parent(spec.get('parent'))
    import rclpy
    from rclpy.executors import ExternalShutdownException
    from rclpy.parameter import Parameter
    from .nodes.common import init_ros, make_nodes, node_class
    init_ros()
    nodes = []
    profiler = log = None
    try:
        executor = _make_executor(spec['executor'])
        if spec['role'] == 'echo':
            nodes.append(_echo_node(spec.get('raw', False)))
        else:
            def factory(name, params):
                overrides = [Parameter(k, value=v) for k, v in params.items()]
                return lambda: node_class(name)(parameter_overrides=overrides,
                                                namespace=spec['namespace'])
            nodes = make_nodes([factory(n, p) for n, p in spec['nodes']],
                               spec.get('local_bus', False))
        log = _instrument(nodes, spec['instrument']) if spec.get('instrument') else None
        for node in nodes:
            executor.add_node(node)
        if spec.get('profile'):
            import cProfile
            # CPU time of the executor thread: preemption on a busy machine is not charged
            profiler = cProfile.Profile(time.thread_time)
            profiler.enable()
        spin_forever(executor)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if profiler is not None:
            profiler.disable()
            profiler.dump_stats(spec['profile'])
        if log is not None:
            for suffix, part in zip(('', '.cmd'), log):
                with open(spec['instrument'] + suffix, 'wb') as f:
                    part.tofile(f)
        for node in nodes:
            try:
                if hasattr(node, 'on_shutdown'):
                    node.on_shutdown()
            except Exception:  # noqa: B902 - the context may already be shut down
                pass
            node.destroy_node()
        rclpy.try_shutdown()
    return 0


# ----------------------------------------------------------------------------- 1. the floor

def _echo_node(raw):
    from rclpy.node import Node
    from sensor_msgs.msg import JointState
    from .nodes.common import RELIABLE
    node = Node('iwalker_bench_echo', namespace=NAMESPACE)
    pub = node.create_publisher(JointState, 'bench_pong', RELIABLE)
    node.create_subscription(JointState, 'bench_ping', pub.publish, RELIABLE, raw=raw)
    return node


class _Pinger:
    """Ping-pong: the next ping leaves as soon as the pong of the last one arrived."""

    def __init__(self, node, raw, warmup, duration):
        from sensor_msgs.msg import JointState
        from rclpy.serialization import serialize_message
        from rclpy.task import Future
        from .nodes.common import RELIABLE
        from .nodes.conversions import wheels_msg
        self.msg = wheels_msg(time.time(), (0.1, 0.2), (0.3, 0.4), (0.5, 0.6))
        if raw:
            self.msg = serialize_message(self.msg)
        self.pub = node.create_publisher(JointState, 'bench_ping', RELIABLE)
        node.create_subscription(JointState, 'bench_pong', self._pong, RELIABLE, raw=raw)
        self.warmup, self.duration = warmup, duration
        self.rtt = []
        self.started = None
        self.sent = None
        self.done = Future()

    def ping(self):
        self.sent = time.perf_counter()
        self.pub.publish(self.msg)

    def _pong(self, msg):
        now = time.perf_counter()
        if self.started is None:
            self.started = now
        elif now - self.started > self.warmup:
            self.rtt.append(now - self.sent)
        if now - self.started > self.warmup + self.duration:
            if not self.done.done():
                self.done.set_result(True)
            return
        self.ping()


def measure_floor(executor, duration, children, raw=False, warmup=0.3):
    """Round trip of a JointState to an echo process and back, p50/p99/max (s)."""
    from rclpy.node import Node
    children.start(f'echo_{executor}{"_raw" if raw else ""}',
                   {'role': 'echo', 'executor': executor, 'raw': raw})
    node = Node('iwalker_bench_ping', namespace=NAMESPACE)
    ex = _make_executor(executor)
    ex.add_node(node)
    try:
        pinger = _Pinger(node, raw, warmup, duration)
        deadline = time.monotonic() + 20.0
        while pinger.started is None:       # discovery: ping until the echo answers
            children.check_alive()
            if time.monotonic() > deadline:
                raise BenchError('the echo process never answered (discovery failed?)')
            pinger.ping()
            ex.spin_once(timeout_sec=0.05)
        if not _spin_until(ex, pinger.done.done, warmup + duration + 10.0):
            raise BenchError('the echo process stopped answering')
    finally:
        ex.shutdown()
        node.destroy_node()
        children.stop()
    rt = percentiles(pinger.rtt)
    return {
        'round_trip_p50_s': rt['p50_s'], 'round_trip_p99_s': rt['p99_s'],
        'round_trip_max_s': rt['max_s'],
        'one_way_p50_s': rt['p50_s'] / 2.0, 'one_way_p99_s': rt['p99_s'] / 2.0,
        'round_trips_per_s': rt['samples'] / duration, 'samples': rt['samples'],
    }


# ----------------------------------------------------------------------------- 2./3. graph

def graph_parameters(rate_hz, lockstep, plant_priority=0):
    """
    Per-node parameters of the benchmarked graph: those of ``iwalker demo [--realtime]``.

    ``plant_priority``: the plant's ``realtime_priority`` on the wall clock (it stands in for
    the drives, which keep their own time whatever the computer does).
    """
    from . import demo
    argv = ['--rate', f'{rate_hz:g}'] + ([] if lockstep else ['--realtime'])
    _, eff = demo.build_config(demo.build_parser().parse_args(argv))
    params = {name: dict(eff[name], use_sim_time=bool(lockstep)) for name in GRAPH_NODES}
    params['sim_plant']['lockstep'] = bool(lockstep)
    params['sim_plant']['publish_clock'] = bool(lockstep)
    # no demo monitor here: nobody reads ground_truth (the probe reads joint_states)
    params['sim_plant']['start_ground_truth_subscribers'] = 0
    params['sim_plant']['realtime_priority'] = 0 if lockstep else int(plant_priority)
    return params


class _Probe:
    """Records (stamp, receive time) of joint_states and wheel_effort_cmd, serialized (cheap)."""

    def __init__(self, node):
        from sensor_msgs.msg import JointState
        from rclpy.qos import QoSProfile, ReliabilityPolicy
        qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
        self.js, self.eff = [], []
        self.node, self.qos, self.resubscribed = node, qos, 0
        self.sub_js = node.create_subscription(JointState, 'joint_states', self._js, qos,
                                               raw=True)
        node.create_subscription(JointState, 'wheel_effort_cmd', self._eff, qos, raw=True)

    def resubscribe_js(self):
        """Subscribe to joint_states again (see _wait_running)."""
        from sensor_msgs.msg import JointState
        self.node.destroy_subscription(self.sub_js)
        self.sub_js = self.node.create_subscription(JointState, 'joint_states', self._js,
                                                    self.qos, raw=True)
        self.resubscribed += 1

    def _js(self, data):
        self.js.append((stamp_ns(data), time.time_ns()))

    def _eff(self, data):
        self.eff.append((stamp_ns(data), time.time_ns()))


def _first(records):
    out = {}
    for s, r in records:
        if s not in out:
            out[s] = r
    return out


def analyse_realtime(steps, js, eff, rate_hz, w0, w1, cmd=None):
    """
    Rate, jitter, missed cycles and latencies of a real-time window [w0, w1) (wall ns).

    ``steps``: (stamp, wall time) of every joint_states publication (the plant's log); ``cmd``:
    (stamp, receive time) of every wheel_effort_cmd at the plant (its log); ``js`` and ``eff``:
    the same at the probe. The latency of a step is the time its wheel_effort_cmd reached the
    plant (at the probe when the plant logged none) minus the time the step was published;
    ``probe_latency`` is the same at the probe, one more hop.
    """
    window = (w1 - w0) * 1e-9
    period = 1.0 / rate_hz
    pub = {s: t for s, t in steps if w0 <= t < w1}
    times = sorted(pub.values())
    intervals = [(b - a) * 1e-9 for a, b in zip(times, times[1:])]
    jitter = [abs(d - period) for d in intervals]
    js_recv, eff_recv = _first(js), _first(eff)
    cmd_recv = _first(cmd) if cmd else eff_recv
    lat = [(cmd_recv[s] - t) * 1e-9 for s, t in pub.items() if s in cmd_recv]
    probe_lat = percentiles([(eff_recv[s] - t) * 1e-9 for s, t in pub.items() if s in eff_recv])
    probe = [(js_recv[s] - t) * 1e-9 for s, t in pub.items() if s in js_recv]
    path = [(eff_recv[s] - js_recv[s]) * 1e-9 for s in pub if s in eff_recv and s in js_recv]
    offset = [(t - s) * 1e-9 for s, t in pub.items()]
    expected = window * rate_hz
    in_time = sum(1 for v in lat if v <= period)
    lp, pp, ph = percentiles(lat), percentiles(probe), percentiles(path)
    jp, ip, op = percentiles(jitter), percentiles(intervals), percentiles(offset)
    return {
        'achieved_rate_hz': len(pub) / window,
        'missed_cycle_fraction': max(0.0, 1.0 - in_time / expected),
        'skipped_step_fraction': max(0.0, 1.0 - len(pub) / expected),
        'late_command_fraction': (1.0 - in_time / len(pub)) if pub else None,
        'step_jitter_p50_s': jp['p50_s'], 'step_jitter_p99_s': jp['p99_s'],
        'step_interval_max_s': ip['max_s'],
        'latency_p50_s': lp['p50_s'], 'latency_p99_s': lp['p99_s'],
        'latency_max_s': lp['max_s'],
        'latency_measured_at': 'plant' if cmd else 'probe',
        'probe_latency_p50_s': probe_lat['p50_s'], 'probe_latency_p99_s': probe_lat['p99_s'],
        'probe_delay_p50_s': pp['p50_s'], 'probe_delay_p99_s': pp['p99_s'],
        'path_latency_p50_s': ph['p50_s'], 'path_latency_p99_s': ph['p99_s'],
        'path_latency_max_s': ph['max_s'],
        'stamp_lag_p50_s': op['p50_s'], 'stamp_lag_max_s': op['max_s'],
        'steps': len(pub), 'answered_steps': len(lat),
    }


def _start_graph(children, params, executor, mode, tag, profile_dir, logdir):
    if mode not in MODES:
        raise BenchError(f"mode {mode!r} is invalid: allowed {', '.join(MODES)}")
    if mode == 'per_node':
        groups = [[n] for n in GRAPH_NODES]
    elif mode == 'inner_loop':
        groups = [list(INNER_LOOP)] + [[n] for n in GRAPH_NODES if n not in INNER_LOOP]
    else:
        groups = [list(GRAPH_NODES)]
    procs = {}
    steps_log = os.path.join(logdir, f'{tag}_steps.bin')
    for group in groups:
        label = group[0] if len(group) == 1 else ('inner_loop' if mode == 'inner_loop'
                                                  else 'graph')
        spec = {'role': 'graph', 'executor': executor, 'namespace': NAMESPACE,
                'nodes': [[n, params[n]] for n in group],
                # as `ros2 run iwalker_ros inner_loop`: wheel topics handed over in-process
                'local_bus': mode == 'inner_loop' and tuple(group) == INNER_LOOP,
                'profile': (os.path.join(profile_dir, f'{tag}_{label}.prof')
                            if profile_dir else None),
                'instrument': steps_log if 'sim_plant' in group else None}
        procs[label] = children.start(label, spec, tag=f'{tag}_')
    return procs, steps_log


def _wait_running(children, probe, ex, timeout):
    deadline = time.monotonic() + timeout
    t_eff = None
    while len(probe.eff) < 10 or len(probe.js) < 10:
        # seen here after the floor section had run in this bench (cause not found): the
        # probe's joint_states subscription sometimes gets nothing while wheel_effort_cmd
        # flows; a new subscription does
        if len(probe.eff) >= 10:
            t_eff = t_eff or time.monotonic()
            if not probe.js and time.monotonic() - t_eff > 1.0 and probe.resubscribed < 5:
                probe.resubscribe_js()
                t_eff = time.monotonic()
        children.check_alive()
        if time.monotonic() > deadline:
            raise BenchError(f'the graph did not start within {timeout:.0f} s '
                             f'(joint_states seen: {len(probe.js)}, wheel_effort_cmd seen: '
                             f'{len(probe.eff)})\n' + ''.join(
                                 f'--- {name}\n{children.tail(name, 600)}\n'
                                 for name, _, _ in children.procs))
        ex.spin_once(timeout_sec=0.05)


def _spin_for(ex, seconds):
    end = time.monotonic() + seconds
    while True:
        left = end - time.monotonic()
        if left <= 0:
            return
        ex.spin_once(timeout_sec=min(left, 0.1))


def measure_graph(rate_hz, executor, mode, duration, children, lockstep=False, warmup=1.0,
                  probe_executor='events', profile_dir=None, start_timeout=60.0,
                  plant_priority=0):
    """
    Run the node graph and measure it over ``duration`` s of wall time after ``warmup``.

    ``plant_priority`` (real time, not in one process: never the whole graph) is the plant's
    SCHED_FIFO priority; the result says what it got (``plant_realtime_priority``).
    """
    from rclpy.node import Node
    tag = f'{"lockstep" if lockstep else "realtime"}_{rate_hz:g}hz_{executor}_{mode}'
    if mode == 'one_process':
        plant_priority = 0
    procs, steps_log = _start_graph(children, graph_parameters(rate_hz, lockstep,
                                                               plant_priority),
                                    executor, mode, tag, profile_dir, children.logdir)
    node = Node('iwalker_bench_probe', namespace=NAMESPACE)
    probe = _Probe(node)
    ex = _make_executor(probe_executor)
    ex.add_node(node)
    try:
        _wait_running(children, probe, ex, start_timeout)
        plant = procs.get('sim_plant')
        got_priority = 0
        if plant is not None and hasattr(os, 'sched_getscheduler'):
            try:
                if os.sched_getscheduler(plant.pid) == os.SCHED_FIFO:
                    got_priority = os.sched_getparam(plant.pid).sched_priority
            except OSError:
                pass
        _spin_for(ex, warmup)
        children.check_alive()
        cpu0 = {k: cpu_seconds(p.pid) for k, p in procs.items()}
        me0 = time.process_time()
        w0 = time.time_ns()
        _spin_for(ex, duration)
        w1 = time.time_ns()
        me1 = time.process_time()
        children.check_alive()
        cpu1 = {k: cpu_seconds(p.pid) for k, p in procs.items()}
        _spin_for(ex, 0.05)                 # the answers to the last steps of the window
    finally:
        ex.shutdown()
        node.destroy_node()
        children.stop()
    window = (w1 - w0) * 1e-9
    steps = read_publish_log(steps_log)
    cpu = {k: (cpu1[k] - cpu0[k]) / window for k in procs}
    out = {'rate_hz': float(rate_hz), 'executor': executor, 'processes': mode,
           'window_s': window, 'plant_realtime_priority': got_priority}
    if lockstep:
        inside = [(s, t) for s, t in steps if w0 <= t < w1]
        sim = (inside[-1][0] - inside[0][0]) * 1e-9 if len(inside) > 1 else 0.0
        out['sim_seconds_per_wall_second'] = sim / window
        out['steps_per_s'] = steps_per_s = len(inside) / window
    else:
        cmd = read_publish_log(steps_log + '.cmd')
        out.update(analyse_realtime(steps, probe.js, probe.eff, rate_hz, w0, w1, cmd))
        steps_per_s = out['achieved_rate_hz']
    out['load_average_1min'] = os.getloadavg()[0]
    out['node_cpu_cores'] = cpu if mode == 'per_node' else None
    out['graph_cpu_cores'] = sum(cpu.values())
    out['probe_cpu_cores'] = (me1 - me0) / window
    # CPU per plant step: what the graph costs per inner-loop cycle, whatever rate it got
    out['graph_cpu_seconds_per_step'] = out['graph_cpu_cores'] / steps_per_s if steps_per_s \
        else None
    # ... and the cores the graph needs to hold the nominal rate at that cost per step
    out['graph_cpu_cores_at_rate'] = (out['graph_cpu_seconds_per_step'] * rate_hz
                                      if steps_per_s else None)
    return out


# ----------------------------------------------------------------------------- 4. the core

def measure_core(duration, batch, batch_duration=2.0, workers=None):
    """
    Measure the core simulator: one walker (x real time) and a batch (walker-seconds per s).

    The scenario of ``iwalker demo``: figure eight, SMC + HGO, adaptive, encoder noise, 1 kHz.
    The batch runs once in this process (``iwalker sim --batch``'s default) and, on a computer
    with more than one CPU, once split over ``workers`` processes (``--workers``).
    """
    from .core import sim
    base = dict(trajectory='figure_eight', controller='smc', observer='hgo', adaptive=True,
                rate=1000.0, noise=0.02, record_every=0.0)
    cfg = sim.SimConfig(duration=duration, **base)
    t0, c0 = time.perf_counter(), time.process_time()
    sim.simulate(cfg)
    wall1, cpu1 = time.perf_counter() - t0, time.process_time() - c0
    simulated = duration + cfg.preroll
    out = {'rate_hz': 1000.0, 'sim_time_s': simulated, 'single_wall_time_s': wall1,
           'single_cpu_time_s': cpu1, 'single_speed_x_realtime': simulated / wall1,
           'single_speed_x_realtime_per_cpu': simulated / cpu1 if cpu1 > 0 else None,
           'batch_size': batch}
    loads = [26.0 + 30.0 * i / max(1, batch - 1) for i in range(batch)]
    workers = os.cpu_count() or 1 if workers is None else workers
    # the batch engine's loops are compiled once per computer (numba, cached on disk) and
    # loaded once per process: that is set-up, timed apart from the throughput
    t0 = time.perf_counter()
    sim.simulate(sim.SimConfig(duration=0.1, load_mass=[36.0] * 2, seed=[1, 2],
                               engine='vector', **base))
    out['batch_setup_time_s'] = time.perf_counter() - t0
    out['batch_compiled'] = sim.compiled()
    # one walker through the compiled loop (iwalker sim --engine vector), set-up done above
    if out['batch_compiled']:
        t0 = time.perf_counter()
        sim.simulate(sim.SimConfig(duration=duration, engine='vector', **base))
        out['single_compiled_wall_time_s'] = wall = time.perf_counter() - t0
        out['single_compiled_speed_x_realtime'] = simulated / wall
    for label, n in (('batch', 1), ('batch_parallel', workers)):
        if label == 'batch_parallel' and (n < 2 or batch < 2):
            continue
        cfgb = sim.SimConfig(duration=batch_duration, load_mass=loads,
                             seed=list(range(1, batch + 1)), workers=n, **base)
        t0, c0 = time.perf_counter(), time.process_time()
        sim.simulate(cfgb)
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        walker_s = batch * (batch_duration + cfgb.preroll)
        out.update({f'{label}_workers': n, f'{label}_sim_time_s': batch_duration + cfgb.preroll,
                    f'{label}_wall_time_s': wall,
                    f'{label}_walker_seconds_per_s': walker_s / wall})
        if n == 1:
            # per second of CPU: what an idle core does, whatever else this computer runs
            out['batch_cpu_time_s'] = cpu
            out['batch_walker_seconds_per_cpu_second'] = walker_s / cpu if cpu > 0 else None
    return out


# ----------------------------------------------------------------------------- profiles

PROFILE_BUCKETS = ('executor', 'take + messages', 'publish', 'node code', 'core maths', 'numpy',
                   'other')


def _bucket(filename, func):
    if 'numpy' in filename or 'numpy' in func:
        return 'numpy'
    if '_rclpy_pybind11.publish' in func:
        return 'publish'                     # serialization + DDS write, in C
    if '_rclpy_pybind11.take' in func or '/msg/_' in filename or '/srv/_' in filename:
        return 'take + messages'             # deserialization and message objects
    if '/iwalker_ros/core/' in filename:
        return 'core maths'
    if '/iwalker_ros/nodes/' in filename:
        return 'node code'
    if ('/rclpy/' in filename or '_rclpy_pybind11' in func or 'contextlib' in filename
            or filename.endswith('bench.py')
            or 'threading' in filename or 'inspect' in filename or 'importlib' in filename):
        return 'executor'                    # wait sets, tasks, callback groups, timers
    return 'other'


def summarize_profile(path):
    """Share of the executor thread's CPU per bucket of a cProfile dump (thread_time)."""
    import pstats
    st = pstats.Stats(path)
    total = sum(v[2] for v in st.stats.values())
    out = {b: 0.0 for b in PROFILE_BUCKETS}
    for (filename, _, func), v in st.stats.items():
        bucket = _bucket(filename, func)
        callers = v[4]
        if filename == '~' and bucket == 'other' and callers:
            # a builtin (getattr, list.extend, ...) counts where it was called from
            spent = sum(c[2] for c in callers.values()) or 1.0
            for (cf, _, cfunc), c in callers.items():
                out[_bucket(cf, cfunc)] += v[2] * c[2] / spent
            continue
        out[bucket] += v[2]                      # tottime
    top = sorted(st.stats.items(), key=lambda kv: -kv[1][2])[:8]
    return {'cpu_s': total,
            'fractions': {b: (v / total if total else 0.0) for b, v in out.items()},
            'top': [{'function': f'{os.path.basename(k[0])}:{k[1]}({k[2]})', 'calls': v[1],
                     'tottime_s': v[2]} for k, v in top]}


def format_profiles(profiles):
    """Where the time goes, per profiled process."""
    width = max([len(n) for n in profiles] + [7]) + 1
    lines = ['', "profile: share of each node's executor-thread CPU (cProfile, thread time)",
             f"{'process':<{width}}" + ''.join(f'{b[:10]:>11}' for b in PROFILE_BUCKETS)]
    for name, pr in profiles.items():
        lines.append(f'{name:<{width}}' + ''.join(
            f"{pr['fractions'][b] * 100:>10.1f}%" for b in PROFILE_BUCKETS))
    return '\n'.join(lines)


# ----------------------------------------------------------------------------- report

def _ms(v):
    if v is None:
        return '-'
    ms = v * 1e3
    return f'{ms:.2f}' if ms < 10 else (f'{ms:.1f}' if ms < 100 else f'{ms:.0f}')


def _cores(v):
    return '-' if v is None else f'{v:.2f}'


def _num(v):
    return '-' if v is None else f'{v:.0f}'


def _us(v):
    return '-' if v is None else f'{v * 1e6:.0f}'


def _pct(v):
    return '-' if v is None else f'{v * 100:.1f}'


def _over_floor(res):
    """
    Add latency_p50/p99_over_floor: graph latency as multiples of the floor's round trip.

    The round trip (ping -> echo -> ping) is two hops, like joint_states -> velocity_observer ->
    wheel_states -> dynamic_controller -> wheel_effort_cmd: the smallest that path can be.
    """
    floor = res.get('floor') or {}
    for r in res.get('realtime') or []:
        f = floor.get(r['executor'])
        for q in ('p50', 'p99'):
            ok = f and r.get(f'latency_{q}_s') is not None and f[f'round_trip_{q}_s']
            r[f'latency_{q}_over_floor'] = (r[f'latency_{q}_s'] / f[f'round_trip_{q}_s']
                                            if ok else None)


def format_table(res):
    """Format the measurements as readable text tables (ms, %, Hz)."""
    lines = []
    m = res['machine']
    lines.append(f"iwalker bench: {m['cpu_count']} CPUs, {m['platform']}, Python {m['python']}, "
                 f"{m['rmw']}; {res['duration_s']:g} s per measurement; load average "
                 f"{m['load_average_1min']:.1f} at the start")
    floor = res.get('floor')
    if floor:
        lines += ['', '1. floor: JointState round trip between two processes (ping-pong, ms)',
                  f"{'executor':<28}{'p50':>8}{'p99':>8}{'max':>8}{'round trips/s':>15}"]
        for name, f in floor.items():
            lines.append(f"{name:<28}{_ms(f['round_trip_p50_s']):>8}"
                         f"{_ms(f['round_trip_p99_s']):>8}{_ms(f['round_trip_max_s']):>8}"
                         f"{f['round_trips_per_s']:>15.0f}")
    rt = res.get('realtime')
    if rt:
        lines += ['', '2. node graph on the wall clock: joint_states -> wheel_effort_cmd latency '
                  '(ms; x floor = multiple of the round trip)',
                  f"{'Hz':>5} {'executor':<16}{'processes':<12}{'got Hz':>7}{'miss %':>7}"
                  f"{'skip %':>7}{'p50':>7}{'p99':>7}{'max':>7}{'p50 x':>6}{'p99 x':>6}"
                  f"{'probe':>6}{'jit99':>6}{'CPU %':>7}{'us/st':>6}{'need':>6}{'load':>5}"]
        for r in rt:
            def x(v):
                return '-' if v is None else f'{v:.0f}'
            lines.append(
                f"{r['rate_hz']:>5.0f} {r['executor']:<16}{r['processes']:<12}"
                f"{r['achieved_rate_hz']:>7.0f}{_pct(r['missed_cycle_fraction']):>7}"
                f"{_pct(r['skipped_step_fraction']):>7}"
                f"{_ms(r['latency_p50_s']):>7}{_ms(r['latency_p99_s']):>7}"
                f"{_ms(r['latency_max_s']):>7}{x(r.get('latency_p50_over_floor')):>6}"
                f"{x(r.get('latency_p99_over_floor')):>6}{_ms(r['probe_delay_p50_s']):>6}"
                f"{_ms(r['step_jitter_p99_s']):>6}{_pct(r['graph_cpu_cores']):>7}"
                f"{_us(r['graph_cpu_seconds_per_step']):>6}"
                f"{_cores(r['graph_cpu_cores_at_rate']):>6}{r['load_average_1min']:>5.1f}")
        lines += ['(miss: steps without their command within one period; skip: plant steps '
                  "that did not happen; probe: the probe's own joint_states delay; jit99: p99 "
                  'of |step interval - period|; CPU: % of one core, whole graph; us/st: graph CPU '
                  'microseconds per plant step; need: cores the graph needs at the nominal '
                  'rate (us/st x Hz); load: 1 min load average of this computer)']
        prios = sorted({r.get('plant_realtime_priority') or 0 for r in rt})
        lines.append('plant scheduling (it stands in for the drives): ' + ', '.join(
            f'SCHED_FIFO {p}' if p else 'normal' for p in prios)
            + ('' if prios == [0] else ' (normal in one_process: never a whole graph)'))
        lag = [r for r in rt if (r.get('stamp_lag_max_s') or 0.0) > 0.1]
        if lag:
            worst = max(r['stamp_lag_max_s'] for r in lag)
            lines.append(f"note: in {len(lag)} of {len(rt)} runs the plant's stamps fell behind "
                         f"the wall clock (skipped steps; up to {worst:.2f} s): nodes that "
                         f"compare stamps with their clock saw stale input")
        per = [r for r in rt if r['node_cpu_cores']]
        if per:
            names = list(per[0]['node_cpu_cores'])
            short = {n: n.replace('_controller', '').replace('_identifier', '')
                     .replace('_generator', '').replace('velocity_', '') for n in names}
            lines += ['', 'CPU % of one core per node (one process per node)',
                      f"{'Hz':>5} {'executor':<16}" + ''.join(f'{short[n]:>13}' for n in names)
                      + f"{'probe':>7}"]
            for r in per:
                lines.append(f"{r['rate_hz']:>5.0f} {r['executor']:<16}" + ''.join(
                    f"{_pct(r['node_cpu_cores'][n]):>13}" for n in names)
                    + f"{_pct(r['probe_cpu_cores']):>7}")
    ls = res.get('lockstep')
    if ls:
        lines += ['', '3. node graph in lockstep on sim time']
        for r in ls:
            lines.append(f"{r['rate_hz']:>5.0f} Hz {r['executor']:<16}{r['processes']:<12}"
                         f"{r['sim_seconds_per_wall_second']:6.3f} sim s per wall s "
                         f"({r['steps_per_s']:.0f} steps/s), graph CPU "
                         f"{_pct(r['graph_cpu_cores'])} % = "
                         f"{_us(r['graph_cpu_seconds_per_step'])} us per step, "
                         f"load {r['load_average_1min']:.1f}")
    core = res.get('core')
    if core:
        lines += ['', f"4. core simulator alone (no ROS): figure eight, SMC + HGO, adaptive, "
                  f"{core['rate_hz']:g} Hz",
                  f"one walker: {core['single_speed_x_realtime']:.0f}x real time "
                  f"({_num(core['single_speed_x_realtime_per_cpu'])}x per CPU second) through "
                  f"the component classes"
                  + (f"; {core['single_compiled_speed_x_realtime']:.0f}x compiled "
                     f"(--engine vector)" if 'single_compiled_speed_x_realtime' in core
                     else ''),
                  f"batch of {core['batch_size']}: {core['batch_walker_seconds_per_s']:.0f} "
                  f"walker-seconds per second "
                  f"({_num(core['batch_walker_seconds_per_cpu_second'])} per CPU second)"
                  + (f"; {core['batch_parallel_walker_seconds_per_s']:.0f} on "
                     f"{core['batch_parallel_workers']} worker processes"
                     if 'batch_parallel_workers' in core else ''),
                  'batch engine: ' + ('compiled loops (numba)' if core['batch_compiled']
                                      else 'no numba: walker by walker')
                  + f", set-up {core['batch_setup_time_s']:.2f} s (not timed above)"]
    if res.get('profiles'):
        lines.append(format_profiles(res['profiles']))
    for err in res.get('errors', []):
        lines.append(f'ERROR: {err}')
    return '\n'.join(lines)


def _machine():
    return {'cpu_count': os.cpu_count(), 'platform': platform.platform(),
            'load_average_1min': os.getloadavg()[0],
            'python': platform.python_version(),
            'rmw': os.environ.get('RMW_IMPLEMENTATION', 'rmw_fastrtps_cpp (default)')}


def _csv(text, allowed, what):
    items = [s.strip() for s in text.split(',') if s.strip()]
    bad = [s for s in items if s not in allowed]
    if bad or not items:
        raise argparse.ArgumentTypeError(f'{what} {text!r} is invalid: allowed a comma list of '
                                         f"{', '.join(allowed)}")
    return items


def _rates(text):
    try:
        rates = [float(s) for s in text.split(',') if s.strip()]
    except ValueError:
        rates = []
    if not rates or not all(1.0 <= r <= 20000.0 for r in rates):
        raise argparse.ArgumentTypeError(f'--rates {text!r} is invalid: allowed a comma list '
                                         f'of rates in [1, 20000] Hz')
    return rates


def _parser():
    p = argparse.ArgumentParser(prog='iwalker bench', description=__doc__.split('\n')[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument('--quick', action='store_true',
                   help='short run: 1 s windows, 500 Hz and 1 kHz only, 2 s core runs')
    p.add_argument('--duration', type=float, default=None,
                   help='measurement window per configuration, s (default 5, --quick 1)')
    p.add_argument('--json', action='store_true', help='print one JSON object instead of tables')
    p.add_argument('--sections', type=lambda s: _csv(s, SECTIONS, '--sections'),
                   default=list(SECTIONS), help='comma list of ' + ','.join(SECTIONS))
    p.add_argument('--rates', type=_rates, default=None,
                   help='inner-loop rates of the real-time graph, Hz (default 250,500,1000)')
    p.add_argument('--executors', type=lambda s: _csv(s, EXECUTORS, '--executors'),
                   default=list(EXECUTORS), help='comma list of ' + ','.join(EXECUTORS))
    p.add_argument('--modes', type=lambda s: _csv(s, MODES, '--modes'), default=list(MODES),
                   help='comma list of ' + ','.join(MODES))
    p.add_argument('--lockstep-rate', type=lambda s: _rates(s)[0], default=1000.0,
                   help='inner-loop rate of the lockstep measurement, Hz (default 1000)')
    p.add_argument('--batch', type=int, default=None,
                   help='walkers in the batched core measurement (default 1000, --quick 100)')
    p.add_argument('--domain-id', type=int, default=None,
                   help='ROS domain of the benchmark graph (default: a private one, 101-200)')
    p.add_argument('--profile', metavar='DIR', default=None,
                   help='cProfile every node process into DIR and report where the time goes '
                        '(the profiler slows the nodes: do not quote those rates)')
    p.add_argument('--log-dir', metavar='DIR', default=None,
                   help='keep every child process log in DIR (default: a temporary directory)')
    p.add_argument('--plant-priority', type=int, default=10, metavar='N',
                   help='SCHED_FIFO priority of the simulated plant on the wall clock (it '
                        'stands in for the drives, which keep their own time); 0 = normal '
                        'scheduling; never given to a whole graph in one process (default 10; '
                        'needs root or CAP_SYS_NICE, else the plant warns and runs normally)')
    p.add_argument('--keep-going', action='store_true',
                   help='record a failed measurement as an error and continue')
    return p


def _fail(text):
    print(f'iwalker bench: {text}', file=sys.stderr)
    return 2


def main(argv=None):
    """``iwalker bench``: run the measurements, print a table (or ``--json``)."""
    args = _parser().parse_args(argv)
    duration = args.duration if args.duration is not None else (1.0 if args.quick else 5.0)
    if not (duration > 0 and math.isfinite(duration)):
        return _fail(f'--duration {duration} is invalid: must be > 0 s')
    rates = args.rates or ([500.0, 1000.0] if args.quick else [250.0, 500.0, 1000.0])
    batch = args.batch if args.batch is not None else (100 if args.quick else 1000)
    if batch < 1:
        return _fail(f'--batch {batch} is invalid: must be >= 1')
    if not 0 <= args.plant_priority <= 99:
        return _fail(f'--plant-priority {args.plant_priority} is invalid: allowed 0..99')
    domain = args.domain_id if args.domain_id is not None else 101 + os.getpid() % 100
    if not 0 <= domain <= 232:
        return _fail(f'--domain-id {domain} is invalid: allowed 0..232')
    if args.profile:
        os.makedirs(args.profile, exist_ok=True)
    warmup = 0.5 if args.quick else 1.0
    res = {'machine': _machine(), 'duration_s': duration, 'ros_domain_id': domain,
           'namespace': NAMESPACE, 'probe_executor': 'events'}
    errors = []

    def attempt(label, fn, *a, **kw):
        print(f'iwalker bench: {label} ...', file=sys.stderr, flush=True)
        try:
            return fn(*a, **kw)
        except BenchError as exc:
            if not args.keep_going:
                raise
            errors.append(f'{label}: {exc}')
            return None

    # the probe and the pinger live in this process, on the private domain
    os.environ['ROS_DOMAIN_ID'] = str(domain)
    os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    ros = any(s in args.sections for s in ('floor', 'realtime', 'lockstep'))
    try:
        if ros:
            from .nodes.common import init_ros
            init_ros()
        with tempfile.TemporaryDirectory(prefix='iwalker_bench_') as tmp:
            logdir = args.log_dir or tmp
            os.makedirs(logdir, exist_ok=True)
            with Children(_child_env(domain), logdir) as children:
                _run_ros(args, res, attempt, children, duration, rates, warmup)
        if 'core' in args.sections:
            print('iwalker bench: core simulator ...', file=sys.stderr, flush=True)
            res['core'] = measure_core(2.0 if args.quick else 10.0, batch)
    except BenchError as exc:
        print(f'iwalker bench: {exc}', file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print('iwalker bench: interrupted; every node stopped', file=sys.stderr)
        return 130
    except Exception as exc:  # noqa: B902 - Ctrl-C inside rclpy ends this way
        if type(exc).__name__ != 'ExternalShutdownException':
            raise
        print('iwalker bench: interrupted; every node stopped', file=sys.stderr)
        return 130
    finally:
        if ros:
            import rclpy
            rclpy.try_shutdown()
    _over_floor(res)
    if args.profile:
        import glob
        res['profiles'] = {os.path.basename(p)[:-5]: summarize_profile(p)
                           for p in sorted(glob.glob(os.path.join(args.profile, '*.prof')))}
    if errors:
        res['errors'] = errors
    print(json.dumps(res, indent=2) if args.json else format_table(res))
    return 1 if errors else 0


def _run_ros(args, res, attempt, children, duration, rates, warmup):
    if 'floor' in args.sections:
        res['floor'] = {}
        for ex in args.executors:
            r = attempt(f'floor {ex}', measure_floor, ex, duration, children)
            if r:
                res['floor'][ex] = r
        ex = args.executors[-1]
        r = attempt(f'floor {ex} serialized', measure_floor, ex, duration, children, raw=True)
        if r:
            res['floor'][f'{ex}_serialized'] = r
    if 'realtime' in args.sections:
        res['realtime'] = []
        for mode in args.modes:
            for ex in args.executors:
                for rate in rates:
                    r = attempt(f'real time {rate:g} Hz {ex} {mode}', measure_graph, rate, ex,
                                mode, duration, children, warmup=warmup,
                                profile_dir=args.profile, plant_priority=args.plant_priority)
                    if r:
                        res['realtime'].append(r)
    if 'lockstep' in args.sections:
        res['lockstep'] = []
        for ex in args.executors:
            for mode in args.modes:
                r = attempt(f'lockstep {args.lockstep_rate:g} Hz {ex} {mode}', measure_graph,
                            args.lockstep_rate, ex, mode, duration, children, lockstep=True,
                            warmup=warmup, profile_dir=args.profile)
                if r:
                    res['lockstep'].append(r)


if __name__ == '__main__':
    if len(sys.argv) == 3 and sys.argv[1] == '--child':
        sys.exit(_child(json.loads(sys.argv[2])))
    sys.exit(main(sys.argv[1:]))
