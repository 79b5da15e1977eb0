"""
Smoke test of ``iwalker bench``: a very short run gives every measurement, with sane values.

Speed is never asserted (it depends on the machine and its load); the test checks that each
section measures something and reports it under the documented keys, in SI units, and that bad
options are refused with a message naming them.
"""
import json
import math
import os
from pathlib import Path
import subprocess
import sys

REPO = Path(__file__).resolve().parents[1]
DOMAIN_ID = '87'   # this test module's own ROS domain (other engineers test concurrently)
NODES = {'sim_plant', 'velocity_observer', 'dynamic_controller', 'backstepping_controller',
         'trajectory_generator', 'rls_identifier'}


def bench(*args, timeout=180):
    env = dict(os.environ, ROS_DOMAIN_ID=DOMAIN_ID, ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST',
               PYTHONPATH=str(REPO))
    return subprocess.run([sys.executable, '-m', 'iwalker_ros.cli', 'bench', *args], cwd=REPO,
                          env=env, capture_output=True, text=True, timeout=timeout)


def positive(v):
    return isinstance(v, float) and math.isfinite(v) and v > 0.0


def fraction(v):
    return isinstance(v, float) and 0.0 <= v <= 1.0


def ordered(d, prefix):
    return d[f'{prefix}_p50_s'] <= d[f'{prefix}_p99_s'] <= d[f'{prefix}_max_s']


def test_quick_run_reports_every_measurement():
    proc = bench('--quick', '--json', '--duration', '0.5', '--rates', '500',
                 '--executors', 'events', '--modes', 'per_node', '--batch', '3',
                 '--domain-id', DOMAIN_ID)
    assert proc.returncode == 0, proc.stderr[-3000:]
    res = json.loads(proc.stdout)

    assert res['duration_s'] == 0.5 and res['ros_domain_id'] == int(DOMAIN_ID)
    assert res['machine']['cpu_count'] >= 1

    # 1. floor: ping-pong with objects and serialized
    assert set(res['floor']) == {'events', 'events_serialized'}
    for f in res['floor'].values():
        assert positive(f['round_trip_p50_s']) and ordered(f, 'round_trip')
        assert f['samples'] > 0 and positive(f['round_trips_per_s'])

    # 2. the graph on the wall clock
    (rt,) = res['realtime']
    assert (rt['rate_hz'], rt['executor'], rt['processes']) == (500.0, 'events', 'per_node')
    assert positive(rt['achieved_rate_hz']) and rt['steps'] > 0 and rt['answered_steps'] > 0
    for key in ('missed_cycle_fraction', 'skipped_step_fraction', 'late_command_fraction'):
        assert fraction(rt[key]), key
    assert positive(rt['latency_p50_s']) and ordered(rt, 'latency')
    # the loop's latency is taken where the command lands: at the plant (one hop fewer than
    # at the probe)
    assert rt['latency_measured_at'] == 'plant'
    assert isinstance(rt['plant_realtime_priority'], int) and rt['plant_realtime_priority'] >= 0
    assert positive(rt['probe_latency_p50_s'])
    assert rt['probe_latency_p50_s'] <= rt['probe_latency_p99_s']
    assert ordered(rt, 'path_latency')
    assert positive(rt['probe_delay_p50_s'])
    assert positive(rt['latency_p50_over_floor'])
    assert set(rt['node_cpu_cores']) == NODES
    assert all(isinstance(v, float) and v >= 0.0 for v in rt['node_cpu_cores'].values())
    assert math.isclose(rt['graph_cpu_cores'], sum(rt['node_cpu_cores'].values()))

    # 3. lockstep on sim time
    (ls,) = res['lockstep']
    assert ls['rate_hz'] == 1000.0
    assert positive(ls['sim_seconds_per_wall_second']) and positive(ls['steps_per_s'])
    # every step is 1 ms of sim time
    assert math.isclose(ls['sim_seconds_per_wall_second'] * 1000.0, ls['steps_per_s'],
                        rel_tol=0.05)

    # 4. the core alone
    core = res['core']
    assert positive(core['single_speed_x_realtime']) and core['batch_size'] == 3
    assert positive(core['batch_walker_seconds_per_s'])
    assert core['batch_compiled'] is True and positive(core['single_compiled_speed_x_realtime'])


def test_table_is_the_default_output():
    proc = bench('--sections', 'core', '--quick', '--batch', '2')
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert 'x real time' in proc.stdout and 'walker-seconds per second' in proc.stdout
    assert 'compiled loops (numba)' in proc.stdout


def test_bad_options_are_refused_by_name():
    for args, word in ((['--sections', 'core,warp'], 'warp'), (['--rates', '0'], '--rates'),
                       (['--duration', '-1'], '--duration'), (['--batch', '0'], '--batch'),
                       (['--executors', 'multi'], 'multi'),
                       (['--plant-priority', '100'], '--plant-priority')):
        proc = bench(*args, timeout=60)
        assert proc.returncode == 2, (args, proc.stderr)
        assert word in proc.stderr, (args, proc.stderr)
