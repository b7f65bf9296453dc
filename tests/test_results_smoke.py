"""The results pipeline (bench/synthetic.py) at tiny size, so it cannot silently rot: one seed,
two methods, both joint-stage recipes, the vanilla-IL network, closed loop with logged and
reactive agents, the central-question tables and the real-data anecdotes."""
import os
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.mark.slow
def test_results_pipeline_smoke(tmp_path):
  out = tmp_path / 'r.md'
  env = dict(os.environ, PYTHONPATH=ROOT)
  env.pop('XLA_FLAGS', None)
  r = subprocess.run([sys.executable, 'bench/synthetic.py', '--size', 'smoke', '--seeds', '0',
                      '--ablations', 'ours,dipp', '--workdir', str(tmp_path / 'w'),
                      '--out', str(out)], cwd=ROOT, env=env, capture_output=True, text=True,
                     timeout=900)
  assert r.returncode == 0, r.stderr[-4000:]
  text = out.read_text()
  for needle in ('## Open loop (Table III): methods', '## Open loop (Table V): ablations',
                 '## Closed loop, log replay (Table IV)',
                 '## Closed loop, reactive agents (IDM', '| ours (M samples, CVaR) |',
                 '| DIPP-style (one prediction: the medoid) |', '| Vanilla IL',
                 'Recipe `diverse`', 'ours − dipp, all collisions (pp)', 'multimodal predictions',
                 'Closed loop (reactive agents), all collisions', '| step | seed 0 |',
                 '## Figures'):
    assert needle in text, needle
  if os.path.isdir(os.path.join(ROOT, '..', 'shared', 'data', 'real')):
    assert '| womd |' in text and '| av2 |' in text
    assert '| womd | 0 |' not in text and '| av2 | 0 |' not in text     # windows were converted
  assert (tmp_path / 'synthetic' / 'fig5_scenarios.png').exists()
