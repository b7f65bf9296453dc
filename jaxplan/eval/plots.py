"""Drawing Scenes and Samples with matplotlib (Agg backend: works headless)."""
import matplotlib

matplotlib.use('Agg')
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Polygon  # noqa: E402

from jaxplan.geometry import box_corners  # noqa: E402
from jaxplan.scene import PEDESTRIAN, VALID, X, Y, HEADING, LENGTH, WIDTH, TYPE  # noqa: E402

EDGE_COLORS = {1: '#4c72b0', 2: '#4c72b0', 3: '#dd8452', 4: '#55a868'}  # succ, pred, left, right


def _draw_box(ax, corners, color, alpha=0.9, zorder=5):
  ax.add_patch(Polygon(corners, closed=True, facecolor=color, edgecolor='k', lw=0.6,
                       alpha=alpha, zorder=zorder))


def plot_scene(scene, ax=None, step=None, route=None, title=None, radius=None):
  """Lanes (arrows show direction), crosswalks, agent boxes at `step` (default: current), their
  history (solid) and future (dotted); the EV in red, pedestrians in green."""
  step = scene.current_index if step is None else step
  if ax is None:
    _, ax = plt.subplots(figsize=(7, 7))
  for lane in scene.lanes:
    p = lane.polyline
    ax.plot(p[:, 0], p[:, 1], color='0.75', lw=1.0, zorder=1)
    mid = len(p) // 2
    if len(p) > 2:
      ax.annotate('', xy=p[mid + 1], xytext=p[mid], zorder=1,
                  arrowprops=dict(arrowstyle='->', color='0.55', lw=0.8))
  for cw in scene.crosswalks:
    ax.add_patch(Polygon(cw, closed=True, facecolor='none', edgecolor='0.4', hatch='///', lw=0.5,
                         zorder=2))
  if route is not None:
    ax.plot(route[:, 0], route[:, 1], color='#c44e52', lw=2.5, alpha=0.35, zorder=3,
            label='EV route')
  tr = scene.tracks
  for a in range(tr.shape[0]):
    valid = tr[a, :, VALID] > 0.5
    if not valid[step]:
      continue
    is_ev = a == scene.sdc_index
    color = '#c44e52' if is_ev else ('#55a868' if tr[a, step, TYPE] == PEDESTRIAN else '#4c72b0')
    past = np.where(valid[:step + 1])[0]
    fut = np.where(valid[step:])[0] + step
    ax.plot(tr[a, past, X], tr[a, past, Y], color=color, lw=1.5, zorder=4)
    ax.plot(tr[a, fut, X], tr[a, fut, Y], color=color, lw=1.2, ls=':', zorder=4)
    _draw_box(ax, box_corners(*tr[a, step, [X, Y, HEADING, LENGTH, WIDTH]]), color)
  ev = tr[scene.sdc_index, step]
  r = radius or 60.0
  ax.set_xlim(ev[X] - r, ev[X] + r)
  ax.set_ylim(ev[Y] - r, ev[Y] + r)
  ax.set_aspect('equal')
  ax.set_title(title or f'{scene.scenario_id}  t={step * scene.dt:.1f}s', fontsize=9)
  ax.tick_params(labelsize=7)
  return ax


def plot_sample(sample, ax=None, index=0, title=None, show_edges=True, plan=None, samples=None):
  """One row of a Batch (EV frame): lane-graph nodes and edges, crosswalks, route, agents with
  history (solid) and ground-truth future (dashed); optional plan [T, >=2] and predicted
  samples [M, N, T, >=2]."""
  g = lambda x: np.asarray(x)[index]
  if ax is None:
    _, ax = plt.subplots(figsize=(7, 7))
  lanes, lv = g(sample.lanes), g(sample.lanes_valid)
  for l in np.where(lv)[0]:
    ax.plot(lanes[l, :, 0], lanes[l, :, 1], color='0.7', lw=1.0, zorder=1)
  if show_edges:
    edges = g(sample.lane_edges)
    for i, j in zip(*np.nonzero(edges)):
      if lv[i] and lv[j] and edges[i, j] in (1, 3, 4):
        a, b = lanes[i, -1, :2] if edges[i, j] == 1 else lanes[i, lanes.shape[1] // 2, :2], \
            lanes[j, 0, :2] if edges[i, j] == 1 else lanes[j, lanes.shape[1] // 2, :2]
        ax.annotate('', xy=b, xytext=a, zorder=2, arrowprops=dict(
            arrowstyle='->', color=EDGE_COLORS[int(edges[i, j])], lw=0.6, alpha=0.7))
  cws, cv = g(sample.crosswalks), g(sample.crosswalks_valid)
  for c in np.where(cv)[0]:
    ax.add_patch(Polygon(cws[c], closed=True, facecolor='none', edgecolor='0.4', hatch='///',
                         lw=0.5, zorder=2))
  route = g(sample.route)
  ax.plot(route[:, 0], route[:, 1], color='#c44e52', lw=3, alpha=0.3, zorder=3)
  hist, hv, fut, fv = g(sample.agents), g(sample.agents_valid), g(sample.future), g(sample.future_valid)
  size, typ = g(sample.agents_size), g(sample.agents_type)
  for a in range(hist.shape[0]):
    if not hv[a, -1]:
      continue
    color = '#c44e52' if a == 0 else ('#55a868' if typ[a] == PEDESTRIAN else '#4c72b0')
    h = hist[a][hv[a]]
    ax.plot(h[:, 0], h[:, 1], color=color, lw=1.5, zorder=4)
    f = fut[a][fv[a]]
    ax.plot(f[:, 0], f[:, 1], color=color, lw=1.0, ls='--', zorder=4)
    _draw_box(ax, box_corners(hist[a, -1, 0], hist[a, -1, 1], hist[a, -1, 2], size[a, 0],
                              size[a, 1]), color)
  if samples is not None:
    for m in range(samples.shape[0]):
      for a in range(samples.shape[1]):
        ax.plot(samples[m, a, :, 0], samples[m, a, :, 1], color='#8172b2', lw=0.6, alpha=0.5)
  if plan is not None:
    ax.plot(plan[:, 0], plan[:, 1], color='#c44e52', lw=2.0, zorder=6, label='plan')
  ax.set_aspect('equal')
  ax.set_xlim(-40, 80)
  ax.set_ylim(-60, 60)
  ax.set_title(title or 'sample (EV frame)', fontsize=9)
  ax.tick_params(labelsize=7)
  return ax
