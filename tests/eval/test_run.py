"""The evaluation driver end to end at tiny size: tables, CSVs and figures are written and the
numbers in them are the per-sample metrics' means."""
import csv
import json
import os

import numpy as np

from jaxplan.eval.run import evaluate, rerun_closed_loop


def test_evaluate_writes_tables_csvs_and_figures(tiny, tmp_path):
  cfg = tiny['cfg'].copy_and_resolve_references()
  cfg.eval.closed_loop.num_scenes = 1
  cfg.eval.closed_loop.horizon = 0.5
  cfg.eval.closed_loop.duration = 9.1
  cfg.eval.figures = 2
  cfg.eval.closed_loop.ablations = ('ours',)
  cfg.eval.closed_loop.reactive = ('ours',)
  res = evaluate(cfg, str(tmp_path), ablations=('ours', 'il_prediction'), out=str(tmp_path),
                 progress=False, model_params=(tiny['model'], tiny['params']))
  for f in ('open_loop.md', 'closed_loop.md', 'closed_loop_idm.md', 'closed_loop_idm_ours.json',
            'open_loop_ours.csv', 'results.json',
            'fig5_scenarios.png', 'fig6_closed_loop_ours.png', 'closed_loop_strip_ours.png'):
    assert (tmp_path / f).exists(), f
  md = (tmp_path / 'open_loop.md').read_text()
  assert 'Collision %' in md and 'minADE m' in md and '| ours |' in md
  with open(tmp_path / 'open_loop_ours.csv') as f:
    rows = list(csv.DictReader(f))
  assert len(rows) == min(len(tiny['val_src']), cfg.eval.batch_size * cfg.eval.max_batches)
  col = np.array([float(r['plan_l2_5s']) for r in rows])
  np.testing.assert_allclose(res['open_loop']['ours']['plan_l2_5s'][0], np.nanmean(col),
                             rtol=1e-5)
  ep = res['closed_loop']['ours']
  assert ep['success'][2] == 1 and 0 <= ep['success'][0] <= 1
  assert res['closed_loop_idm']['ours']['success'][2] == 1
  assert 'reactive agents (IDM)' in (tmp_path / 'closed_loop_idm.md').read_text()
  assert res['speed']['open_loop/ours'] > 0

  # re-running only the reactive part (e.g. after a simulator change) restores it and leaves
  # the open-loop results alone
  path = tmp_path / 'results.json'
  saved = json.loads(path.read_text())
  partial = {k: v for k, v in saved.items() if k != 'closed_loop_idm'}
  partial['open_loop']['ours']['marker'] = [1, 2, 3]
  path.write_text(json.dumps(partial))
  merged = rerun_closed_loop(cfg, str(tmp_path), ('closed_loop_idm',), ('ours',), progress=False,
                             out=str(tmp_path), model_params=(tiny['model'], tiny['params']))
  assert json.dumps(merged['closed_loop_idm']) == json.dumps(saved['closed_loop_idm'])  # same again
  assert json.loads(path.read_text())['open_loop']['ours']['marker'] == [1, 2, 3]
