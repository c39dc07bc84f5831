import json

import pytest

from firmware_app.app import build_param_table
from firmware_app.flightlog import FlightLogError, read_log
from firmware_app.runner import run_replay
from skyline_sim.evaluate import evaluate_log
from skyline_sim.hil import run_scenario
from skyline_sim.scenario import load_scenario


def test_replay_reproduces_the_imu_estimates_and_reacts_to_params(tmp_path):
    src = tmp_path / "src.mcap"
    run_scenario(load_scenario("gentle"), log_path=src, duration_s=3.0)
    same = tmp_path / "same.mcap"
    run_replay(build_param_table(), src, same)
    a = [m.data for m in read_log(src).topic("/estimate/imu")]
    b = [m.data for m in read_log(same).topic("/estimate/imu")]
    assert len(a) > 250 and a == b  # golden: the same samples and params give the same estimates
    t = build_param_table()
    t.set_now("AHRS_BETA", 0.5, "test")
    other = tmp_path / "other.mcap"
    run_replay(t, src, other)
    c = [m.data for m in read_log(other).topic("/estimate/imu")]
    assert c != a
    rep = evaluate_log(other)  # truth travels with the replay
    assert rep["estimation"]["imu"]["samples"] > 250
    json.dumps(rep)


def test_a_log_with_nothing_to_replay_is_an_error_not_an_empty_replay(tmp_path):
    src = tmp_path / "src.mcap"
    run_scenario(load_scenario("gentle"), log_path=src, duration_s=0.5, camera=False)
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(src.read_bytes()[:3000])  # only the header and params survive
    with pytest.raises(FlightLogError, match="no loop records to replay.*recovered"):
        run_replay(build_param_table(), cut, tmp_path / "out.mcap")
    assert not (tmp_path / "out.mcap").exists()
