"""The predicted distribution against the true one: M samples vs J true draws of the future.

Only the synthetic source knows the true conditional distribution of the future given the past:
`generate_scene(seed, future_seed=j)` re-draws it (`jaxplan.data.redraws` caches J draws per
held-out window). No WOMD study can measure these; minADE only asks that one sample be near the
one logged future.

- coverage (mode recall): the share of (true draw, agent) pairs whose endpoint lies within
  `threshold` m of the same agent's endpoint in at least one sample;
- precision (no invented modes): the share of (sample, agent) pairs within `threshold` m of the
  agent's endpoint in at least one true draw;
- diversity of the samples and of the true draws (`metrics.sample_diversity`, the same
  definition for both); their ratio is taken over a split (means), since a scene whose future
  is determined has true diversity ~0;
- the energy score ES = E||X - y|| - 1/2 E||X - X'|| (Gneiting & Raftery 2007), X, X' from the
  samples, averaged over y the true draws: a proper scoring rule for sample sets (its expectation
  is minimised only by the true distribution), so, unlike coverage and precision, it cannot be
  gamed by spreading or collapsing the samples; per agent on the whole trajectory, with the
  RMS displacement over the steps valid in every draw as the norm (metres, like ADE), averaged
  over agents. Lower is better; samples equal to the draws still score > 0 (the true spread).

Shapes: samples [B, M, N, T, 2], draws [B, J, N, T, 2], draws_valid [B, J, N, T] (agents are the
window's N surrounding agents, EV excluded, in the EV frame). Every function returns
(value [B], valid [B]); valid is False where a scene has no agent to score.
"""
import functools

import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from jaxplan.eval.metrics import sample_diversity, scored

THRESHOLD = 2.0   # m, endpoint distance that counts as "the same mode"
# metric-name prefix per kind of true draw (jaxplan.data.redraws.ROUTES)
PREFIX = {'kept': 'true_', 'redrawn': 'true_redrawn_', 'drivers': 'true_drivers_'}


def _endpoint_distances(samples, draws):
  """[B, J, M, N]: distance between draw j's and sample m's final position of each agent."""
  return jnp.linalg.norm(draws[:, :, None, :, -1] - samples[:, None, :, :, -1], axis=-1)


def endpoint_coverage(samples, draws, draws_valid, threshold: float = THRESHOLD):
  """Share of (draw, agent) pairs, the agent valid at that draw's final step, whose endpoint
  some sample's endpoint of the same agent reaches within `threshold` m. [B], valid [B]."""
  end_ok = draws_valid[..., -1]                                        # [B, J, N]
  covered = jnp.min(_endpoint_distances(samples, draws), axis=2) < threshold
  n = jnp.sum(end_ok, (1, 2))
  return jnp.sum(covered & end_ok, (1, 2)) / jnp.maximum(n, 1), n > 0


def endpoint_precision(samples, draws, draws_valid, threshold: float = THRESHOLD):
  """Share of (sample, agent) pairs, over agents valid at the final step of some draw, whose
  endpoint lies within `threshold` m of that agent's endpoint in a valid draw. [B], valid [B]."""
  end_ok = draws_valid[..., -1]                                        # [B, J, N]
  d = jnp.where(end_ok[:, :, None], _endpoint_distances(samples, draws), jnp.inf)
  near = jnp.min(d, axis=1) < threshold                               # [B, M, N]
  agent = jnp.any(end_ok, axis=1)                                      # [B, N]
  n = samples.shape[1] * jnp.sum(agent, -1)
  return jnp.sum(near & agent[:, None], (1, 2)) / jnp.maximum(n, 1), n > 0


def diversities(samples, draws, draws_valid):
  """(sample diversity [B], true-draw diversity [B]), both `metrics.sample_diversity` over the
  agents valid at the final step of every draw; valid [B] where there is such an agent."""
  final = jnp.all(draws_valid[..., -1], axis=1)                        # [B, N]
  return sample_diversity(samples, final), sample_diversity(draws, final), jnp.any(final, -1)


def _rms(a, b, mask):
  """RMS distance over the masked steps: a [..., T, 2], b [..., T, 2], mask [..., T]."""
  sq = jnp.sum((a - b) ** 2, -1)
  return jnp.sqrt(jnp.sum(jnp.where(mask, sq, 0.0), -1) / jnp.maximum(jnp.sum(mask, -1), 1)
                  + 1e-12)


def energy_score(samples, draws, draws_valid):
  """Mean over the true draws y and the scored agents of E||X - y|| - 1/2 E||X - X'||, X, X'
  the M samples of that agent, ||.|| the RMS displacement over the steps where the agent is
  valid in every draw (m). Agents without such a step are not scored. [B], valid [B]."""
  mask = jnp.all(draws_valid, axis=1)                                  # [B, N, T]
  to_draw = _rms(samples[:, None], draws[:, :, None], mask[:, None, None])     # [B, J, M, N]
  spread = _rms(samples[:, :, None], samples[:, None], mask[:, None, None])    # [B, M, M, N]
  es = jnp.mean(to_draw, (1, 2)) - 0.5 * jnp.mean(spread, (1, 2))    # [B, N]
  scored = jnp.any(mask, -1)
  n = jnp.sum(scored, -1)
  return jnp.sum(jnp.where(scored, es, 0.0), -1) / jnp.maximum(n, 1), n > 0


def distribution_metrics(samples, draws, draws_valid, threshold: float = THRESHOLD) -> dict:
  """All of the above: name -> (value [B], valid [B]); 'diversity_true' next to
  'diversity_samples' (the ratio is taken over a split: `diversity_ratio`)."""
  div_s, div_t, div_ok = diversities(samples, draws, draws_valid)
  return {'coverage': endpoint_coverage(samples, draws, draws_valid, threshold),
          'precision': endpoint_precision(samples, draws, draws_valid, threshold),
          'diversity_samples': (div_s, div_ok), 'diversity_true': (div_t, div_ok),
          'energy_score': energy_score(samples, draws, draws_valid)}


def diversity_ratio(means: dict) -> float:
  """Split-level sample / true-draw diversity from aggregated means (nan without true spread)."""
  true = means.get('diversity_true', float('nan'))
  return means.get('diversity_samples', float('nan')) / true if true > 0 else float('nan')


def evaluate_batch(model, params, batch, key, draws, draws_valid, *, num_samples: int,
                   ddim_steps: int, threshold: float = THRESHOLD) -> dict:
  """The model's M DDIM samples of one batch against its true draws: name -> [B] with
  '<name>_valid' masks (open_loop's per-sample convention). draws [B, J, A, T, >=2],
  draws_valid [B, J, A, T] (EV at agent 0, not scored; agents not valid now never count)."""
  from jaxplan.eval.baselines import sample_futures
  _, states = sample_futures(model, params, batch, key, num_samples, ddim_steps)
  return sample_metrics(states, batch, draws, draws_valid, threshold)


def sample_metrics(states, batch, draws, draws_valid, threshold: float = THRESHOLD) -> dict:
  """`evaluate_batch` from the sampled states [B, M, A, T, >=2] (e.g. `ours`' Outcome
  predictions, which are `sample_futures`' states for the same key)."""
  now = batch.agents_valid[:, None, 1:, -1:]                          # [B, 1, N, 1]
  out = distribution_metrics(states[:, :, 1:, :, :2], draws[:, :, 1:, :, :2],
                             draws_valid[:, :, 1:] & now, threshold)
  res = {}
  for k, (v, ok) in out.items():
    res[k], res[k + '_valid'] = v.astype(jnp.float32), ok
  return res


@functools.lru_cache(maxsize=16)
def make_evaluate_fn(model, num_samples: int, ddim_steps: int, scored_agents: int = 0):
  """(params, batch, key, draws, draws_valid) -> `evaluate_batch`'s metrics, cached per (model,
  M, steps, scored_agents; > 0: only the nearest scored_agents agents scored, `metrics.scored`):
  the samples are `ours`' (the sampler program every method shares,
  `baselines.sample_futures`: the same samples for the same key as open loop and validation),
  without planning them; the metrics are jitted apart."""
  from jaxplan.eval.baselines import sample_futures
  metrics = jax.jit(sample_metrics)

  def evaluate(params, batch, key, draws, draws_valid):
    states = sample_futures(model, params, batch, key, num_samples, ddim_steps)[1]
    return metrics(states, scored(batch, scored_agents), draws, draws_valid)
  return evaluate


def run_split(fn, params, source, redraws, key, batch_size: int, progress: bool = False) -> list:
  """Per-window distribution metrics (fn from `make_evaluate_fn`) over the windows that have
  true draws (`Redraws`): a list of per-batch dicts (numpy) with 'row_valid', for
  `open_loop.aggregate` / `confidence`."""
  from jaxplan.data import pipeline
  n = len(redraws.index)
  outs = []
  for i, lo in enumerate(tqdm(range(0, n, batch_size), desc='true distribution',
                              disable=not progress)):
    take = np.minimum(np.arange(lo, lo + batch_size), n - 1)          # pad with the last one
    arrays = pipeline.stack([source[int(redraws.index[j])] for j in take])
    o = jax.device_get(fn(params, pipeline.to_batch(arrays), jax.random.fold_in(key, i),
                          redraws.future[take], redraws.future_valid[take]))
    outs.append({**o, 'row_valid': np.arange(lo, lo + batch_size) < n})
  return outs


# (column title, key, scale) of the true-distribution table
TABLE = (('Coverage %', 'coverage', 100.0), ('Precision %', 'precision', 100.0),
         ('Diversity (samples) m', 'diversity_samples', 1.0),
         ('Diversity (true) m', 'diversity_true', 1.0), ('Diversity ratio', 'diversity_ratio', 1.0),
         ('Energy score m', 'energy_score', 1.0))


def table(ci: dict) -> str:
  """Markdown: one row, name -> (mean, 95% half-width, n) as from open_loop.confidence."""
  head = '| ' + ' | '.join(t for t, _, _ in TABLE) + ' | windows |'
  cells = []
  for _, k, scale in TABLE:
    mean, half, _ = ci[k]
    cells.append(f'{mean * scale:.2f}' + ('' if half != half else f' ± {half * scale:.2f}'))
  n = ci['energy_score'][2]
  return '\n'.join([head, '|' + '---|' * (len(TABLE) + 1), '| ' + ' | '.join(cells) + f' | {n} |'])
