"""configs/womd.py and configs/av2.py: they validate, and the WOMD config (the paper's model
structure, shrunk in width and depth) builds and runs one joint train step on CPU."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from configs import av2, womd
from jaxplan.train.config_check import ConfigError, check_config
from jaxplan.train.loop import joint_options
from jaxplan.train.state import build
from jaxplan.train.step import make_train_step


def _get(c, key):
  for part in key.split('.'):
    c = c[part]
  return c


@pytest.mark.parametrize('mod', [womd, av2])
def test_paper_configs_differ_from_the_paper_exactly_where_they_say(mod):
  """Every value the paper states is set, except the documented deviations (no CPU choice of
  configs/default.py leaks in unlisted)."""
  c = mod.get_config()
  same = {k: _get(c, k) for k in womd.PAPER if k not in womd.DEVIATIONS}
  assert same == {k: v for k, v in womd.PAPER.items() if k not in womd.DEVIATIONS}
  for key in womd.DEVIATIONS:
    assert key in womd.PAPER and _get(c, key) != womd.PAPER[key], key
    assert key in womd.__doc__, key
  assert 'womd.py' in av2.__doc__ and 'DEVIATIONS' in av2.__doc__


def test_paper_configs_carry_the_paper_settings_and_need_data_dirs(tmp_path):
  for mod in (womd, av2):
    c = mod.get_config()
    assert (c.batch_size, c.predictor.dim, c.train.num_epochs, c.train.pretrain_epochs) == \
        (512, 256, 100.0, 80.0)
    assert (c.train.learning_rate, c.train.warmup_steps, c.train.clip_norm) == (5e-4, 2000, 5.0)
    # one schedule through both stages and the planner's gradient in full (configs/default.py
    # gives the joint stage its own and a tenth of that gradient)
    assert (c.train.joint_learning_rate, c.train.joint_warmup_steps,
            c.train.planner_grad_scale) == (0.0, 0, 1.0)
    assert (c.planner.train.iterations, c.planner.train.step_size) == (2, 0.4)
    check_config(c, num_devices=8)                        # 512 splits over 8 devices
    c.input.train_dir = ''
    with pytest.raises(ConfigError, match='input.train_dir'):
      check_config(c, num_devices=1)


@pytest.mark.slow
def test_womd_config_runs_one_joint_step_at_tiny_width(tiny):
  c = womd.get_config()
  c.batch_size = 2
  c.predictor.dim = 16
  c.predictor.heads = 2
  # one GAT layer and one decoder block: the paper's others repeat them (same code path), and
  # each costs ~15 s of compile on 2 cores
  c.predictor.gat_layers = 1
  c.predictor.denoiser_layers = 1
  c.input.train_dir = c.input.val_dir = tiny['train_src'].directory
  check_config(c, num_devices=1)
  model, state, tx, num_steps, pre = build(c, tiny['train_src'])
  assert num_steps == round(100 * (len(tiny['train_src']) // 2)) and pre == round(0.8 * num_steps)
  step = jax.jit(make_train_step(model, tx, 'joint', dict(c.train.loss_weights),
                                 c.train.cost_scale, **joint_options(c)))
  new, metrics = step(state, jax.tree.map(jnp.asarray, tiny['batch']))
  assert np.isfinite(float(metrics['loss'])) and 'denoise_loss' not in metrics
  assert int(new.step) == 1
