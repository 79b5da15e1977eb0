"""``iwalker sim``: JSON and tables, Monte Carlo batches, plots, parameter files, bad flags."""
import json

import pytest

from iwalker_ros.cli import main as iwalker
from iwalker_ros.core.metrics import KEYS

PNG = b'\x89PNG\r\n\x1a\n'


def run(capsys, *args):
    code = iwalker(['sim', '--quiet', *args])
    out, err = capsys.readouterr()
    return code, out, err


def test_json_has_the_design_keys_in_si_units(capsys):
    code, out, _ = run(capsys, '--duration', '30', '--observer', 'smo', '--noise', '0.02',
                       '--adaptive', '--json')
    assert code == 0
    m = json.loads(out)
    assert set(KEYS) <= set(m)
    assert m['sim_time_s'] == 30.0
    assert 0.0 < m['rms_position_error_m'] < 0.01                # metres, not millimetres
    assert m['max_abs_torque_nm'] <= 3.0
    assert 10.0 < m['identified_load_mass_kg'] < 150.0
    assert m['observer_rms_velocity_error_rad_s'] > 0.0


def test_engine_vector_runs_one_walker_compiled_with_the_same_results(capsys):
    args = ('--duration', '25', '--observer', 'hgo', '--noise', '0.02', '--adaptive', '--json')
    outs = []
    for engine in ('loop', 'vector'):
        code, out, _ = run(capsys, '--engine', engine, *args)
        assert code == 0
        outs.append(json.loads(out))
    for key in ('rms_position_error_m', 'max_abs_torque_nm', 'identified_load_mass_kg'):
        assert outs[1][key] == pytest.approx(outs[0][key], rel=1e-6), key


def test_table_is_readable(capsys):
    code, out, _ = run(capsys, '--trajectory', 'circle', '--controller', 'pd', '--duration',
                       '25')
    assert code == 0
    assert 'RMS position error' in out and 'mm' in out and 'max |torque|' in out
    assert 'identified' not in out                                # not adaptive


def test_batch_prints_mean_p95_worst_over_loads_spread_26_to_46(capsys):
    code, out, _ = run(capsys, '--batch', '5', '--duration', '22', '--json')
    assert code == 0
    m = json.loads(out)
    assert m['walkers'] == 5
    assert m['load_mass_kg'][0] == 26.0 and m['load_mass_kg'][-1] == 46.0
    assert m['seed'] == [1, 2, 3, 4, 5]
    s = m['rms_position_error_m']
    assert set(s) >= {'mean', 'p95', 'worst'}
    assert s['worst'] >= s['p95'] >= s['mean'] > 0.0
    assert s['worst'] == max(m['per_walker']['rms_position_error_m'])
    code, out, _ = run(capsys, '--batch', '3', '--duration', '22', '--load-mass', '80')
    assert code == 0
    assert '3 walkers 70-90 kg' in out and 'p95' in out and 'worst' in out


def test_plot_writes_the_thesis_figures(capsys, tmp_path):
    code, out, _ = run(capsys, '--duration', '8', '--observer', 'hgo', '--noise', '0.02',
                       '--adaptive', '--plot', str(tmp_path / 'figs'))
    assert code == 0
    names = {p.name for p in (tmp_path / 'figs').iterdir()}
    assert {'xy_path.png', 'tracking_errors.png', 'torques.png', 'wheel_velocities.png',
            'observer.png', 'parameters.png'} <= names
    for p in (tmp_path / 'figs').iterdir():
        data = p.read_bytes()
        assert data.startswith(PNG) and len(data) > 10_000


def test_params_file_sets_walker_gains_and_truth(capsys, tmp_path):
    cfg = tmp_path / 'iwalker.yaml'
    cfg.write_text('/**:\n  ros__parameters:\n    walker:\n      torque_limit: 1.5\n'
                   'dynamic_controller:\n  ros__parameters:\n    control_law: pd\n'
                   '    kp: 8.5\n    rate_hz: 1000.0\n'
                   'sim_plant:\n  ros__parameters:\n    sim:\n      load_mass: 26.0\n')
    code, out, _ = run(capsys, '--params-file', str(cfg), '--trajectory', 'straight',
                       '--duration', '10', '--json')
    assert code == 0
    m = json.loads(out)
    assert 1.4 < m['max_abs_torque_nm'] <= 1.5                  # walker.torque_limit applied
    code, out, _ = run(capsys, '--params-file', str(cfg), '--duration', '22')
    assert 'figure_eight, pd,' in out and 'load 26 kg / 180.0 mm' in out


@pytest.mark.parametrize('args,flag', [
    (['--rate', '-5'], '--rate'),
    (['--rate', 'fast'], '--rate'),
    (['--noise', '-0.1'], '--noise'),
    (['--load-mass', '0'], '--load-mass'),
    (['--cg-offset', '3'], '--cg-offset'),
    (['--batch', '0'], '--batch'),
    (['--seed', '-2'], '--seed'),
    (['--duration', 'nan'], '--duration'),
    (['--controller', 'lqr'], '--controller'),
    (['--trajectory', 'spiral'], '--trajectory'),
    (['--gain', 'kp=-1'], '--gain kp'),
    (['--gain', 'kq=1'], '--gain kq'),
    (['--gain', 'kp'], '--gain'),
    (['--outer-rate', '500', '--rate', '100'], '--outer-rate'),
    (['--adaptive', '--controller', 'pi'], '--adaptive'),
    (['--params-file', '/nonexistent/iwalker.yaml'], '--params-file'),
])
def test_bad_values_exit_2_naming_the_flag(capsys, args, flag):
    code, out, err = run(capsys, *args)
    assert code == 2
    assert flag in err
    assert out == ''


def test_unstable_smc_rate_is_refused_or_adapted_with_the_reason(capsys):
    code, _, err = run(capsys, '--rate', '100', '--gain', 'smc_rate_policy=refuse',
                       '--duration', '2')
    assert code == 2 and 'unstable at 100 Hz' in err
    code, out, _ = run(capsys, '--rate', '100', '--duration', '2')
    assert code == 0 and 'note: ' in out and 'smc_epsilon widened' in out
