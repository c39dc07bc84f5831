"""Issue 7: every fault injected in HIL, its documented response checked, its recovery
measured (skyline_sim/fault_suite.py; `python -m firmware_app faults --table` prints the same)."""

from __future__ import annotations

import pytest

from skyline_sim.fault_suite import CASES, markdown_table, run_suite
from skyline_sim.faults import FAULT_KINDS


@pytest.fixture(scope="module")
def results(tmp_path_factory):
    # two processes: each case is a seeded lockstep run of its own (fault_suite.run_suite)
    return {r.name: r for r in run_suite(work=tmp_path_factory.mktemp("faults"), workers=2)}


def test_every_fault_kind_has_a_case():
    kinds = {c.kind for c in CASES}
    assert set(FAULT_KINDS) <= kinds
    assert {"config_corrupt", "model_missing"} <= kinds


@pytest.mark.parametrize("name", [c.name for c in CASES])
def test_fault_response_and_recovery(results, name):
    r = results[name]
    assert not r.crashed, r.problems
    assert r.passed, r.problems
    if r.kind not in ("config_corrupt", "model_missing"):
        assert r.recovery_s is not None and r.recovery_s < 6.0
        assert r.max_err_deg is not None and r.max_err_deg < 10.0


def test_markdown_table_has_a_row_per_case(results):
    md = markdown_table(list(results.values()))
    assert md.count("\n") == len(CASES) + 2
    assert "FAIL" not in md
