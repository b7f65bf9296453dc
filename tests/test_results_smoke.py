"""The results pipeline (bench/synthetic.py) at tiny size, so it cannot silently rot: one seed,
two methods, one joint-stage recipe (the other is the same code with other values), closed loop
with logged and reactive agents, the central-question tables and the real-data anecdotes (open and closed loop). The
vanilla-IL and constant-weights runs (the same driver with a config change each, the training
paths covered by tests/train/test_train_step.py) are left out to save two training runs."""
import os
import subprocess
import sys

import pytest

from tests.helpers import subprocess_env

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.mark.slow
def test_results_pipeline_smoke(tmp_path):
  out = tmp_path / 'r.md'
  env = subprocess_env()
  r = subprocess.run([sys.executable, 'bench/synthetic.py', '--size', 'smoke', '--seeds', '0',
                      '--ablations', 'ours,dipp', '--recipes', 'default', '--no_vanilla_il',
                      '--no_fixed_weights', '--no_gameformer', '--no_vector',
                      '--workdir', str(tmp_path / 'w'),
                      '--out', str(out)], cwd=ROOT, env=env, capture_output=True, text=True,
                     timeout=1800)   # loaded 2-core CI: the run is ~4-8 min alone
  assert r.returncode == 0, r.stderr[-4000:]
  text = out.read_text()
  for needle in ('## Open loop (Table III): methods', '## Open loop (Table V): ablations',
                 '## Closed loop, log replay (Table IV)',
                 '## Closed loop, reactive agents (IDM', '| ours (M samples, CVaR) |',
                 '| DIPP-style (one prediction: the medoid) |',
                 'ours − dipp, all collisions (pp)', 'multimodal predictions',
                 'Closed loop (reactive agents), all collisions', '| step | seed 0 |',
                 '## Paired differences from ours',
                 'Every number below was made by code version', 'Known defects', '## Figures'):
    assert needle in text, needle
  if os.path.isdir(os.path.join(ROOT, '..', 'shared', 'data', 'real')):
    assert '| womd |' in text and '| av2 |' in text
    assert '| womd | 0 |' not in text and '| av2 | 0 |' not in text     # windows were converted
    # the raw scenarios in closed loop, log replay and reactive, every valid agent checked
    closed = text.split('### Closed loop (the raw scenario')[1].split('\n\n')[1]
    rows = [[c.strip() for c in r.strip().strip('|').split('|')] for r in closed.splitlines()[2:]]
    assert {(r[0].split()[0], r[1], r[2]) for r in rows} == {
        (s, a, m) for s in ('womd', 'av2') for a in ('log', 'reactive') for m in ('ours', 'dipp')}
    assert all(int(r[3]) >= 1 and r[4] in ('horizon', 'collision', 'off_route') for r in rows)
    assert all(int(r[-1]) >= 1 for r in rows)
  assert (tmp_path / 'synthetic' / 'fig5_scenarios.png').exists()
  minutes = text.split('Training minutes on this machine: ')[1].split('.\n')[0]
  assert '–' not in minutes and 'default/0' in minutes, minutes


def test_cached_runs_are_reused_only_by_the_code_and_config_that_made_them(tmp_path, monkeypatch):
  """bench/synthetic.py keys every cached training and evaluation by (code version, config
  hash): the same key reuses both, another code version or config trains and evaluates again."""
  import json
  from bench import synthetic
  calls = []

  def fake_train(cfg, wd, progress=True):
    calls.append(('train', cfg.seed))
    os.makedirs(wd, exist_ok=True)

  def fake_eval(cfg, wd, ablations, closed_loop=True, progress=True):
    calls.append(('eval', cfg.seed))
    os.makedirs(os.path.join(wd, 'eval'), exist_ok=True)
    res = {'step': 1, 'open_loop': {a: {} for a in ablations}}
    with open(os.path.join(wd, 'eval', 'results.json'), 'w') as f:
      json.dump(res, f)
    return res

  version = ['abc']
  monkeypatch.setattr(synthetic, 'train_and_evaluate', fake_train)
  monkeypatch.setattr(synthetic, 'evaluate', fake_eval)
  monkeypatch.setattr(synthetic, 'code_version', lambda: version[0])
  cfg = synthetic.seed_config('smoke', 0)
  wd = str(tmp_path / 'run')
  _, minutes = synthetic.train_and_eval(cfg, wd, ('ours',), False)
  assert calls == [('train', 0), ('eval', 0)] and minutes >= 0
  synthetic.train_and_eval(cfg, wd, ('ours',), False)
  assert calls == [('train', 0), ('eval', 0)]                  # same key: both reused
  synthetic.train_and_eval(cfg, wd, ('ours', 'dipp'), False)
  assert calls[2:] == [('eval', 0)]                            # new ablation: evaluated again
  version[0] = 'def'
  synthetic.train_and_eval(cfg, wd, ('ours',), False)
  assert calls[3:] == [('train', 0), ('eval', 0)]              # other code: all redone
  cfg.eval.num_samples = 7
  synthetic.train_and_eval(cfg, wd, ('ours',), False)
  assert calls[5:] == [('train', 0), ('eval', 0)]              # other config: all redone
  with open(os.path.join(wd, 'eval', 'results.json')) as f:
    assert json.load(f)['provenance'] == {'code': 'def', 'config': synthetic.config_hash(cfg)}


def test_an_interrupted_training_resumes_and_counts_its_earlier_minutes(tmp_path, monkeypatch):
  """bench/synthetic.py: a training killed under the same key keeps its folder and resumes (the
  loop restores the checkpoint); its minutes add the logged rates of the steps before the
  checkpoint. Another code version still deletes it."""
  import json
  from bench import synthetic
  wd = tmp_path / 'run'
  seen = []

  def killed(cfg, wd_, progress=True):
    import jax.numpy as jnp
    from jaxplan.train.checkpoint import Checkpoints
    ckpt = Checkpoints(os.path.join(wd_, 'checkpoints'), keep=3, async_save=False)
    for step in (100, 200):                             # real saves of a tiny state
      ckpt.save(step, {'w': jnp.zeros(2)}, {'epoch': 0}, val_loss=1.0)
    ckpt.manager.close()
    # a save killed before orbax finalised it: not a checkpoint
    os.makedirs(os.path.join(wd_, 'checkpoints', '250.orbax-checkpoint-tmp-1'))
    # 100 steps at 2 step/s, 100 at 4, then 50 at 1 (past the checkpoint: lost, not counted)
    with open(os.path.join(wd_, 'metrics.csv'), 'w') as f:
      f.write('step,split,name,value\n100,train,steps_per_s,2.0\n100,val,steps_per_s,99\n'
              '200,train,steps_per_s,4.0\n200,train,loss,1.0\n250,train,steps_per_s,1.0\n')
    raise KeyboardInterrupt

  def resumed(cfg, wd_, progress=True):
    d = os.path.join(wd_, 'checkpoints')
    seen.append(sorted(os.listdir(d)) if os.path.isdir(d) else [])

  def fake_eval(cfg, wd_, ablations, closed_loop=True, progress=True):
    os.makedirs(os.path.join(wd_, 'eval'), exist_ok=True)
    res = {'open_loop': {a: {} for a in ablations}}
    with open(os.path.join(wd_, 'eval', 'results.json'), 'w') as f:
      json.dump(res, f)
    return res

  version = ['abc']
  monkeypatch.setattr(synthetic, 'evaluate', fake_eval)
  monkeypatch.setattr(synthetic, 'code_version', lambda: version[0])
  cfg = synthetic.seed_config('smoke', 0)
  monkeypatch.setattr(synthetic, 'train_and_evaluate', killed)
  with pytest.raises(KeyboardInterrupt):
    synthetic.train_and_eval(cfg, str(wd), ('ours',), False)
  monkeypatch.setattr(synthetic, 'train_and_evaluate', resumed)
  _, minutes = synthetic.train_and_eval(cfg, str(wd), ('ours',), False)
  assert seen == [['100', '200', '250.orbax-checkpoint-tmp-1']]   # the folder was kept
  earlier = (100 / 2.0 + 100 / 4.0) / 60                # this piece took ~0 s
  assert earlier <= minutes < earlier + 0.05
  assert json.loads((wd / 'provenance.json').read_text())['resumed_at'] == 200
  # marked interrupted again, then the code changes: the partial run is deleted, not resumed
  (wd / 'provenance.json').write_text(json.dumps({'started': synthetic.provenance(cfg)}))
  version[0] = 'def'
  monkeypatch.setattr(synthetic, 'train_and_evaluate', resumed)
  synthetic.train_and_eval(cfg, str(wd), ('ours',), False)
  assert seen[1:] == [[]]


def test_ours_minus_gameformer_is_paired_per_window_over_seeds(tmp_path):
  """bench/synthetic.py's GameFormer table: ours minus the separately trained GameFormer run
  of the same seed, window by window, pooled over seeds (by hand on made-up CSVs)."""
  from bench import synthetic
  cols = ('collision', 'collision_ahead', 'plan_l2_5s', 'min_ade', 'min_fde')

  def write(path, rows):
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path, 'w') as f:
      f.write(','.join(cols) + '\n' + ''.join(','.join(str(v) for v in r) + '\n' for r in rows))

  ours = {0: [(1, 1, 2.0, 1.0, 2.0), (0, 0, 1.0, 1.0, 2.0)], 1: [(0, 0, 3.0, 2.0, 4.0)]}
  gf = {0: [(1, 0, 1.0, 2.0, 3.0), (1, 1, 2.0, 1.0, 2.0)], 1: [(1, 1, 1.0, 1.0, 1.0)]}
  for s in (0, 1):
    write(str(tmp_path / f'seed{s}' / 'eval' / 'open_loop_ours.csv'), ours[s])
    write(str(tmp_path / 'gameformer' / f'seed{s}' / 'eval' / 'open_loop_gameformer.csv'), gf[s])
  text = synthetic.paired_gameformer(str(tmp_path), [0, 1])
  row = [r for r in text.splitlines() if r.startswith('| GameFormer + planner (most likely')][0]
  cells = [c.strip() for c in row.split('|')[2:-1]]
  # collision differences per window: 0, -1, -1 -> mean -66.7 pp; L2: 1, -1, 2 -> 0.67 m
  assert cells[0].startswith('-66.67') and cells[2].startswith('0.67') and cells[5] == '3'
  write(str(tmp_path / 'gameformer' / 'seed1' / 'eval' / 'open_loop_gameformer.csv'), gf[0])
  with pytest.raises(ValueError, match='different windows'):
    synthetic.paired_gameformer(str(tmp_path), [0, 1])


def test_table2_speed_is_the_median_logged_rate_per_stage(tmp_path):
  from bench import table2
  path = tmp_path / 'metrics.csv'
  rows = [(25, 1.0), (50, 10.0), (75, 12.0), (100, 11.0), (125, 0.5), (150, 5.0), (175, 7.0)]
  path.write_text('step,split,name,value\n' + ''.join(
      f'{s},train,steps_per_s,{v}\n{s},train,loss,3.0\n{s},val,steps_per_s,99\n' for s, v in rows))
  # the first value of each stage (it includes compiling) is left out
  assert table2.stage_speed(str(path), pretrain_steps=100) == {'pretrain': 11.0, 'joint': 6.0}


def test_table2_text_by_hand():
  import ml_collections
  import numpy as np
  from bench import table2
  cfg = ml_collections.ConfigDict(dict(
      input=dict(train_scenes=10), batch_size=5,
      train=dict(num_steps=30, pretrain_steps=20)))          # an epoch: 30 windows = 6 steps
  res = {(e, s): {'open_loop': {'ours': {'min_ade': (ade, 0.1, 3), 'min_fde': (2 * ade, 0.1, 3)}},
                  'true_distribution': None}
         for (e, s), ade in ((('graph', 0), 1.0), (('graph', 1), 2.0), (('vector', 0), 3.0),
                             (('vector', 1), 3.0))}
  speed = {('graph', s): {'pretrain': 3.0, 'joint': 2.0} for s in (0, 1)}
  speed.update({('vector', s): {'pretrain': 1.5, 'joint': 1.0} for s in (0, 1)})
  row = lambda ade, col: {'min_ade': np.array(ade), 'min_fde': np.array(ade) * 2,
                          'collision': np.array(col)}
  csvs = {('graph', 0): row([1.0, 1.0], [0, 1]), ('graph', 1): row([2.0], [0]),
          ('vector', 0): row([3.0, 2.0], [1, 1]), ('vector', 1): row([3.0], [0])}
  text = table2.table_text(res, speed, csvs, [0, 1], cfg)
  graph = [r for r in text.splitlines() if r.startswith('| graph |')][0].split(' | ')
  assert graph[1].startswith('2.00') and graph[2].startswith('3.00')     # 6 steps / 3, / 2 per s
  assert graph[3].startswith('1.50') and graph[-1] == '2 |' and graph[6] == '–'
  assert 'pretrain 2.00x, joint 2.00x' in text
  # paired minADE: (1 - 3), (1 - 2), (2 - 3) -> -1.33; collision: -1, 0, 0 -> -33.33 pp
  assert '| minADE m | -1.33 ±' in text and '| collision pp | -33.33 ±' in text
