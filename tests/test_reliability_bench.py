"""The small version of bench/reliability.py: every bad-input case that trains nothing (shards,
planner inputs, converter, AV2, CLI values) must give the outcome the case states."""
from bench import reliability


def test_every_quick_reliability_case_is_as_intended():
  results = reliability.run_all(quick=True, progress=False)
  assert len(results) >= 20
  bad = [f'{r.item} {r.name}: {r.code}: {r.message}' for r in results if not r.ok]
  assert not bad, '\n'.join(bad)


def test_first_line_reports_tracebacks_and_argparse_errors():
  tb = 'Traceback (most recent call last):\n  File "x.py", line 1\nKeyError: 3\n'
  assert reliability.first_line(tb, '') == 'traceback (3 lines): KeyError: 3'
  usage = 'usage: x.py [-h]\nx.py: error: --seed must be >= 0\n'
  assert reliability.first_line(usage, '') == 'x.py: error: --seed must be >= 0'
  assert reliability.first_line('', 'done\n') == 'done'
  assert reliability.first_line('warning: step 3 damaged\nerror: none intact\n', '') == \
      'error: none intact'
  assert reliability.first_line('warning: step 3 damaged\n', 'resumed\n') == \
      'warning: step 3 damaged'
