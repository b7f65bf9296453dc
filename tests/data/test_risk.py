"""The risk suite's scene families: the dangerous mode's frequency is p, the past never depends
on the future seed, the modes do what their names say, and the logged EV never collides."""
import numpy as np
import pytest
from scipy import stats

from jaxplan.data import risk, sanity
from jaxplan.data.synthetic import main as synthetic_main
from jaxplan.scene import VX, VY, X, Y

NOW = 19
SEEDS = range(8)


@pytest.mark.parametrize('family', risk.FAMILIES)
@pytest.mark.parametrize('p', [0.1, 0.3, 0.5])
def test_dangerous_mode_frequency_matches_p(family, p):
  """Over 400 future seeds of each of two scenes, inside the 99.9 % binomial interval."""
  n = 400
  for seed in (0, 1):
    k = sum(risk.dangerous_mode(family, seed, p, j) for j in range(n))
    lo, hi = stats.binom.interval(0.999, n, p)
    assert lo <= k <= hi, (family, p, seed, k, (lo, hi))
  assert not risk.dangerous_mode(family, 0, 0.0, 3) and risk.dangerous_mode(family, 0, 1.0, 3)


def _draws(family, seed):
  """(log, a dangerous draw, a safe draw) of one scene at p = 0.5."""
  modes = {}
  for j in range(64):
    modes.setdefault(risk.dangerous_mode(family, seed, 0.5, j), j)
  return (risk.generate_risk_scene(family, seed, 0.5),
          risk.generate_risk_scene(family, seed, 0.5, future_seed=modes[True]),
          risk.generate_risk_scene(family, seed, 0.5, future_seed=modes[False]))


def _speed(track):
  return np.hypot(track[:, VX], track[:, VY])


@pytest.fixture(scope='module')
def scenes():
  return {f: [_draws(f, s) for s in SEEDS] for f in risk.FAMILIES}


@pytest.mark.parametrize('family', risk.FAMILIES)
def test_past_is_the_same_for_every_future_and_the_log_ev_never_collides(scenes, family):
  for log, danger, safe in scenes[family]:
    for s in (danger, safe):
      np.testing.assert_array_equal(s.tracks[:, :NOW + 1], log.tracks[:, :NOW + 1])
      assert sanity.ev_collision_steps(s) == [], s.scenario_id
    assert sanity.ev_collision_steps(log) == [], log.scenario_id


@pytest.mark.parametrize('family', risk.FAMILIES)
def test_the_dangerous_mode_is_dangerous_and_the_safe_one_is_not(scenes, family):
  """An EV that keeps its speed and heading from now hits the risk agent in most dangerous
  draws (measured over 25 scenes: crossing 62 %, pedestrian 60 %, lead_brake and cut_in 100 %)
  and in no safe draw; each mode moves the risk agent the way its name says."""
  hits = {True: 0, False: 0}
  for _, danger, safe in scenes[family]:
    hits[True] += risk.constant_velocity_hits(danger)
    hits[False] += risk.constant_velocity_hits(safe)
    a_d, a_s = danger.tracks[-1], safe.tracks[-1]
    v_now = _speed(a_d)[NOW]
    if family == 'lead_brake':                   # brakes to a stop / drives on
      assert _speed(a_d)[NOW + 1:].min() < 0.5 and _speed(a_s)[NOW + 1:].min() > 0.9 * v_now
    elif family == 'crossing':                   # keeps its speed through / brakes, yields
      assert _speed(a_d)[NOW + 1:].min() > 0.99 * v_now
      assert _speed(a_s)[NOW + 1:].min() < 0.9 * v_now
    elif family == 'cut_in':                     # ends in the EV's lane / stays in its own
      ev_y = danger.tracks[0, NOW, Y]
      assert abs(a_d[-1, Y] - ev_y) < 0.1 and abs(a_s[-1, Y] - a_s[NOW, Y]) < 1e-6
    else:                                        # steps onto the road / keeps waiting
      assert a_d[-1, Y] - a_d[NOW, Y] > 2.0 and np.ptp(a_s[NOW:, [X, Y]], 0).max() == 0
  assert hits[True] >= len(SEEDS) // 2 and hits[False] == 0, hits


def test_cli_writes_a_family_and_rejects_bad_arguments(tmp_path, capsys):
  synthetic_main(['--family', 'cut_in', '--p', '0.3', '--num', '2', '--seed', '4',
                  '--out', str(tmp_path), '--workers', '1'])
  assert sorted(p.name for p in tmp_path.iterdir()) == ['cut_in_p0.3_0000004.npz',
                                                        'cut_in_p0.3_0000005.npz']
  from jaxplan.data.scene_io import load_scene
  back = load_scene(tmp_path / 'cut_in_p0.3_0000004.npz')
  np.testing.assert_array_equal(back.tracks, risk.generate_risk_scene('cut_in', 4, 0.3).tracks)
  for argv, needle in ((['--family', 'cut_in', '--p', '1.5'], '--p must be in [0, 1]'),
                       (['--family', 'nope'], "invalid choice: 'nope'")):
    with pytest.raises(SystemExit):
      synthetic_main(argv + ['--out', str(tmp_path)])
    assert needle in capsys.readouterr().err
  with pytest.raises(ValueError, match="unknown family 'nope'"):
    risk.generate_risk_scene('nope', 0, 0.3)
  with pytest.raises(ValueError, match=r'p must be in \[0, 1\]'):
    risk.generate_risk_scene('crossing', 0, -0.1)


def test_pool_choice_mixes_in_risk_scenes_at_the_share_asked():
  """Over 2000 seeds, the share of risk scenes and of each family / p is inside its 99.9 %
  binomial interval; share 0 and 1 are exact, and the choice is a function of the seed."""
  from jaxplan.data.synthetic import pool_choice
  n, share, fams, ps = 2000, 0.3, ('lead_brake', 'cut_in'), (0.1, 0.5)
  picks = [pool_choice(s, share, ps, fams) for s in range(n)]
  risky = [c for c in picks if c is not None]
  lo, hi = stats.binom.interval(0.999, n, share)
  assert lo <= len(risky) <= hi
  for i, options in ((0, fams), (1, ps)):
    for o in options:
      k = sum(c[i] == o for c in risky)
      lo, hi = stats.binom.interval(0.999, len(risky), 1 / len(options))
      assert lo <= k <= hi, (o, k)
  assert picks == [pool_choice(s, share, ps, fams) for s in range(n)]
  assert all(pool_choice(s, 0.0) is None for s in range(50))
  assert all(pool_choice(s, 1.0) is not None for s in range(50))
  for bad in (-0.1, 1.5):
    with pytest.raises(ValueError, match='risk_share'):
      pool_choice(0, bad)
  with pytest.raises(ValueError, match='risk_ps'):
    pool_choice(0, 0.5, (), fams)


def test_pool_scene_is_the_default_scene_or_the_risk_scene_drawn():
  from jaxplan.data.synthetic import generate_scene, pool_choice, pool_scene
  np.testing.assert_array_equal(pool_scene(3).tracks, generate_scene(3).tracks)
  seed = next(s for s in range(100) if pool_choice(s, 0.5, (0.3,), ('cut_in',)) is not None)
  scene = pool_scene(seed, 0.5, (0.3,), ('cut_in',))
  assert scene.scenario_id == f'risk-cut_in-p0.3-{seed}'
  np.testing.assert_array_equal(scene.tracks, risk.generate_risk_scene('cut_in', seed, 0.3).tracks)
