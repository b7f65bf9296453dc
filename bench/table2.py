"""Table II in full: the directed lane graph against the vectorized map, both halves (speed and
prediction accuracy), trained with the same budget on the same data, several seeds.

  python bench/table2.py                          # configs/default.py, 3 seeds per encoder
  python bench/table2.py --config configs/synthetic.py --seeds 0   # the results run's size

Each (encoder, seed) is one `train.py` run (resumed / reused when finished with the same code
and config: bench.synthetic.train_and_eval) and one open-loop evaluation of ours on the held-out
split. Seconds per epoch twice: from the training's own logged steps per second (metrics.csv;
the pre-training and joint stages separately: the same runs as the accuracy, but shared with
whatever else ran on the machine) and from timed jitted train steps measured first, on the
quiet machine (`timed_speed`, as bench/train.py). Accuracy:
minADE / minFDE over the M samples and, on synthetic data, the samples against the true draws
of the future (coverage, precision, energy score). Across seeds: mean ± t-interval of the seed
means; graph − vector is also paired per held-out window, pooled over the seeds.
-> bench/results/table2.md
"""
import argparse
import csv
import json
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import numpy as np  # noqa: E402

from bench.common import across_seeds, fmt, header, write  # noqa: E402
from bench.synthetic import paired, read_csv, train_and_eval  # noqa: E402
from jaxplan.cli import load_config  # noqa: E402

ENCODERS = ('graph', 'vector')
ACCURACY = (('min_ade', 'minADE m', 1), ('min_fde', 'minFDE m', 1))
TRUTH = (('coverage', 'coverage', 1), ('precision', 'precision', 1),
         ('energy_score', 'energy score m', 1))


def run_config(config_path, encoder, seed):
  c = load_config(config_path)
  c.seed = seed
  c.input.shuffle_seed = seed
  c.predictor.encoder = encoder
  return c


def stage_speed(metrics_csv, pretrain_steps):
  """Median logged steps/s of the pre-training and the joint stage: {stage: steps/s}."""
  per = {'pretrain': [], 'joint': []}
  with open(metrics_csv) as f:
    for r in csv.reader(f):
      if len(r) == 4 and r[1] == 'train' and r[2] == 'steps_per_s':
        per['pretrain' if int(r[0]) <= pretrain_steps else 'joint'].append(float(r[3]))
  # the first logged value of a stage includes compiling its step
  return {k: float(np.median(v[1:] if len(v) > 2 else v)) if v else float('nan')
          for k, v in per.items()}


def timed_speed(cfg, repeats=5) -> dict:
  """{(encoder, stage): seconds per jitted train step} at cfg's batch size, after compiling
  (`bench.train.measure`; run on a quiet machine: the runs' logged rates share it with
  whatever else runs)."""
  from bench import train as train_bench
  from jaxplan.data import pipeline
  src = pipeline.make_source(cfg, 'train', progress=False)
  out = {}
  for enc in ENCODERS:
    for stage in ('pretrain', 'joint'):
      c = cfg.copy_and_resolve_references()
      c.predictor.encoder = enc
      out[enc, stage] = train_bench.measure(c, src, stage, cfg.batch_size, repeats)[1]
      print(f'timed {enc} {stage}: {out[enc, stage] * 1e3:.0f} ms/step', flush=True)
  return out


def table_text(res, speed, csvs, seeds, cfg, timed=None) -> str:
  """Table II's markdown from the runs of both encoders: res[(encoder, seed)] the evaluation
  results, speed[(encoder, seed)] `stage_speed`, csvs[(encoder, seed)] ours' per-window CSV;
  timed: optional `timed_speed` (columns of seconds per epoch from timed steps)."""
  n_train = cfg.input.train_scenes * 3          # windows per scene (7 s windows, 1 s stride)
  text = (f'{cfg.train.num_steps} steps at batch {cfg.batch_size} ({cfg.train.pretrain_steps} '
          f'pre-training), seeds {seeds}; an epoch = {n_train} training windows. Speed from '
          'each run\'s logged steps/s (median); accuracy of ours (M samples) on the held-out '
          'split; mean ± t-interval over the seeds.\n\n')
  cols = ['encoder', 's/epoch pre-training (logged)', 's/epoch joint (logged)']
  cols += ['s/epoch pre-training (timed)', 's/epoch joint (timed)'] if timed else []
  cols += [c[1] for c in ACCURACY] + [c[1] for c in TRUTH] + ['seeds']
  text += '| ' + ' | '.join(cols) + ' |\n' + '|---' * len(cols) + '|\n'
  steps_per_epoch = n_train / cfg.batch_size
  for enc in ENCODERS:
    cells = [enc]
    for stage in ('pretrain', 'joint'):
      per = [steps_per_epoch / speed[enc, s][stage] for s in seeds]
      cells.append(fmt(*across_seeds(per)[:2]))
    for stage in ('pretrain', 'joint') if timed else ():
      cells.append(f'{timed[enc, stage] * steps_per_epoch:.2f}')
    for key, _, scale in ACCURACY:
      cells.append(fmt(*across_seeds([res[enc, s]['open_loop']['ours'][key][0]
                                      for s in seeds])[:2], scale))
    for key, _, scale in TRUTH:
      vals = [(res[enc, s].get('true_distribution') or {}).get(key) for s in seeds]
      cells.append(fmt(*across_seeds([v[0] for v in vals])[:2], scale)
                   if all(vals) else '–')
    text += '| ' + ' | '.join(cells) + f' | {len(seeds)} |\n'
  text += '\nvector / graph seconds per epoch, logged: ' + ', '.join(
      f'{stage} {np.mean([speed["graph", s][stage] / speed["vector", s][stage] for s in seeds]):.2f}x'
      for stage in ('pretrain', 'joint'))
  if timed:
    text += '; timed: ' + ', '.join(f'{stage} {timed["vector", stage] / timed["graph", stage]:.2f}x'
                                    for stage in ('pretrain', 'joint'))
  text += ' (the paper: 3.3x on WOMD, GPU).\n\n'
  text += ('graph − vector, paired per held-out window and pooled over the seeds (the same '
           'windows in both runs of a seed):\n\n| metric | graph − vector | n |\n|---|---|---|\n')
  for key, name, scale in ACCURACY + (('collision', 'collision pp', 100),):
    a = np.concatenate([csvs['graph', s][key] for s in seeds])
    b = np.concatenate([csvs['vector', s][key] for s in seeds])
    m, h, n = paired(a, b, np.isfinite(a) & np.isfinite(b))
    text += f'| {name} | {fmt(m, h, scale)} | {n} |\n'
  return text + '\n'


def main():
  ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
  ap.add_argument('--config', default='configs/default.py')
  ap.add_argument('--seeds', default='0,1,2')
  ap.add_argument('--workdir', default='runs/table2')
  ap.add_argument('--out', default='bench/results/table2.md')
  ap.add_argument('--no_timing', action='store_true', help='skip the timed train steps')
  ap.add_argument('--from_runs', action='store_true',
                  help='tabulate the finished runs in --workdir as they are, whatever code made '
                  'them (their provenance.json is printed), without training or evaluating')
  ap.add_argument('--progress', action='store_true')
  args = ap.parse_args()
  seeds = [int(s) for s in args.seeds.split(',')]
  cfg = run_config(args.config, 'graph', seeds[0])
  timed = None if args.no_timing else timed_speed(cfg)   # first, while nothing else runs here
  res, speed, minutes, csvs, made_by = {}, {}, {}, {}, set()
  for enc in ENCODERS:
    for s in seeds:
      c = run_config(args.config, enc, s)
      c.eval.closed_loop.reactive = ()
      wd = os.path.join(args.workdir, enc, f'seed{s}')
      print(f'== {enc} seed {s}: {wd}', flush=True)
      if args.from_runs:
        with open(os.path.join(wd, 'provenance.json')) as f:
          prov = json.load(f)
        with open(os.path.join(wd, 'eval', 'results.json')) as f:
          res[enc, s] = json.load(f)
        minutes[enc, s] = prov['train_min']
        made_by.add(prov['train']['code'])
      else:
        res[enc, s], minutes[enc, s] = train_and_eval(c, wd, ('ours',), args.progress,
                                                      closed_loop=False)
      speed[enc, s] = stage_speed(os.path.join(wd, 'metrics.csv'), c.train.pretrain_steps)
      csvs[enc, s] = read_csv(os.path.join(wd, 'eval', 'open_loop_ours.csv'))
  text = header('Table II: directed lane graph vs vectorized map')
  if made_by:
    text += f'The runs were made by code version(s) {sorted(made_by)} (`--from_runs`).\n\n'
  text += (f'Config `{args.config}`. Training minutes: ' + ', '.join(
      f'{e}/{s} {m:.1f}' for (e, s), m in minutes.items()) + '.\n\n')
  text += table_text(res, speed, csvs, seeds, cfg, timed)
  write(os.path.abspath(args.out), text)


if __name__ == '__main__':
  main()
