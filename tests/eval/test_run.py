"""The evaluation driver end to end at tiny size: tables, CSVs and figures are written and the
numbers in them are the per-sample metrics' means."""
import csv
import glob
import json
import os

import numpy as np
import pytest

from jaxplan.eval.run import evaluate, rerun_closed_loop
from tests.helpers import rounding_spread


def test_evaluate_writes_tables_csvs_and_figures(tiny, tmp_path):
  cfg = tiny['cfg'].copy_and_resolve_references()
  # as many closed-loop scenes as an open-loop batch: open loop, true-distribution metrics,
  # figures and closed loop all run ours' compiled programs (baselines.jitted_method)
  cfg.eval.closed_loop.num_scenes = cfg.eval.batch_size
  cfg.eval.closed_loop.horizon = 0.5
  cfg.eval.closed_loop.duration = 9.1
  cfg.eval.closed_loop.ablations = ('ours',)
  cfg.eval.closed_loop.reactive = ('ours',)
  res = evaluate(cfg, str(tmp_path), ablations=('ours', 'il_prediction'), out=str(tmp_path),
                 progress=False, model_params=(tiny['model'], tiny['params']))
  for f in ('open_loop.md', 'closed_loop.md', 'closed_loop_idm.md', 'closed_loop_idm_ours.json',
            'open_loop_ours.csv', 'results.json',
            'fig5_scenarios.png', 'fig6_closed_loop_ours.png', 'closed_loop_strip_ours.png'):
    assert (tmp_path / f).exists(), f
  # the first gifs episodes of each closed-loop method, animated (plan and samples per step)
  gifs = sorted(os.listdir(tmp_path / 'gifs'))
  assert len(gifs) == cfg.eval.closed_loop.gifs and gifs[0].startswith('closed_loop_ours_')
  md = (tmp_path / 'open_loop.md').read_text()
  assert 'Collision %' in md and 'minADE m' in md and '| ours |' in md
  with open(tmp_path / 'open_loop_ours.csv') as f:
    rows = list(csv.DictReader(f))
  assert len(rows) == min(len(tiny['val_src']), cfg.eval.batch_size * cfg.eval.max_batches)
  col = np.array([float(r['plan_l2_5s']) for r in rows])
  np.testing.assert_allclose(res['open_loop']['ours']['plan_l2_5s'][0], np.nanmean(col),
                             rtol=1e-5)
  ep = res['closed_loop']['ours']
  n = cfg.eval.closed_loop.num_scenes
  assert ep['success'][2] == n and 0 <= ep['success'][0] <= 1
  assert res['closed_loop_idm']['ours']['success'][2] == n
  assert 'reactive agents (IDM)' in (tmp_path / 'closed_loop_idm.md').read_text()
  assert res['speed']['open_loop/ours'] > 0
  # synthetic data: the samples against true draws of the future, one window per val scene
  truth = res['true_distribution']
  assert truth['coverage'][2] == min(cfg.input.val_scenes, cfg.eval.true_draw_scenes)
  assert 0 <= truth['coverage'][0] <= 1 and truth['energy_score'][0] > 0
  assert 'Energy score m' in (tmp_path / 'true_distribution.md').read_text()
  # and against the draws with the hidden junction choices drawn again: the same samples (the
  # same sample diversity), scored against other draws
  other = res['true_distribution_redrawn']
  assert other['coverage'][2] == truth['coverage'][2]
  np.testing.assert_allclose(other['diversity_samples'][0], truth['diversity_samples'][0],
                             rtol=1e-5)
  assert 'drawn again' in (tmp_path / 'true_distribution.md').read_text()

  # re-running only the reactive part (e.g. after a simulator change) restores it and leaves
  # the open-loop results alone
  path = tmp_path / 'results.json'
  saved = json.loads(path.read_text())
  # the weights the planner used, one per term (the tiny model's weight MLP)
  want = tiny['model'].weights(tiny['params'])
  assert set(saved['cost_weights']) == set(want) == set(tiny['model'].planner.terms)
  np.testing.assert_allclose([saved['cost_weights'][k] for k in sorted(want)],
                             [float(want[k]) for k in sorted(want)], rtol=1e-6)
  partial = {k: v for k, v in saved.items() if k != 'closed_loop_idm'}
  partial['open_loop']['ours']['marker'] = [1, 2, 3]
  path.write_text(json.dumps(partial))
  merged = rerun_closed_loop(cfg, str(tmp_path), ('closed_loop_idm',), ('ours',), progress=False,
                             out=str(tmp_path), model_params=(tiny['model'], tiny['params']))
  assert json.dumps(merged['closed_loop_idm']) == json.dumps(saved['closed_loop_idm'])  # same again
  assert json.loads(path.read_text())['open_loop']['ours']['marker'] == [1, 2, 3]


class _NoPlanner:
  """Stands in for PlanningModel.plan: returns zero plans (the planner itself is tested in
  tests/planner); the rows' initial controls are what this test is about."""

  @staticmethod
  def wrap(model):
    import dataclasses

    import jax.numpy as jnp

    from jaxplan.model import PlanningModel
    from jaxplan.planner import PlanResult

    class Stub(PlanningModel):
      def plan(self, params, batch, actions, settings, *, u0=None, sample_valid=None):
        b, t = u0.shape[:2]
        z = jnp.zeros((b,), bool)
        return PlanResult(u0, jnp.zeros((b, t, 4)), z.astype(float), z, z[:, None]), None
    return Stub(**{f.name: getattr(model, f.name) for f in dataclasses.fields(model)})


def test_every_planning_row_starts_from_ours_initial_controls(tiny):
  """oracle, ctrv and dipp differ from ours only in the futures the planner sees: the same
  initial controls (the control MLP on the medoid sample's EV actions), never the log's."""
  import jax
  from jaxplan.eval import baselines
  m, p, b = _NoPlanner.wrap(tiny['model']), tiny['params'], tiny['batch']
  names = ('ours', 'dipp', 'ctrv', 'oracle', 'no_init', 'il')
  key = jax.random.key(5)
  inits = jax.jit(lambda p, bb: {n: baselines.METHODS[n](m, p, bb, key, 3, 2).init
                                 for n in names})
  got = inits(p, b)
  ref = np.asarray(got['ours'])
  assert np.abs(ref).max() > 0
  for name in ('dipp', 'ctrv', 'oracle'):
    np.testing.assert_allclose(np.asarray(got[name]), ref, rtol=1e-5, atol=1e-6, err_msg=name)
  assert got['il'] is None and not np.asarray(got['no_init']).any()
  # the logged EV future never reaches the initial controls (it did for the oracle)
  moved = inits(p, b.replace(future=b.future.at[:, 0, :, :2].add(5.0)))
  np.testing.assert_allclose(np.asarray(moved['oracle']), ref, rtol=1e-5, atol=1e-6)


def test_closed_loop_replans_with_a_fresh_key_at_every_step(tiny):
  """The same observation at two steps is planned with different samples; at the same step, the
  same plan (repeatable)."""
  from jaxplan.eval import baselines, closed_loop as cl
  import jax
  fn = cl.model_plan_fn(tiny['model'], tiny['params'], baselines.METHODS['il'],
                        jax.random.key(0), 3, 2)
  b = tiny['batch']
  p0, p0b, p1 = (np.asarray(fn(b, 0)), np.asarray(fn(b, 0)), np.asarray(fn(b, 1)))
  np.testing.assert_array_equal(p0, p0b)
  assert np.abs(p0 - p1).max() > 1e-3


def test_fixed_weights_is_a_trained_model_not_a_test_time_swap(tiny):
  import pytest
  from jaxplan.eval.run import check_ablation
  with pytest.raises(ValueError, match='learn_weights=False'):
    check_ablation('fixed_weights')
  check_ablation('swap_weights')


REAL = os.path.join(os.path.dirname(__file__), '..', '..', '..', 'shared', 'data', 'real')


@pytest.mark.skipif(not os.path.isdir(REAL), reason='../shared/data/real absent')
def test_closed_loop_on_raw_womd_and_av2_scenarios(tiny, tmp_path):
  """The closed loop on the shared raw WOMD and AV2 samples, through evaluate() (what
  evaluate.py --noopen_loop --closed_loop_source ... --input ... runs): agents that appear
  mid-episode, invalid states and real lanes crash nothing, every recorded plan is finite, the
  tables have their columns, and every agent valid at a simulated step was checked for
  collision."""
  from jaxplan.eval.run import closed_loop_scenes
  from jaxplan.scene import VALID
  cases = {'womd': os.path.join(REAL, 'waymo', 'motion_data_one_scenario.tfrecord'),
           'av2': os.path.join(REAL, 'av2', '*-*-*')}
  for source, pattern in cases.items():
    cfg = tiny['cfg'].copy_and_resolve_references()
    c = cfg.eval.closed_loop
    c.source, c.input, c.horizon, c.ablations, c.reactive = source, pattern, 1.0, ('ours',), ()
    out = tmp_path / source
    res = evaluate(cfg, str(tmp_path), ablations=('ours',), out=str(out), progress=False,
                   model_params=(tiny['model'], tiny['params']), open_loop=False)
    (sc,) = res['scenes']
    if source == 'womd':
      from jaxplan.data.womd import load_womd
      (raw,) = list(load_womd(pattern))
    else:
      from jaxplan.data.av2 import load_av2
      raw = load_av2(glob.glob(pattern)[0])
    # the simulation starts at the first step with a full history, or the logged "now"
    assert sc.current_index == max(cfg.data.history - 1, raw.current_index)
    ep = res['closed_loop']['ours']
    assert ep['success'][2] == 1 and ep['progress'][2] == 1
    md = (out / 'closed_loop.md').read_text()
    assert f'{source} scenarios' in md and 'Success %' in md and 'Progress m' in md
    (gif,) = os.listdir(out / 'gifs')
    saved = json.loads((out / 'closed_loop_ours.json').read_text())[0]
    steps = saved['steps']
    assert steps >= 1 and np.isfinite(saved['progress'])
    valid = sc.tracks[:, sc.current_index + 1:sc.current_index + steps + 1, VALID] > 0.5
    valid[sc.sdc_index] = False
    assert saved['checked_agents'] == int(valid.any(1).sum()) > 0
  # the recorded plans themselves: finite at every step (the GIF's frames)
  from jaxplan.eval import baselines, closed_loop as cl
  from jaxplan.data.features import FeatureConfig
  import jax
  fn = cl.model_plan_fn(tiny['model'], tiny['params'], baselines.METHODS['ours'],
                        jax.random.key(0), cfg.eval.num_samples, cfg.eval.ddim_steps,
                        with_predictions=True)
  (e,) = cl.simulate(fn, closed_loop_scenes(cfg), FeatureConfig.from_config(cfg.data),
                     cl.ClosedLoopConfig(horizon=0.5), record=1)
  assert len(e['frames']) == e['steps'] and all(np.isfinite(f['plan']).all() for f in e['frames'])
  with pytest.raises(FileNotFoundError, match='no av2 input matches'):
    cfg.eval.closed_loop.input = str(tmp_path / 'nothing-*')
    closed_loop_scenes(cfg)


def test_evaluate_cli_names_a_bad_closed_loop_input(tmp_path):
  import subprocess
  import sys
  root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
  base = [sys.executable, 'evaluate.py', '--config', 'configs/synthetic.py:smoke', '--workdir',
          str(tmp_path), '--noopen_loop']
  r = subprocess.run(base + ['--closed_loop_source', 'av2', '--input', str(tmp_path / 'no-*')],
                     cwd=root, capture_output=True, text=True)
  assert r.returncode == 2 and 'no av2 input matches' in r.stderr, r.stderr[-2000:]
  r = subprocess.run(base + ['--closed_loop_source', 'womd'], cwd=root, capture_output=True,
                     text=True)
  assert r.returncode == 2 and 'eval.closed_loop.input' in r.stderr, r.stderr[-2000:]


def test_risk_families_as_the_closed_loop_source(tiny):
  """source 'risk': the closed-loop scenes are the risk family's logs (same tracks as the
  generator's), and a bad family or p is refused by name."""
  from jaxplan.data.risk import generate_risk_scene
  from jaxplan.eval.run import closed_loop_scenes
  from jaxplan.train.config_check import ConfigError, check_config
  cfg = tiny['cfg'].copy_and_resolve_references()
  c = cfg.eval.closed_loop
  c.source, c.num_scenes, c.risk.family, c.risk.p = 'risk', 2, 'cut_in', 1.0
  scenes = closed_loop_scenes(cfg)
  for i, sc in enumerate(scenes):
    want = generate_risk_scene('cut_in', c.seed + i, 1.0, duration=c.duration,
                               **{k: v for k, v in cfg.data.synthetic.items() if k != 'duration'})
    np.testing.assert_array_equal(sc.tracks, want.tracks)
  check_config(cfg)
  c.risk.family = 'merge'
  with pytest.raises(ConfigError, match='eval.closed_loop.risk.family'):
    check_config(cfg)
  c.risk.family, c.risk.p = 'cut_in', 1.5
  with pytest.raises(ConfigError, match='eval.closed_loop.risk.p'):
    check_config(cfg)


def test_methods_share_one_compiled_sampler_and_planner(tiny):
  """The rows together compile the sampler once and the planner once per number of predictions
  (M samples: ours; one: dipp, ctrv, oracle), and a row whose glue runs op by op (CTRV, the
  logged future) gives the Outcome of the method jitted whole: the planner's inputs to float32
  rounding, its plan to 1 cm plus 10x how far the planner moves the plan when its inputs change
  by rounding (`rounding_spread`: the untrained tiny model's problems amplify it, more on
  some CPUs' programs than on others')."""
  import jax
  from jaxplan.eval import baselines
  from jaxplan.model import PlanningModel
  cfg = tiny['cfg'].copy_and_resolve_references()
  cfg.planner.test.step_size = 0.25           # another model: programs of its own, counted here
  model, _ = PlanningModel.create(cfg, tiny['batch'], jax.random.key(0), abstract=True)
  params, batch, key = tiny['params'], tiny['batch'], jax.random.key(2)
  run = lambda name: baselines.jitted_method(model, baselines.METHODS[name], 3, 2)(params, batch,
                                                                                   key)
  staged = {name: run(name) for name in ('ours', 'dipp', 'ctrv', 'oracle', 'il')}
  sampler = baselines._sample_program(model, 3, 2)
  planner = baselines._plan_program(model)
  if hasattr(sampler, '_cache_size'):          # jax's compile-cache count (not public API)
    assert sampler._cache_size() == 1
    assert planner._cache_size() == 2
  whole = jax.jit(lambda p, b, k: baselines.METHODS['ctrv'](model, p, b, k, 3, 2))(params, batch,
                                                                                  key)
  np.testing.assert_allclose(staged['ctrv'].init, whole.init, rtol=1e-5, atol=1e-6)
  np.testing.assert_allclose(staged['ctrv'].predictions, whole.predictions, rtol=1e-5, atol=1e-5)
  from jaxplan.diffusion import states_to_actions
  actions = states_to_actions(batch.agents[:, None, :, -1], whole.predictions)
  spread = rounding_spread(lambda a, u: planner(params, batch, a, u).states, (actions, whole.init))
  np.testing.assert_allclose(staged['ctrv'].plan, whole.plan, rtol=0, atol=1e-2 + 10 * spread)
  np.testing.assert_allclose(np.asarray(staged['ctrv'].init), np.asarray(staged['ours'].init),
                             rtol=1e-5, atol=1e-6)
