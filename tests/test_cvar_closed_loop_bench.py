"""bench/cvar_closed_loop.py at tiny size: the true-distribution rows alone (no trained run)."""
import json
import os

from bench import cvar_closed_loop


def test_true_rows_without_danger_all_drive_like_the_oracle(tmp_path):
  """p = 0: every re-draw of a lead_brake scene is the safe future, bit for bit the log's, so
  CVaR over the draws, the nearest draw, their medoid and the log itself are one problem: the
  paired differences are zero, and the report has every row and table."""
  out = tmp_path / 'r.md'
  text = cvar_closed_loop.main(['--families', 'lead_brake', '--p', '0', '--episodes', '2',
                                '--horizon', '0.5', '--draws', '3', '--num_samples', '2',
                                '--methods', '', '--out', str(out)])
  assert out.read_text() == text
  assert '### lead_brake, true distribution, log replay' in text
  for label in cvar_closed_loop.TRUE_LABELS.values():
    assert f'| {label} |' in text
  rows = [r for r in text.splitlines() if r.startswith('| lead_brake | true')]
  assert len(rows) == 3 and all('| +0.0 ± 0.0 | – |' in r for r in rows)    # no pair differs
  work = tmp_path / 'cvar_closed_loop' / 'lead_brake_p0'
  eps = {k: json.load(open(work / f'true_{k}.json')) for k in ('cvar', 'one', 'oracle')}
  assert [len(e) for e in eps.values()] == [2, 2, 2]
  for k in ('cvar', 'one'):
    for a, b in zip(eps[k], eps['oracle']):
      assert a['status'] == b['status'] == 'horizon' and a['steps'] == 5
      assert abs(a['progress'] - b['progress']) < 0.05       # m, over 5 re-plans
  assert os.path.exists(work / 'true_medoid.json')


def test_episodes_for_a_2pp_interval_follow_the_discordant_share():
  """Paired 0/1 outcomes differing in 10 of 100 episodes (5 each way): var = 10/99, so a
  +-2 pp half-width needs 1.96^2 * 0.101 / 0.0004 = 970 episodes; none differing: any n."""
  import numpy as np
  d = np.r_[np.ones(5), -np.ones(5), np.zeros(90)]
  assert cvar_closed_loop.episodes_for(d) == str(int(np.ceil(1.96 ** 2 * (10 / 99) / 4e-4)))
  assert cvar_closed_loop.episodes_for(np.zeros(100)) == '–'
