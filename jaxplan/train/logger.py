"""Metric logging: a CSV of every logged value (long format: step, split, name, value),
TensorBoard event files (tensorboardX, no TensorFlow), and a PNG of the curves."""
import csv
import os

import numpy as np


class MetricLogger:
  """Appends to workdir/metrics.csv. `resume_step`: the step a resumed run restarts from; rows a
  killed run logged after it (they are logged again) are dropped first, so no step repeats."""

  def __init__(self, workdir: str, tensorboard: bool = True, enabled: bool = True,
               resume_step: int = None):
    self.enabled = enabled
    self.path = os.path.join(workdir, 'metrics.csv')
    self.writer = None
    if not enabled:
      return
    os.makedirs(workdir, exist_ok=True)
    if resume_step is not None and os.path.exists(self.path):
      _truncate_after(self.path, resume_step)
    new = not os.path.exists(self.path)
    self._f = open(self.path, 'a', newline='')
    self._csv = csv.writer(self._f)
    if new:
      self._csv.writerow(['step', 'split', 'name', 'value'])
    if tensorboard:
      from tensorboardX import SummaryWriter
      self.writer = SummaryWriter(os.path.join(workdir, 'tensorboard'))

  def write(self, step: int, split: str, metrics: dict):
    if not self.enabled:
      return
    for k, v in metrics.items():
      v = float(v)
      self._csv.writerow([int(step), split, k, repr(v)])
      if self.writer is not None:
        self.writer.add_scalar(f'{split}/{k}', v, int(step))
    self._f.flush()

  def close(self):
    if self.enabled:
      self._f.close()
      if self.writer is not None:
        self.writer.close()


def _truncate_after(path: str, step: int):
  with open(path, newline='') as f:
    rows = list(csv.reader(f))
  keep = rows[:1] + [r for r in rows[1:] if r and int(r[0]) <= step]
  if len(keep) == len(rows):
    return
  tmp = path + '.tmp'
  with open(tmp, 'w', newline='') as f:
    csv.writer(f).writerows(keep)
  os.replace(tmp, path)


def read_metrics(path: str) -> dict:
  """{(split, name): (steps [n], values [n])} from a metrics.csv (later rows win on resume)."""
  rows = {}
  with open(path) as f:
    for r in csv.DictReader(f):
      rows.setdefault((r['split'], r['name']), {})[int(r['step'])] = float(r['value'])
  return {k: (np.array(sorted(v)), np.array([v[s] for s in sorted(v)])) for k, v in rows.items()}


def plot_curves(csv_path: str, out_png: str,
                panels=(('train', 'loss'), ('val', 'min_ade'), ('val', 'plan_l2_mean'),
                        ('val', 'val_loss'))):
  import matplotlib
  matplotlib.use('Agg')
  import matplotlib.pyplot as plt
  m = read_metrics(csv_path)
  panels = [p for p in panels if p in m]
  if not panels:
    return None
  fig, axes = plt.subplots(1, len(panels), figsize=(4.5 * len(panels), 3.5), squeeze=False)
  for ax, key in zip(axes[0], panels):
    s, v = m[key]
    ax.plot(s, v, '-o' if len(s) < 30 else '-', ms=3)
    ax.set_title(f'{key[0]} {key[1]}')
    ax.set_xlabel('step')
    ax.grid(alpha=0.3)
  fig.tight_layout()
  fig.savefig(out_png, dpi=90)
  plt.close(fig)
  return out_png
