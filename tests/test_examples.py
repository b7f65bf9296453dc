"""The REPL examples run as users run them (a subprocess each) and do what they say."""
import os
import re
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _run(script, *args, cache=None):
  cmd = [sys.executable, os.path.join('examples', script), *args]
  if cache:
    cmd += ['--cache_dir', str(cache)]
  r = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=900)
  assert r.returncode == 0, r.stderr[-3000:]
  return r.stdout


def _row(out, name, decimals_only=False):
  """The numbers of the output line starting with `name` (integers too unless decimals_only)."""
  line = next(l for l in out.splitlines() if l.startswith(name))
  pattern = r'-?\d+\.\d+' if decimals_only else r'-?\d+\.\d+|-?\d+(?=\s|$)'
  return [float(x) for x in re.findall(pattern, line[len(name):])]


def test_custom_cost_term_caps_the_speed():
  out = _run('custom_cost_term.py')
  free = _row(out, 'default terms', True)            # speed at 5 s, mean speed, distance
  capped = _row(out, '+ speed_cap', True)
  assert free[0] > 9.5                      # the free road: the EV keeps ~10 m/s
  assert capped[0] < 7.0 and capped[2] < free[2] - 10.0     # capped near 6 m/s, less distance


@pytest.fixture(scope='module')
def cache(tmp_path_factory):
  return tmp_path_factory.mktemp('examples-cache')


def test_swap_encoder_trains_both_and_the_new_one_has_no_graph_attention(cache):
  out = _run('swap_encoder.py', '--steps', '6', cache=cache)
  graph, no_graph = _row(out, 'graph'), _row(out, 'no_graph')
  assert no_graph[0] < graph[0]             # the GAT's parameters are gone
  assert all(v > 0 for v in graph[1:] + no_graph[1:])
  assert graph[1] != no_graph[1]            # different networks, different losses


def test_swap_sampler_evaluates_with_the_new_sampler(cache):
  out = _run('swap_sampler.py', '--steps', '4', cache=cache)
  ddim, ancestral = _row(out, 'DDIM (the default)'), _row(out, 'DDPM ancestral')
  assert len(ddim) == len(ancestral) == 6
  assert ddim[:3] != ancestral[:3]          # the samples (minADE, minFDE, diversity) changed


def test_ancestral_sampler_returns_the_denoisers_fixed_point():
  """A denoiser that always predicts x0 = c: every posterior mean is pulled to c and the last
  step (k = 0) has no noise, so the sample is exactly c (in float32)."""
  import jax
  import jax.numpy as jnp
  import numpy as np

  sys.path.insert(0, ROOT)
  from examples.swap_sampler import ancestral_sampler
  from jaxplan import diffusion
  c = jnp.linspace(-1, 1, 12).reshape(2, 6)
  x = ancestral_sampler(lambda x, k: jnp.broadcast_to(c, x.shape), diffusion.cosine_schedule(100),
                        (2, 6), jax.random.key(0))
  np.testing.assert_allclose(np.asarray(x), np.asarray(c), atol=1e-5)
