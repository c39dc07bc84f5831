import json
import math
import subprocess
import sys

import pytest

from firmware_app.flightlog import read_log
from skyline_sim.evaluate import evaluate_log
from skyline_sim.hil import cli_run_command, run_scenario
from skyline_sim.scenario import ScenarioError, load_scenario, parse_scenario


def _records(path):
    """Every logged message except the wall-clock timing channel, as comparable tuples."""
    res = read_log(path)
    assert res.complete
    return [
        (m.topic, m.log_time_ns, json.dumps(m.data, sort_keys=True))
        for m in res.messages
        if m.topic != "/loop/stats"
    ]


def test_same_seed_same_log_records_other_seed_other_noise(tmp_path):
    sc = load_scenario("demo")
    a, b, c = tmp_path / "a.mcap", tmp_path / "b.mcap", tmp_path / "c.mcap"
    run_scenario(sc, log_path=a, duration_s=1.5)
    run_scenario(sc, log_path=b, duration_s=1.5)
    run_scenario(sc, log_path=c, duration_s=1.5, seed=sc.seed + 1)
    ra, rb, rc = _records(a), _records(b), _records(c)
    assert ra == rb
    imu = lambda r: [x for x in r if x[0] == "/imu"]  # noqa: E731
    assert len(imu(ra)) > 100 and imu(ra) != imu(rc)
    frames = [x for x in ra if x[0] == "/camera/image"]
    assert frames, "camera frames are logged"


def test_gentle_stabilize_keeps_the_camera_level(tmp_path):
    sc = load_scenario("gentle")
    log = tmp_path / "g.mcap"
    summ = run_scenario(sc, log_path=log, duration_s=15.0)
    rep = evaluate_log(log)
    s = rep["stabilization"]
    assert math.degrees(s["roll_rms_rad"]) <= 0.5 and math.degrees(s["pitch_rms_rad"]) <= 0.5, s
    assert rep["estimation"]["imu"]["failed"] is False
    assert summ.ticks == rep["loop"]["ticks"]


@pytest.mark.parametrize("profile, limit_deg", [("ideal", 1.0), ("field", 2.0)])
def test_the_demo_keeps_the_camera_level_through_its_first_turn(tmp_path, profile, limit_deg):
    """`make run`'s scenario, its first 20 s (the vehicle banks to about −17°): with the
    flight controller on the link the camera stays level to a degree on the ideal rig,
    where the plain Madgwick estimate is off by the bank. The demo as shipped flies the
    field rig after its documented calibration: 1.47° of roll over these 20 s at its seed
    (the propellers' vibration, aliased into the accelerometer, disturbs the start and
    the skyline's first reference is taken 4.6° off: docs/results/calibration.md)."""
    from dataclasses import replace

    sc = load_scenario("demo")
    assert sc.autopilot.enabled
    assert sc.realism.profile == "field" and sc.realism.calibrated  # as shipped
    if profile == "ideal":
        sc = replace(sc, realism=replace(sc.realism, profile="ideal", calibrated=False))
    log = tmp_path / "demo.mcap"
    run_scenario(sc, log_path=log, duration_s=20.0)
    rep = evaluate_log(log)
    s = rep["stabilization"]
    assert math.degrees(s["roll_rms_rad"]) <= limit_deg, s
    assert math.degrees(s["pitch_rms_rad"]) <= limit_deg, s
    assert math.degrees(rep["estimation"]["imu"]["roll_rmse_rad"]) > 4.0


def test_hold_mode_moves_the_camera_with_the_base(tmp_path):
    sc = load_scenario("roll_test01_hold")
    log = tmp_path / "r.mcap"
    run_scenario(sc, log_path=log, duration_s=10.0, camera=False)
    rep = evaluate_log(log)
    imu = rep["estimation"]["imu"]
    assert imu["roll_rmse_rad"] < 0.05 and not imu["failed"]
    # In hold the servos stay at neutral, so the camera follows the base (3 °/s ramp).
    truth = read_log(log).topic("/sim/truth")
    assert abs(truth[-1].data["cam_roll_rad"]) > math.radians(15)
    assert abs(truth[-1].data["joint_roll_rad"]) < math.radians(0.5)


def test_cli_run_and_evaluate_json(tmp_path):
    log, rep, png = tmp_path / "d.mcap", tmp_path / "d.json", tmp_path / "d.png"
    r = subprocess.run(
        cli_run_command(
            "demo",
            "--duration",
            "1.0",
            "--log",
            str(log),
            "--report",
            str(rep),
            "--plot",
            str(png),
        ),
        capture_output=True,
        text=True,
    )
    assert r.returncode == 0, r.stderr
    assert png.stat().st_size > 10_000
    # the sim's report says what its loop statistics include (the emulators' cost)
    assert json.loads(rep.read_text())["loop"]["timing"].startswith("lockstep simulation")
    r = subprocess.run(
        [sys.executable, "-m", "skyline_gimbal", "evaluate", str(log), "--json"],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert set(out) >= {"scenario", "duration_s", "estimation", "stabilization", "loop"}
    assert set(out["estimation"]["imu"]) >= {"roll_rmse_rad", "pitch_rmse_rad", "failed"}
    assert set(out["stabilization"]) == {"roll_rms_rad", "pitch_rms_rad", "max_rms_rad"}
    assert out["stabilization"]["max_rms_rad"] == max(
        out["stabilization"]["roll_rms_rad"], out["stabilization"]["pitch_rms_rad"]
    )
    assert out["loop"]["ticks"] > 0 and "overruns" in out["loop"]
    assert out["estimation"]["skyline"] is None  # no skyline reference in the first second


def test_cli_errors_are_one_line(tmp_path):
    r = subprocess.run(
        cli_run_command(str(tmp_path / "missing.toml")),
        capture_output=True,
        text=True,
    )
    assert r.returncode != 0 and "Traceback" not in r.stderr and r.stderr.count("\n") == 1
    r = subprocess.run(
        [sys.executable, "-m", "skyline_gimbal", "evaluate", str(tmp_path / "x.mcap")],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 1 and r.stderr.startswith("error:")
    r = subprocess.run(
        cli_run_command("gentle", "--duration", "-3", "--no-camera"),
        capture_output=True,
        text=True,
    )
    assert r.returncode == 2 and "--duration: must be > 0 s" in r.stderr, r.stderr


def test_a_run_shorter_than_the_boot_is_refused(tmp_path):
    """A duration that ends before the drivers have booted would run no tick (and once
    printed a negative simulated time, then failed in evaluate): it is a scenario error."""
    sc = load_scenario("gentle")
    with pytest.raises(ScenarioError, match="before the drivers have booted"):
        run_scenario(sc, log_path=tmp_path / "x.mcap", duration_s=0.005, camera=False)
    assert not (tmp_path / "x.mcap").exists()  # refused before any log is opened


def test_scenario_validation():
    with pytest.raises(ScenarioError, match="unknown section"):
        parse_scenario({"bogus": {}})
    with pytest.raises(ScenarioError, match="unknown key 'speed'"):
        parse_scenario({"vehicle": {"speed": 3}})
    with pytest.raises(ScenarioError, match="keyframe times must increase"):
        parse_scenario({"motion": {"keyframes": [[1, 0, 0, 0], [0, 0, 0, 0]]}})
    with pytest.raises(ScenarioError, match="rate_hz must divide 200"):
        parse_scenario({"camera": {"rate_hz": 30}})
    sc = parse_scenario(
        {
            "motion": {"keyframes": [[0, 0, 0, 0], [2, 10, -5, 0]]},
            "faults": [{"t_s": 1.0, "kind": "imu_silent", "duration_s": 0.5}],
        }
    )
    assert sc.faults[0].kind == "imu_silent" and sc.motion.keyframes[1] == (2.0, 10.0, -5.0, 0.0)


def test_pty_dynamixel_transport_in_hil(tmp_path):
    sc = load_scenario("gentle")
    log = tmp_path / "p.mcap"
    run_scenario(sc, log_path=log, duration_s=1.0, sim_bus="pty")
    loops = read_log(log).topic("/loop")
    assert sum(1 for m in loops if m.data["servo"]) > 0.9 * len(loops)


def test_uart_imu_in_hil(tmp_path):
    sc = load_scenario("gentle")
    log = tmp_path / "u.mcap"
    run_scenario(sc, log_path=log, duration_s=1.0, imu_bus="uart")
    assert len(read_log(log).topic("/imu")) >= 95


def test_unknown_fault_kind_is_refused():
    sc = parse_scenario({"faults": [{"t_s": 1.0, "kind": "gremlins"}]})
    with pytest.raises(ScenarioError, match="unknown fault kind 'gremlins'"):
        run_scenario(sc, duration_s=0.1, camera=False)


def test_imu_silent_fault_holds_the_servos_and_recovers(tmp_path):
    sc = parse_scenario(
        {
            "scenario": {"name": "f", "duration_s": 3.0, "seed": 1},
            "motion": {"profile": "sine", "axis": "roll", "rate_deg_s": 9.0, "amplitude_deg": 20.0},
            "camera": {"enabled": False},
            "faults": [{"t_s": 1.0, "kind": "imu_silent", "duration_s": 0.5}],
        }
    )
    log = tmp_path / "f.mcap"
    run_scenario(sc, log_path=log)
    res = read_log(log)
    ev = [m.data["event"] for m in res.topic("/sim/faults")]
    assert ev == ["start", "end"]
    loops = [m.data for m in res.topic("/loop")]
    during = [lr for lr in loops if 1.2e9 <= lr["t_ns"] <= 1.45e9]
    assert during and all(lr["health"] & 1 for lr in during)  # IMU flagged
    held = {round(lr["command"]["roll_rad"], 9) for lr in during}
    assert len(held) == 1  # estimator invalid → the servos hold their last position
    assert loops[-1]["health"] == 0  # recovered
    imu = [m for m in res.topic("/imu") if 1.0e9 < m.log_time_ns < 1.5e9]
    assert not imu


def test_coordinated_turn_puts_apparent_gravity_on_the_body_axis(sim_cache):
    """In a coordinated turn the accelerometer reads (almost) no lateral force: that is why
    an IMU-only level follows the bank (and why vision helps)."""
    import numpy as np

    from skyline_sim.physics import GimbalSim

    sc = parse_scenario(
        {
            "scenario": {"duration_s": 6.0},
            "vehicle": {"speed_m_s": 25.0, "turn_rate_deg_s": 8.0},
            "control": {"mode": "hold"},
            "camera": {"enabled": False},
        }
    )
    g = GimbalSim(sc, sim_cache)
    g.set_servo_targets(0.0, 0.0)
    g.step(5000)
    tr = g.truth()
    acc = tr.accel_m_s2
    assert abs(acc[1]) < 0.1 * np.linalg.norm(acc)  # no side force at the (held) camera
    bank = math.atan(25.0 * math.radians(8.0) / 9.80665)
    from firmware_app.estimation.geometry import quat_to_euler_zyx

    _, _, roll = quat_to_euler_zyx(tr.base_quat)
    assert roll == pytest.approx(-bank, abs=0.02)  # left turn: left side down (FLU roll < 0)
    assert np.linalg.norm(acc) == pytest.approx(9.80665 / math.cos(bank), rel=0.02)


def test_vision_runs_in_the_loop_and_a_missing_model_degrades_to_imu(tmp_path, monkeypatch):
    from firmware_app.estimation import segmenter

    if not segmenter.DEFAULT_MODEL.exists():
        pytest.skip("no shipped segmenter model")
    sc = load_scenario("roll_test01_hold")
    log = tmp_path / "v.mcap"
    summ = run_scenario(sc, log_path=log, duration_s=3.0)
    res = read_log(log)
    assert res.topic("/estimate/skyline") and res.topic("/estimate/fusion")
    assert "skyline reference captured" in summ.notes
    monkeypatch.setattr(segmenter, "DEFAULT_MODEL", tmp_path / "missing.onnx")
    log2 = tmp_path / "m.mcap"
    summ = run_scenario(sc, log_path=log2, duration_s=1.0)
    assert any(n.startswith("vision disabled: segmenter model not found") for n in summ.notes)
    assert not read_log(log2).topic("/estimate/fusion") and read_log(log2).topic("/estimate/imu")


def test_param_change_applies_at_a_tick_boundary_and_is_logged(tmp_path):
    from firmware_app.app import GimbalApp, build_param_table
    from firmware_app.flightlog import FlightLogWriter
    from skyline_sim.boards import SimBoardConfig, make_sim_board

    sc = load_scenario("gentle")
    board = make_sim_board(SimBoardConfig(scenario=sc, camera=False))
    table = build_param_table()
    log = FlightLogWriter(tmp_path / "p.mcap")
    app = GimbalApp(board, table, log)
    try:
        app.step(6)
        table.request_set("PF_N", 200, "test")
        table.request_set("CTL_SLEW", 1.0, "test")
        assert app.fusion.pf.params.n == 400 and app.controller.params.slew_rad_s == 4.0
        board.clock.set_ns(35_000_000)
        app.step(7)
        assert app.fusion.pf.params.n == 200 and app.controller.params.slew_rad_s == 1.0
    finally:
        app.close()
        board.close()
    ev = [m.data for m in read_log(tmp_path / "p.mcap").topic("/params/events")]
    assert [(e["name"], e["new"]) for e in ev] == [("PF_N", 200), ("CTL_SLEW", 1.0)]
