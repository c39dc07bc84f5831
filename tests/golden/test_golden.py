"""The redesigned code reproduces the recorded log digests byte for byte (golden.py)."""

import json

import pytest

from tests.golden.golden import DIGESTS, RUNS, run_one


@pytest.mark.parametrize("name", sorted(RUNS))
def test_log_records_match_the_golden_digests(name, tmp_path):
    want = json.loads(DIGESTS.read_text())[name]
    got = run_one(name, tmp_path)
    changed = sorted(t for t in set(want) | set(got) if want.get(t) != got.get(t))
    assert not changed, f"{name}: records differ on {changed} (count:sha256)"
