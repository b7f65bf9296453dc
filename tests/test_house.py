"""Layering of the package: the library never reads the experiment configs, evaluation does not
depend on the training loop, and the wheel installs `jaxplan` alone."""
import ast
import dataclasses
import os
import tomllib

import setuptools

from configs import default
from jaxplan.data.features import FeatureConfig

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _imports(path):
  tree = ast.parse(open(path).read(), path)
  for node in ast.walk(tree):
    if isinstance(node, ast.Import):
      yield from (a.name for a in node.names)
    elif isinstance(node, ast.ImportFrom) and node.module:
      yield node.module
      yield from (f'{node.module}.{a.name}' for a in node.names)


def _modules(sub):
  for d, _, files in os.walk(os.path.join(ROOT, sub)):
    for f in files:
      if f.endswith('.py'):
        yield os.path.join(d, f)


def test_the_library_never_imports_the_experiment_configs():
  bad = [(os.path.relpath(p, ROOT), m) for p in _modules('jaxplan') for m in _imports(p)
         if m == 'configs' or m.startswith('configs.')]
  assert not bad, bad


def test_evaluation_does_not_import_the_training_loop():
  bad = [(os.path.relpath(p, ROOT), m) for p in _modules('jaxplan/eval') for m in _imports(p)
         if m.startswith('jaxplan.train.loop')]
  assert not bad, bad


def test_the_wheel_installs_no_top_level_configs_package():
  with open(os.path.join(ROOT, 'pyproject.toml'), 'rb') as f:
    find = tomllib.load(f)['tool']['setuptools']['packages']['find']
  pkgs = setuptools.find_packages(ROOT, include=find['include'], exclude=find.get('exclude', ()))
  assert 'jaxplan' in pkgs and 'jaxplan.eval' in pkgs
  assert not [p for p in pkgs if not p.startswith('jaxplan')], pkgs


def test_feature_defaults_are_the_default_configs_data_section():
  """convert.py uses FeatureConfig() when given none: it must equal configs/default.py."""
  data = default.get_config().data
  for f in dataclasses.fields(FeatureConfig):
    assert f.name in data, f.name
    assert getattr(FeatureConfig(), f.name) == data[f.name], f.name
  assert FeatureConfig.from_config(data) == FeatureConfig()
