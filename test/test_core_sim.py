"""The closed-loop simulator: a batch gives the walkers of single runs; bad settings refused."""
import math

import numpy as np
import pytest

from iwalker_ros.core.metrics import KEYS
from iwalker_ros.core.params import ParameterError
from iwalker_ros.core.sim import SimConfig, simulate, thesis_cg

CASES = [
    dict(controller='smc'),
    dict(controller='pd', observer='smo', noise=0.02),
    dict(controller='smc', observer='hgo', noise=0.02, counts_per_rev=4096),
    dict(controller='pi', trajectory='circle'),
    dict(controller='pd', observer='differentiator', noise=0.01, pose_source='truth'),
    dict(controller='smc', observer='smo', noise=0.02, adaptive=True,
         gains={'smo_boundary': 0.01}),
    dict(controller='pd', observer='hgo', adaptive=True, trajectory='straight',
         noise_model='gaussian', noise=0.01),
]
IDS = ['smc', 'pd-smo', 'smc-hgo-counts', 'pi-circle', 'pd-diff-truth', 'smc-smo-adaptive',
       'pd-hgo-adaptive-gauss']


def compare(batch, singles, rtol):
    for i, one in enumerate(singles):
        for key, v in one.metrics.items():
            if key == 'wall_time_s' or v is None:
                continue
            b = batch.metrics[key]
            if key in ('identified_theta', 'true_theta'):
                np.testing.assert_allclose(np.asarray(b)[:, i], v, rtol=rtol, err_msg=key)
            elif key == 'sim_time_s':
                assert b == v
            else:
                assert b[i] == pytest.approx(v, rel=rtol, abs=1e-15), key


@pytest.mark.parametrize('case', CASES, ids=IDS)
def test_vector_engine_gives_the_single_walker_results(case):
    common = dict(duration=15.0, transient=5.0, record_every=0.05, **case)
    loads, seeds = [26.0, 46.0], [3, 4]
    batch = simulate(SimConfig(load_mass=loads, seed=seeds, engine='vector', **common))
    singles = [simulate(SimConfig(load_mass=m, seed=s, **common)) for m, s in zip(loads, seeds)]
    compare(batch, singles, rtol=1e-6)
    for key in ('x', 'y', 'tau_r', 'west_l', 'ox', 'load_mass'):
        if key in singles[0].traces:
            for i, one in enumerate(singles):
                np.testing.assert_allclose(batch.traces[key][:, i], one.traces[key],
                                           rtol=1e-6, atol=1e-9, err_msg=key)


@pytest.mark.parametrize('case', CASES[1:3] + CASES[5:6], ids=IDS[1:3] + IDS[5:6])
def test_one_walker_on_the_compiled_engine_gives_the_component_classes_results(case):
    common = dict(duration=10.0, transient=3.0, record_every=0.05, load_mass=31.0, seed=5,
                  **case)
    fast = simulate(SimConfig(engine='vector', **common))
    ref = simulate(SimConfig(engine='loop', **common))
    compare(_as_batch(fast), [ref], rtol=1e-6)
    assert isinstance(fast.metrics['rms_position_error_m'], float)
    for key in ('x', 'tau_r', 'ox'):
        np.testing.assert_allclose(fast.traces[key], ref.traces[key], rtol=1e-6, atol=1e-9,
                                   err_msg=key)


def test_auto_runs_one_walker_compiled_only_where_its_set_up_pays():
    from iwalker_ros.core.sim import _Setup, one_walker_engine
    assert one_walker_engine(_Setup(SimConfig(duration=30.0))) == 'loop'
    assert one_walker_engine(_Setup(SimConfig())) == 'vector'      # one figure eight, 251 s
    assert one_walker_engine(_Setup(SimConfig(engine='loop'))) == 'loop'
    assert one_walker_engine(_Setup(SimConfig(duration=1.0, engine='vector'))) == 'vector'


def _as_batch(res):
    m = {k: ([[x] for x in v] if k in ('identified_theta', 'true_theta') else
             v if k == 'sim_time_s' or v is None else [v]) for k, v in res.metrics.items()}
    return type(res)(m, res.traces, res.config, res.messages)


def test_batch_of_loads_and_seeds_differs_per_walker_and_repeats_exactly():
    cfg = SimConfig(load_mass=[26.0, 26.0, 46.0], seed=[1, 2, 1], observer='smo', noise=0.02,
                    duration=25.0, transient=5.0, record_every=0)
    a, b = simulate(cfg), simulate(cfg)
    assert a.metrics['rms_position_error_m'] == b.metrics['rms_position_error_m']
    rms = a.metrics['rms_position_error_m']
    assert len(set(rms)) == 3                  # another seed or another load: another walker
    assert len(a.metrics['max_abs_torque_nm']) == 3


def test_workers_split_a_batch_without_changing_it():
    cfg = dict(load_mass=[26.0, 31.0, 41.0, 46.0], seed=[1, 2, 3, 4], observer='hgo',
               noise=0.02, duration=8.0, transient=2.0, record_every=0.1)
    one = simulate(SimConfig(**cfg))
    two = simulate(SimConfig(workers=2, **cfg))
    for key in KEYS:
        if key != 'wall_time_s':
            assert one.metrics[key] == two.metrics[key], key
    np.testing.assert_array_equal(one.traces['x'], two.traces['x'])


NO_NUMBA = """
import json, sys
sys.modules['numba'] = None                 # as on a computer without numba
from iwalker_ros.core import fused
from iwalker_ros.core.sim import SimConfig, simulate
cfg = dict(load_mass=[26.0, 46.0], seed=[3, 4], controller='smc', observer='hgo', noise=0.02,
           adaptive=True, duration=2.0, transient=0.5, record_every=0)
out = {'compiled': fused.available()}
for engine in ('vector', 'loop'):
    out[engine] = simulate(SimConfig(engine=engine, **cfg)).metrics
print(json.dumps(out))
"""


def test_the_batch_engine_is_compiled_here():
    from iwalker_ros.core import fused
    assert fused.available(), 'numba is missing: make setup installs it (setup.py extra "sim")'


def test_without_numba_the_vector_engine_runs_in_python_with_the_same_results():
    import json
    import subprocess
    import sys
    out = subprocess.run([sys.executable, '-c', NO_NUMBA], capture_output=True, text=True,
                         timeout=300)
    assert out.returncode == 0, out.stderr
    res = json.loads(out.stdout)
    assert res['compiled'] is False
    for key in ('rms_position_error_m', 'max_abs_torque_nm', 'identified_load_mass_kg'):
        np.testing.assert_allclose(res['vector'][key], res['loop'][key], rtol=1e-6,
                                   err_msg=key)


def test_workers_split_a_compiled_batch_without_changing_it():
    n = 20                                         # the vector engine from 16 walkers
    cfg = dict(load_mass=list(np.linspace(26.0, 46.0, n)), seed=list(range(1, n + 1)),
               observer='smo', noise=0.02, adaptive=True, duration=6.0, transient=2.0,
               record_every=0.1)
    one = simulate(SimConfig(**cfg))
    two = simulate(SimConfig(workers=2, **cfg))
    for key in KEYS:
        if key != 'wall_time_s':
            np.testing.assert_allclose(one.metrics[key], two.metrics[key], rtol=1e-9,
                                       err_msg=key)
    np.testing.assert_allclose(one.traces['x'], two.traces['x'], rtol=1e-9)


def test_metrics_object_has_the_design_keys():
    r = simulate(SimConfig(observer='smo', noise=0.02, adaptive=True, duration=25.0,
                           record_every=0))
    m = r.metrics
    assert set(KEYS) <= set(m)
    assert m['sim_time_s'] == 25.0
    for key in KEYS:
        assert m[key] is None or (isinstance(m[key], float) and math.isfinite(m[key])), key
    assert m['identified_load_mass_kg'] > 10.0


def test_cg_offset_defaults_to_the_thesis_pair_of_the_load():
    assert [thesis_cg(m) for m in (26.0, 36.0, 46.0)] == [0.18, 0.1125, 0.0818]
    assert thesis_cg(40.5) == pytest.approx(36 * 0.1125 / 40.5)


@pytest.mark.parametrize('kw,name', [
    (dict(controller='lqr'), 'controller'),
    (dict(observer='kalman'), 'observer'),
    (dict(rate=0.0), 'rate'),
    (dict(rate=float('nan')), 'rate'),
    (dict(rate=100.0, outer_rate=200.0), 'outer_rate'),
    (dict(duration=-1.0), 'duration'),
    (dict(noise=-0.01), 'noise'),
    (dict(noise_model='pink'), 'noise_model'),
    (dict(counts_per_rev=-5), 'counts_per_rev'),
    (dict(seed=-1), 'seed'),
    (dict(seed=1.5), 'seed'),
    (dict(load_mass=0.0), 'load_mass'),
    (dict(load_mass=[26.0, 'x']), 'load_mass'),
    (dict(load_mass=[26.0, 36.0], seed=[1, 2, 3]), 'seed'),
    (dict(cg_offset=2.0), 'cg_offset'),
    (dict(initial_pose=(0.0, 1.0)), 'initial_pose'),
    (dict(pose_source='gps'), 'pose_source'),
    (dict(adaptive=True, controller='pi'), 'adaptive'),
    (dict(adaptive='yes'), 'adaptive'),
    (dict(transient=-1.0), 'transient'),
    (dict(gains={'kp': -1.0}), 'kp'),
    (dict(gains={'hgo_epsilon': 0.0}), 'hgo_epsilon'),
    (dict(gains={'k_gain': 1.0}), 'k_gain'),
    (dict(walker={'wheel_radius': 0.0}), 'walker.wheel_radius'),
    (dict(walker={'tyre': 1.0}), 'walker.tyre'),
    (dict(trajectory='spiral'), 'spiral'),
    (dict(trajectory_params={'radius': -1.0}), 'radius'),
    (dict(engine='gpu', load_mass=[26.0, 46.0]), 'engine'),
    (dict(workers=0), 'workers'),
])
def test_invalid_settings_are_refused_with_a_message_naming_them(kw, name):
    with pytest.raises(ParameterError) as err:
        simulate(SimConfig(**{'duration': 1.0, **kw}))
    assert name in str(err.value)
