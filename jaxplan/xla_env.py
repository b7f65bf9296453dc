"""Opt-in XLA:CPU flags (the benchmarks in bench/ apply them; train.py, evaluate.py and the
tests run jaxlib's defaults, see the last paragraph).

jaxlib 0.10's XLA:CPU hands reduce fusions to YNNPACK. On the planner's small tensors
(reductions over axes of 2 to 25: the x / y of a displacement, the 25 circle pairs, the jvp of a
max over 10 agents) those ran 10-50x slower per element than XLA's own loops (a profile of the
circles planner: one [10, 10, 25, 5, 5, 2] sum of squares took 1.5 ms per iteration).
Measured on the 2-core Xeon of bench/results (M = 10, 50 Gauss-Newton iterations; timings on
this shared machine vary by ~20 % between runs): the circles planner 115 -> 69 ms per plan at
B = 1 and 87 -> 57 at B = 32; the train setting's forward + backward at B = 1 10.4 -> 4.4 ms
(frenet) and 23.7 -> 11.5 ms (circles); the frenet test setting is unchanged.

`apply()` adds YNN_OFF to XLA_FLAGS unless XLA_FLAGS already names that flag (a user's choice
wins). It must run before JAX creates its CPU backend (the first computation), and only acts on
the jaxlib versions known to have the flag: XLA aborts the process on an unknown flag. It is a
speed setting only: XLA's own loops compute the same operations (results agree to rounding).
Not the default of train.py / evaluate.py / the suite yet: with YNN fusions (partly) off, the
4-device float64 train step of tests/train/multidevice_check.py differs from the single-device
one by 3.4e-5 in the planner cost (7e-9 under jaxlib's defaults), in the suite even with only
the reduce fusions off; not yet understood. In a REPL or script: `xla_env.apply()` before the
first JAX computation, or set XLA_FLAGS yourself.
"""
import os

YNN_FLAG = 'xla_cpu_experimental_ynn_fusion_type'
YNN_OFF = f'--{YNN_FLAG}=-reduce'
KNOWN_JAXLIB = ('0.10.',)   # jaxlib versions whose XLA has YNN_FLAG


def flags_with_defaults(xla_flags: str, jaxlib_version: str) -> str:
  """XLA_FLAGS with jaxplan's defaults added (see the module docstring)."""
  if YNN_FLAG in xla_flags or not jaxlib_version.startswith(KNOWN_JAXLIB):
    return xla_flags
  return f'{xla_flags} {YNN_OFF}'.strip()


def apply(environ=None) -> str:
  """Sets environ['XLA_FLAGS'] (default os.environ) to `flags_with_defaults`; returns it."""
  import jaxlib
  environ = os.environ if environ is None else environ
  environ['XLA_FLAGS'] = flags_with_defaults(environ.get('XLA_FLAGS', ''), jaxlib.__version__)
  return environ['XLA_FLAGS']
