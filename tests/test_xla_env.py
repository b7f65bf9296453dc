import os
import subprocess
import sys

from jaxplan import xla_env


def test_defaults_are_added_once_and_never_override_the_users_choice():
  ynn = xla_env.YNN_OFF
  assert xla_env.flags_with_defaults('', '0.10.2') == ynn
  assert xla_env.flags_with_defaults('--a=1', '0.10.2') == f'--a=1 {ynn}'
  assert xla_env.flags_with_defaults(ynn, '0.10.2') == ynn                       # once
  mine = f'--{xla_env.YNN_FLAG}=+reduce'
  assert xla_env.flags_with_defaults(mine, '0.10.2') == mine                     # the user's
  assert xla_env.flags_with_defaults('--a=1', '0.11.0') == '--a=1'   # a jaxlib not known to
  env = {'XLA_FLAGS': '--a=1'}                                          # have the flag
  got = xla_env.apply(env)
  assert env['XLA_FLAGS'] == got and got.startswith('--a=1')


def test_the_flag_is_one_this_jaxlib_accepts():
  """XLA aborts on an unknown flag: the flag apply() adds must let a JAX process compute."""
  env = dict(os.environ, XLA_FLAGS=xla_env.flags_with_defaults('', __import__('jaxlib').__version__),
             JAX_PLATFORMS='cpu')
  r = subprocess.run([sys.executable, '-c', 'import jax.numpy as j; print(float(j.ones(3).sum()))'],
                     env=env, capture_output=True, text=True, timeout=120)
  assert r.returncode == 0 and r.stdout.strip() == '3.0', r.stderr[-2000:]
