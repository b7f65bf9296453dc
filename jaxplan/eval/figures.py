"""Figures of an evaluation: Fig. 5-style scenario grids (plan, M sampled futures, ground truth
dashed), Fig. 6-style closed-loop snapshots and a frame strip of one closed-loop episode."""
import matplotlib

matplotlib.use('Agg')
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from jaxplan.geometry import box_corners  # noqa: E402
from jaxplan.eval.plots import _draw_box, plot_sample, plot_scene  # noqa: E402
from jaxplan.scene import LENGTH, WIDTH  # noqa: E402


def _grid(n, size=5.0):
  cols = min(3, n)
  rows = -(-n // cols)
  fig, axes = plt.subplots(rows, cols, figsize=(size * cols, size * rows), squeeze=False)
  for ax in axes.flat[n:]:
    ax.axis('off')
  return fig, axes.flat


def scenario_grid(batch, plans, predictions, path, titles=None):
  """plans [B, T, >=2], predictions [B, M, A, T, >=2] (EV at agent 0) -> PNG at path."""
  b = plans.shape[0]
  fig, axes = _grid(b)
  for i, ax in zip(range(b), axes):
    plot_sample(batch, ax=ax, index=i, plan=plans[i], samples=predictions[i][:, 1:],
                title=(titles[i] if titles else
                       f'sample {i}: plan (red), {predictions.shape[1]} samples (purple), '
                       f'log dashed'))
  fig.tight_layout()
  fig.savefig(path, dpi=80)
  plt.close(fig)
  return path


def _overlay(ax, scene, ep, upto=None):
  traj = ep['traj'] if upto is None else ep['traj'][:upto + 1]
  log = ep['log']
  ax.plot(log[:, 0], log[:, 1], color='k', ls='--', lw=1.2, zorder=7, label='log')
  ax.plot(traj[:, 0], traj[:, 1], color='#c44e52', lw=2.2, zorder=8, label='closed loop')
  ev = scene.tracks[scene.sdc_index, scene.current_index]
  x, y, h = traj[-1]
  _draw_box(ax, box_corners(x, y, h, ev[LENGTH], ev[WIDTH]), '#ff9f9b', zorder=9)
  ax.set_xlim(x - 45, x + 45)
  ax.set_ylim(y - 45, y + 45)


def closed_loop_grid(scenes, episodes, path):
  """The final frame of each episode: agents at that step, the simulated EV path against the
  logged one."""
  fig, axes = _grid(len(scenes))
  for sc, ep, ax in zip(scenes, episodes, axes):
    step = sc.current_index + ep['steps']
    plot_scene(sc, ax=ax, step=min(step, sc.num_steps - 1),
               title=f"{sc.scenario_id}: {ep['status']} after {ep['steps'] / 10:.1f} s, "
                     f"progress {ep['progress']:.0f} m")
    _overlay(ax, sc, ep)
  fig.tight_layout()
  fig.savefig(path, dpi=80)
  plt.close(fig)
  return path


def episode_strip(scene, ep, path, frames: int = 4):
  """`frames` snapshots of one closed-loop episode, evenly spaced in time."""
  ks = np.linspace(0, ep['steps'], frames).astype(int)
  fig, axes = plt.subplots(1, frames, figsize=(4.5 * frames, 4.5), squeeze=False)
  for k, ax in zip(ks, axes[0]):
    plot_scene(scene, ax=ax, step=scene.current_index + k, title=f't = {k / 10:.1f} s')
    _overlay(ax, scene, ep, upto=k)
  fig.tight_layout()
  fig.savefig(path, dpi=80)
  plt.close(fig)
  return path
