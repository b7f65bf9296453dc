"""bench.common.code_version: the provenance key of cached runs and evaluations."""
import subprocess

from bench.common import code_version


def _git(root, *args):
  subprocess.run(['git', *args], cwd=root, check=True, capture_output=True)


def _commit(root, *args):
  _git(root, '-c', 'user.name=t', '-c', 'user.email=t@t', 'commit', '-q', *args)


def test_results_are_not_code_but_code_changes_are(tmp_path):
  (tmp_path / 'jaxplan').mkdir()
  (tmp_path / 'bench' / 'results').mkdir(parents=True)
  (tmp_path / 'jaxplan' / 'm.py').write_text('x = 1\n')
  (tmp_path / 'bench' / 'results' / 'r.md').write_text('old\n')
  _git(tmp_path, 'init', '-q')
  _git(tmp_path, 'add', '.')
  _commit(tmp_path, '-m', 'code')
  clean = code_version(str(tmp_path))
  assert len(clean) == 12 and '+dirty' not in clean
  # writing (and committing) a result changes nothing
  (tmp_path / 'bench' / 'results' / 'r.md').write_text('new\n')
  (tmp_path / 'bench' / 'results' / 'fig.png').write_bytes(b'\x89PNG')
  assert code_version(str(tmp_path)) == clean
  _git(tmp_path, 'add', '.')
  _commit(tmp_path, '-m', 'results')
  assert code_version(str(tmp_path)) == clean
  # an uncommitted code change is dirty, and a different change another dirty version
  (tmp_path / 'jaxplan' / 'm.py').write_text('x = 2\n')
  a = code_version(str(tmp_path))
  (tmp_path / 'jaxplan' / 'm.py').write_text('x = 3\n')
  b = code_version(str(tmp_path))
  assert a.startswith(clean + '+dirty-') and b.startswith(clean + '+dirty-') and a != b
  _commit(tmp_path, '-am', 'code 2')
  assert code_version(str(tmp_path)) not in (clean, a, b)
