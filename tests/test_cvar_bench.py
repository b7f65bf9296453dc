"""bench/cvar.py at tiny size, so it cannot silently rot: two lead_brake windows whose every
future brakes (p = 1) and two where none does (p = 0), planned against one true draw and
against the log. (One dangerous draw is not enough: its lead brakes at another moment and
strength than the log's, and a plan for it drove into the log's in one of the two windows.)"""
import pytest

from bench import cvar


def test_cvar_bench_plans_against_true_draws_and_avoids_a_braking_lead_it_sees(tmp_path):
  out = cvar.main(['--seeds', '2', '--draws', '2', '--families', 'lead_brake', '--ps', '0,1',
                   '--batch_size', '2', '--workers', '1', '--rows', 'one draw,oracle', '--out',
                   str(tmp_path / 'cvar.md'), '--save', str(tmp_path / 'out.pkl')])
  assert not out[('lead_brake', 0.0)]['_dangerous'].any()
  assert out[('lead_brake', 1.0)]['_dangerous'].all()
  assert out[('lead_brake', 1.0)]['_draw_dangerous'].all()
  for key, o in out.items():
    assert not o['oracle']['into'].any(), key              # it sees the braking lead: brakes
    for row in ('one draw', 'oracle'):
      assert (o[row]['progress'] > 0.3).all(), (key, row)  # ... but does not stand still
  # without a dangerous future, one draw is the log's distribution exactly: nothing to hit
  assert not out[('lead_brake', 0.0)]['one draw']['collision'].any()
  never = out[('lead_brake', 0.0)]['oracle']['progress']
  brakes = out[('lead_brake', 1.0)]['oracle']['progress']
  assert (brakes < never).all(), (brakes, never)        # the same past; only the future differs
  text = (tmp_path / 'cvar.md').read_text()
  for needle in ('### collision %', '### drove into %', '### progress (of the log)',
                 '| lead_brake | 1 |', 'Paired difference from `one draw`', 'Power:'):
    assert needle in text, needle
  assert (tmp_path / 'cvar' / 'cvar_vs_p.png').stat().st_size > 5000
  # the saved results give the same report, without running anything
  again = cvar.main(['--report_from', str(tmp_path / 'out.pkl'), '--out',
                     str(tmp_path / 'again.md')])
  assert again.keys() == out.keys()
  body = lambda t: t.split('\n', 5)[5]                  # after the header (command, date, commit)
  assert body((tmp_path / 'again.md').read_text()) == body(text)


class _LogPredictor:
  """Stands in for a trained model's `net`: its M 'samples' are the logged future (an oracle
  predictor), so the learned rows must plan exactly what the oracle row plans."""

  @staticmethod
  def encode(params, batch):
    return batch

  @staticmethod
  def sample(params, enc, key, num_samples):
    return num_samples

  @staticmethod
  def states(enc, m):
    import jax.numpy as jnp
    return jnp.repeat(enc.future[:, None], m, axis=1)


def test_learned_rows_plan_against_the_predictors_samples():
  import types

  import numpy as np

  from configs import default
  model = types.SimpleNamespace(net=_LogPredictor())
  out = cvar.run(['lead_brake'], [1.0], [100000, 100001], 2, 2, default.get_config(),
                 rows=('oracle', 'learned cvar', 'learned medoid'), progress=False,
                 learned=(model, None, 3))
  o = out[('lead_brake', 1.0)]
  for row in ('learned cvar', 'learned medoid'):
    for k in ('collision', 'into'):
      np.testing.assert_array_equal(o[row][k], o['oracle'][k], err_msg=(row, k))
    np.testing.assert_allclose(o[row]['progress'], o['oracle']['progress'], rtol=1e-3)
  # several trained runs: rows named by label, each planned against its own predictor
  two = cvar.run(['lead_brake'], [1.0], [100000, 100001], 2, 2, default.get_config(),
                 progress=False, rows=('one draw', 'learned cvar (a)', 'learned medoid (a)',
                                       'learned cvar (b)', 'learned medoid (b)'),
                 learned={'a': (model, None, 3), 'b': (model, None, 1)})
  o2 = two[('lead_brake', 1.0)]
  np.testing.assert_array_equal(o2['learned cvar (a)']['collision'], o['learned cvar']['collision'])
  text = cvar.report(two, types.SimpleNamespace(seeds=[100000, 100001], draws=2,
                                                safety='circles'), 1.0)
  assert '`learned cvar (a)` − `learned medoid (a)`' in text
  assert '`learned cvar (b)` − `learned cvar (a)`' in text


def test_several_trained_runs_need_matching_configs_and_labels(tmp_path, capsys):
  for extra, msg in ((['--config', 'a.py,b.py,c.py'], '--config'),
                     (['--labels', 'one'], '--labels')):
    with pytest.raises(SystemExit) as e:
      cvar.main(['--trained', f'{tmp_path}/r1,{tmp_path}/r2', *extra, '--out',
                 str(tmp_path / 'x.md')])
    assert e.value.code == 2 and msg in capsys.readouterr().err
  assert not (tmp_path / 'x.md').exists()


def test_seed_summary_averages_the_seeds_rates_and_their_paired_differences():
  """Hand case: two recipes x two seeds, 4 windows; rates 25 / 75 % (a) and 0 / 50 % (b)."""
  import numpy as np
  hit = lambda *x: {'collision': np.array(x, bool)}
  o = {'learned cvar (a_s0)': hit(1, 0, 0, 0), 'learned medoid (a_s0)': hit(1, 1, 0, 0),
       'learned cvar (a_s1)': hit(1, 1, 1, 0), 'learned medoid (a_s1)': hit(1, 1, 1, 1),
       'learned cvar (b_s0)': hit(0, 0, 0, 0), 'learned medoid (b_s0)': hit(1, 0, 0, 0),
       'learned cvar (b_s1)': hit(1, 1, 0, 0), 'learned medoid (b_s1)': hit(1, 1, 1, 0)}
  text = '\n'.join(cvar.seed_summary({('cut_in', 0.3): o}, list(o)))
  # a: cvar 25 / 75 % -> 50 ± t(0.975, 1) * std / sqrt(2) = 12.706 * 25 = 317.65; medoid 50 /
  # 100; b: 0 / 50 and 25 / 75; b - a: -25 in both seeds -> -25 ± 0
  assert '| cut_in | 0.3 | 50.0 ± 317.6 | 75.0 ± 317.6 | 25.0 ± 317.6 | 50.0 ± 317.6 |' in text
  assert '`b` − `a` over 2 seeds' in text
  assert '| cut_in | 0.3 | -25.0 ± 0.0 | -25.0 ± 0.0 |' in text
  assert cvar.seed_summary({('cut_in', 0.3): o}, ['learned cvar (a_s0)']) == []


def test_a_trained_run_loads_with_its_own_seed(tmp_path):
  import json
  (tmp_path / 'config.json').write_text(json.dumps({'seed': 2, 'batch_size': 4}))
  assert cvar.run_seed(str(tmp_path), 0) == 2
  assert cvar.run_seed(str(tmp_path / 'elsewhere'), 5) == 5


def test_seeded_rows_are_one_line_of_the_figure():
  assert cvar._seeded('learned cvar (risk_pre_s2)') == ('learned cvar (risk_pre)', '2')
  assert cvar._seeded('learned medoid (a)') == ('learned medoid (a)', None)
  assert cvar._seeded('cvar 0.1') == ('cvar 0.1', None)
