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


def episode_gif(scene, ep, path, stride: int = 2, radius: float = 40.0, dpi: int = 60,
                title: str = ''):
  """An animated GIF of one recorded closed-loop episode (`simulate(..., record=n)`): at every
  `stride`-th simulated step the lanes and crosswalks, the agents as simulated (boxes), the M
  predicted futures of the surrounding agents (purple) and of the EV (pink), the plan (red), the
  EV's path so far and the logged one (dashed). 10 / stride frames per simulated second,
  played in real time. Returns `path`."""
  from matplotlib import animation
  from matplotlib.patches import Polygon
  from jaxplan.scene import PEDESTRIAN
  frames = ep.get('frames') or []
  if not frames:
    raise ValueError(f'{scene.scenario_id}: the episode has no recorded frames (simulate with '
                     'record > 0)')
  frames = frames[::stride]
  fig, ax = plt.subplots(figsize=(5, 5))
  ev_index = scene.sdc_index
  log = ep['log']

  def draw(i):
    fr = frames[i]
    ax.clear()
    for lane in scene.lanes:
      p = lane.polyline
      ax.plot(p[:, 0], p[:, 1], color='0.8', lw=0.8, zorder=1)
    for cw in scene.crosswalks:
      ax.add_patch(Polygon(cw, closed=True, facecolor='none', edgecolor='0.5', hatch='///',
                           lw=0.4, zorder=2))
    ax.plot(log[:, 0], log[:, 1], color='k', ls='--', lw=1.0, zorder=3)
    k = fr['step'] - scene.current_index
    traj = ep['traj'][:k + 1]
    ax.plot(traj[:, 0], traj[:, 1], color='#c44e52', lw=1.8, zorder=6)
    if 'samples' in fr:
      for m in range(fr['samples'].shape[0]):
        for a in range(fr['samples'].shape[1]):
          c = '#e8a0bf' if a == 0 else '#8172b2'
          ax.plot(fr['samples'][m, a, :, 0], fr['samples'][m, a, :, 1], color=c, lw=0.6,
                  alpha=0.5, zorder=4)
    ax.plot(fr['plan'][:, 0], fr['plan'][:, 1], color='#c44e52', lw=2.2, zorder=7)
    for a, row in enumerate(fr['agents']):
      if row[5] < 0.5:
        continue
      color = '#c44e52' if a == ev_index else ('#55a868' if row[6] == PEDESTRIAN else '#4c72b0')
      _draw_box(ax, box_corners(row[0], row[1], row[2], row[3], row[4]), color, zorder=8)
    ev = fr['agents'][ev_index]
    ax.set_xlim(ev[0] - radius, ev[0] + radius)
    ax.set_ylim(ev[1] - radius, ev[1] + radius)
    ax.set_aspect('equal')
    ax.tick_params(labelsize=6)
    ax.set_title(f'{title}{scene.scenario_id}  t = {k * scene.dt:.1f} s  ({ep["status"]})',
                 fontsize=8)

  anim = animation.FuncAnimation(fig, draw, frames=len(frames))
  anim.save(path, writer=animation.PillowWriter(fps=max(1, round(1 / (scene.dt * stride)))),
            dpi=dpi)
  plt.close(fig)
  return path
