"""How well the true draws of one kind predict those of another, on held-out synthetic windows:

  python bench/true_brackets.py [--draws 20] [--kinds kept,redrawn,drivers]
                                [--out bench/results/true_brackets.md]

The three kinds of true draw (jaxplan/data/redraws.py) re-draw the future from the same past:
'kept' keeps every hidden variable of the log, 'redrawn' (r) draws the junction choices again,
'drivers' (d) also draws the drivers' hidden parameters again from their prior. A predictor sees
only the past, so what it can know lies between (r), which still knows the log's drivers, and
(d), which knows nothing of them. Each row scores J/2 draws of one kind as the samples against
J/2 draws of another as the truth (disjoint halves: the first half samples, the second half the
truth), with the metrics of validation (`jaxplan.eval.distribution`). The (d) draws scored
against the (r) truth are a predictor that has the drivers' prior right and infers nothing of
the drivers from the past: the precision (r) that such a predictor reaches.

Uses configs/synthetic.py's validation split and eval.true_draw_scenes of its scenes. With
--draws 20 the rows score 10 draws against 10, as validation scores the model's M = 10 samples
against its 10 true draws (more truths raise precision, more samples coverage); the draws are
generated once and cached with the split (about 2-4 min per kind on 2 cores).
"""
import argparse
import os
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

from bench.common import header, table, write  # noqa: E402  (first: the XLA flags)
import numpy as np  # noqa: E402

from bench.true_distribution import _rows, cells, score_halves  # noqa: E402
from configs import synthetic as synthetic_config  # noqa: E402
from jaxplan.data import pipeline, redraws as redraws_lib  # noqa: E402
from jaxplan.eval import distribution as D  # noqa: E402

NAMES = {'kept': 'kept', 'redrawn': '(r) redrawn', 'drivers': '(d) drivers'}


def joined(samples, truth, half: int):
  """Redraws whose first `half` draws are the samples kind's first half and whose others are
  the truth kind's second half (disjoint future seeds: no draw is paired with its twin)."""
  both = lambda f: np.concatenate([getattr(samples, f)[:, :half], getattr(truth, f)[:, half:]],
                                  axis=1)
  return truth._replace(future=both('future'), future_valid=both('future_valid'))


def bracket_rows(config, src, kinds=redraws_lib.ROUTES):
  """{(samples kind, truth kind): confidence dict} over the config's true-draw windows
  (eval.true_draws per window and kind): the first half of the samples kind's draws against
  the second half of the truth kind's."""
  red = {k: redraws_lib.val_redraws(config, src, k) for k in kinds}
  first = red[kinds[0]]
  for k, r in red.items():
    if not np.array_equal(r.index, first.index):
      raise ValueError(f'true draws {k!r}: their windows differ from the {kinds[0]!r} ones')
  half = config.eval.true_draws // 2
  return {(samples, truth): _rows({'x': score_halves}, src,
                                  joined(red[samples], red[truth], half),
                                  config.eval.batch_size)['x']
          for truth in kinds for samples in kinds}


def main():
  ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
  ap.add_argument('--draws', type=int, default=20, help='true draws per window and kind')
  ap.add_argument('--kinds', default=','.join(redraws_lib.ROUTES))
  ap.add_argument('--out', default=os.path.join(ROOT, 'bench', 'results', 'true_brackets.md'))
  args = ap.parse_args()
  kinds = tuple(args.kinds.split(','))
  if not set(kinds) <= set(redraws_lib.ROUTES) or args.draws < 2:
    raise SystemExit(f'--kinds must be among {redraws_lib.ROUTES}, --draws >= 2')
  config = synthetic_config.get_config()
  config.eval.true_draws = args.draws
  src = pipeline.make_source(config, 'val')
  rows = bracket_rows(config, src, kinds)
  half = config.eval.true_draws // 2
  cols = ['samples', 'truth'] + [t for t, _, _ in D.TABLE] + ['windows']
  body = []
  for (samples, truth), ci in rows.items():
    body.append([f'{half} {NAMES[samples]} draws', f'{half} {NAMES[truth]} draws'] + cells(ci)
                + [ci['energy_score'][2]])
  write(args.out, header('The true draws of one kind as predictions of another')
        + f'{len(rows)} pairs of (samples, truth) kinds on the first window of '
        f'{config.eval.true_draw_scenes} held-out scenes of configs/synthetic.py, '
        f'{config.eval.true_draws} cached draws of each kind per window (see the script\'s '
        'docstring). Mean ± 95 % interval over the windows.\n\n' + table(cols, body))


if __name__ == '__main__':
  main()
