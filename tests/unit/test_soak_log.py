"""bench/soak.py's figures from its flight log: the vision results' age and the fused
estimate's gaps (the two that showed the emulated camera falling seconds behind)."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

from firmware_app.flightlog import FlightLogWriter
from firmware_app.records import AttitudeEstimate

BENCH = Path(__file__).resolve().parents[2] / "bench"


@pytest.fixture
def soak():
    sys.path.insert(0, str(BENCH))
    try:
        import soak as mod

        yield mod
    finally:
        sys.path.remove(str(BENCH))


def test_log_figures_give_the_results_age_and_the_fusion_gaps(tmp_path, soak):
    p = tmp_path / "s.mcap"
    ms = 1_000_000
    with FlightLogWriter(p) as w:
        for k in range(100):  # a result every 100 ms, taken 150 ms after its frame...
            t = 1_000 * ms + k * 100 * ms
            age = 150 * ms if k < 60 else 2_000 * ms  # ...then 2 s after it
            w.write_json("/vision/line", "VisionLine", {"t_ns": t - age}, t)
        w.write_json("/vision/line", "VisionLine", {"t_ns": 0}, 12_000 * ms)  # a torn stamp
        for k in range(200):  # the fused estimate at 20 Hz, but not from 3 s to 4.2 s
            t = k * 50 * ms
            if not 3_000 * ms < t < 4_200 * ms:
                w.write("/estimate/fusion", AttitudeEstimate(t, "fusion", 0.0, 0.0))
    f = soak.log_figures(str(p))
    assert f["results"] == 100 and f["frames_stamped_0"] == 1
    assert f["age_s"]["p50"] == pytest.approx(0.15) and f["age_s"]["max"] == pytest.approx(2.0)
    assert f["fusion_gaps_s"] == [1.2]
