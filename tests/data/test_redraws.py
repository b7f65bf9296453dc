"""True re-draws of the future for held-out synthetic windows: same past, other futures, cached,
matched to the split's own samples; and the training loop's validation reports the metrics."""
import math
import os

import numpy as np
import pytest

from jaxplan.data import redraws
from jaxplan.data.features import FeatureConfig


@pytest.fixture(scope='module')
def red(tiny):
  cfg = tiny['cfg']
  return redraws.split_redraws(cfg, 'val', tiny['val_src'].directory, 0, 3, progress=False)


def test_draws_keep_the_past_and_redraw_the_future(tiny, red):
  cfg = tiny['cfg']
  n = cfg.input.val_scenes                                     # 0 above: every val scene
  assert red.future.shape[:2] == (n, 3) and red.index[0] == 0
  redraws.check_against_source(red, tiny['val_src'])          # the split's own windows
  # the log's own future is one possible future: the window's first agent (the EV) moved in
  # every draw, and some agent's endpoint differs between draws in at least one window
  fut, ok = red.future, red.future_valid
  assert ok[:, :, 0].all() and (np.abs(fut[:, :, 0, -1, 0]) > 1.0).all()
  spread = np.ptp(fut[..., -1, :2], axis=1).max()
  assert spread > 0.1, spread
  # a second call reads the cache (same values), another draw count is another file
  again = redraws.split_redraws(cfg, 'val', tiny['val_src'].directory, 0, 3, progress=False)
  np.testing.assert_array_equal(again.future, red.future)
  other = redraws.split_redraws(cfg, 'val', tiny['val_src'].directory, 1, 2, progress=False)
  assert other.future.shape[:2] == (1, 2)
  folder = os.path.join(os.path.dirname(tiny['val_src'].directory), 'redraws')
  assert len([f for f in os.listdir(folder) if f.startswith('val-')]) == 2
  # nothing was added to the split itself: it still opens as the same source
  from jaxplan.data.pipeline import ShardSource
  assert len(ShardSource(tiny['val_src'].directory)) == len(tiny['val_src'])
  np.testing.assert_array_equal(other.future[0, :2], red.future[0, :2])   # same seeds, same draws


def test_draws_that_do_not_match_the_split_are_refused(tiny, red):
  bad = red._replace(history=red.history + 1.0)
  with pytest.raises(ValueError, match='history of sample 0 differs'):
    redraws.check_against_source(bad, tiny['val_src'])
  with pytest.raises(ValueError, match='true_draws must be >= 2'):
    redraws.split_redraws(tiny['cfg'], 'val', tiny['val_src'].directory, 2, 1)


def test_a_generator_that_changes_the_past_is_caught(monkeypatch):
  import jaxplan.data.redraws as R
  real = R.generate_scene

  def leaky(seed, *, future_seed=None, **kw):        # a "future" draw that also moves the past
    s = real(seed, **kw)
    if future_seed is not None:
      s.tracks[0, 5, 0] += 1.0
    return s
  monkeypatch.setattr(R, 'generate_scene', leaky)
  with pytest.raises(RuntimeError, match='changed the past'):
    R.scene_redraws(1_000_000, FeatureConfig(), 2, dict(duration=9.1, current_index=19,
                                                         warmup=2.0))


def test_validation_reports_the_true_distribution_metrics(tiny, red):
  from jaxplan.eval import distribution, open_loop
  from jaxplan.train.loop import validate
  import jax
  cfg, model = tiny['cfg'], tiny['model']
  fn = distribution.make_evaluate_fn(model, 2, cfg.eval.ddim_steps)
  val = validate(open_loop.make_evaluate_fn(model, cfg.eval.num_samples, cfg.eval.ddim_steps),
                 tiny['params'], tiny['val_src'], cfg, jax.random.key(0),
                 [('true_', fn, red), ('other_', fn, red._replace(future=red.future + 500.0))])
  for k in ('coverage', 'precision'):
    assert 0.0 <= val['true_' + k] <= 1.0
  assert val['true_energy_score'] > 0
  # the ratio of the split means, undefined (nan) where the true draws do not spread at all
  div_s, div_t = val['true_diversity_samples'], val['true_diversity_true']
  assert div_s > 0 and div_t >= 0
  if div_t > 0:
    assert math.isclose(val['true_diversity_ratio'], div_s / div_t, rel_tol=1e-6)
  else:
    assert math.isnan(val['true_diversity_ratio'])
  # an untrained model's samples are nowhere near the true futures
  assert val['true_energy_score'] > 1.0 and val['true_coverage'] < 0.5
  # each kind of draw is scored on its own, against the same samples: draws moved by (500, 500)
  # m cost at least 707 m - 2 E||X - y|| more (triangle inequality), whatever the samples
  assert val['other_coverage'] == 0.0 and val['other_energy_score'] > val['true_energy_score'] + 400
  assert val['other_diversity_samples'] == pytest.approx(val['true_diversity_samples'], rel=1e-6)


def test_redrawn_routes_are_their_own_cached_draws_with_the_same_past(tiny, red):
  cfg, src = tiny['cfg'], tiny['val_src']
  rr = redraws.split_redraws(cfg, 'val', src.directory, 0, 3, progress=False, routes='redrawn')
  redraws.check_against_source(rr, src)                       # the same past
  assert rr.future.shape == red.future.shape
  rd = redraws.split_redraws(cfg, 'val', src.directory, 0, 3, progress=False, routes='drivers')
  redraws.check_against_source(rd, src)
  assert not np.array_equal(rd.future, rr.future)              # other draws, the same past
  folder = os.path.join(os.path.dirname(src.directory), 'redraws')
  assert len([f for f in os.listdir(folder) if f.startswith('val-')]) >= 3
  with pytest.raises(ValueError, match="routes must be one of"):
    redraws.split_redraws(cfg, 'val', src.directory, 0, 3, routes='some')
