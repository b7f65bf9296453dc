"""Index selections written for XLA's CPU backend, where the obvious ones are slow.

- `argmin_first`: jnp.argmin lowers to a variadic (value, index) reduce that XLA:CPU does not
  vectorise; a plain min, a compare and an integer min give the same index (the first minimum)
  at a fraction of the time (timed alone at B = 32, the circles gap with its search over
  [M, N, K, 25] circle pairs went from 28 to 17 ms with this change only).
- `take_steps`: static step indices that form an arithmetic progression become a strided slice
  instead of a gather.
"""
from typing import Sequence

import jax.numpy as jnp


def argmin_first(x, axis: int = -1):
  """Index of the first minimum along `axis` (jnp.argmin's result for finite x; NaN entries
  never win, and an all-NaN slice gives the last index). x [..., n] -> int32 [...]."""
  x = jnp.moveaxis(x, axis, -1)
  n = x.shape[-1]
  low = jnp.min(x, -1, keepdims=True)
  idx = jnp.min(jnp.where(x == low, jnp.arange(n, dtype=jnp.int32), n), -1)
  return jnp.minimum(idx, n - 1)


def take_steps(x, steps: Sequence[int], axis: int):
  """x's entries at the static indices `steps` along `axis` (a strided slice where the steps
  are evenly spaced and increasing, else a gather)."""
  s = tuple(int(i) for i in steps)
  if len(s) > 1 and s[1] > s[0] and all(b - a == s[1] - s[0] for a, b in zip(s, s[1:])):
    sl = [slice(None)] * x.ndim
    sl[axis] = slice(s[0], s[-1] + 1, s[1] - s[0])
    return x[tuple(sl)]
  return jnp.take(x, jnp.asarray(s, jnp.int32), axis=axis)
