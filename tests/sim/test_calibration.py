"""The calibration procedures in the HIL simulator, checked against what it injected."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from firmware_app.app import build_param_table
from firmware_app.estimation.geometry import quat_to_rotmat, roll_pitch_from_up
from firmware_app.flightlog import read_log
from skyline_sim.evaluate import _truth, cue_errors
from skyline_sim.hil import run_scenario
from skyline_sim.scenario import load_scenario
from tests.telemetry.test_mavlink_protocol import Peer, run

SEED = 4242  # the BNO055 emulator of this seed: accel offset -0.6, +2.4, +4.3 mg


def _imu_mean_error(log) -> tuple[float, float]:
    res = read_log(log)
    _, er, ep = cue_errors(res, "imu", _truth(res))
    return float(np.mean(er)), float(np.mean(ep))


def test_level_calibration_finds_the_injected_tilt_and_the_trim_removes_it(tmp_path):
    """`calibrate level` on the bench scenario: the trim equals the tilt the emulated
    accelerometer's offset gives the IMU's level on the level camera (to 0.01°), it is
    saved to the parameter file and logged; a stabilise run with that file has the IMU's
    mean level error gone, the same run without it shows the offset."""
    cfg = tmp_path / "gimbal.toml"
    cfg.touch()
    seen = {}

    def keep(tick, app, world):
        seen["world"] = world

    summ = run_scenario(
        load_scenario("calibration"),
        None,
        tmp_path / "cal.mcap",
        seed=SEED,
        config_path=str(cfg),
        procedure="level",
        on_tick=keep,
    )
    (res,) = summ.procedures
    assert res["ok"] and res["saved_to"] == str(cfg)
    assert summ.sim_s < 10.0  # the run ended with the procedure
    world = seen["world"]
    up = quat_to_rotmat(world.physics.truth().cam_quat).T @ np.array([0.0, 0.0, 1.0])
    expect = roll_pitch_from_up(9.80665 * up + world.bno.accel_offset)
    assert res["trim_x_rad"] == pytest.approx(expect[0], abs=math.radians(0.01))
    assert res["trim_y_rad"] == pytest.approx(expect[1], abs=math.radians(0.01))
    assert [m.data for m in read_log(tmp_path / "cal.mcap").topic("/calibration")][0]["ok"]

    table = build_param_table()
    table.load_toml(cfg)
    assert table.get("AHRS_TRIM_X") == pytest.approx(res["trim_x_rad"])
    means = {}
    for name, params in (("raw", None), ("trimmed", table)):
        log = tmp_path / f"{name}.mcap"
        run_scenario(load_scenario("gentle"), params, log, seed=SEED, duration_s=20.0,
                     camera=False)  # fmt: skip
        means[name] = _imu_mean_error(log)
    raw, trimmed = (np.degrees(means[k]) for k in ("raw", "trimmed"))
    print(f"IMU mean level error (roll, pitch deg): raw {raw}, trimmed {trimmed}")
    assert abs(raw[0]) > 0.1  # the offset's tilt on roll (2.4 mg: 0.14°)
    assert max(abs(trimmed[0]), abs(trimmed[1])) < 0.05


def test_level_calibration_refuses_a_moving_or_tilted_camera():
    from firmware_app.estimation.level_cal import LevelCalibration

    g = 9.80665
    tilted = LevelCalibration()
    a = g * np.array([-math.sin(math.radians(15)), 0.0, math.cos(math.radians(15))])
    res = None
    for k in range(400):
        res = res or tilted.add(k * 10_000_000, (0.0, 0.0, 0.0), a)
    assert res is not None and not res.ok and "put the camera level" in res.reason
    moving = LevelCalibration()
    res = None
    rng = np.random.default_rng(0)
    for k in range(2200):
        w = (0.0, 0.3 * math.sin(k * 0.05) + rng.normal(0, 0.05), 0.0)
        res = res or moving.add(k * 10_000_000, w, (0.0, 0.0, g))
    assert res is not None and not res.ok and "never still" in res.reason
    free_fall = LevelCalibration()
    res = None
    for k in range(400):
        res = res or free_fall.add(k * 10_000_000, (0.0, 0.0, 0.0), (0.0, 0.0, 2.0))
    assert res is not None and not res.ok and "not 1 g" in res.reason


def _statustexts(p: Peer) -> list[tuple[int, str]]:
    """STATUSTEXTs with their MAVLink 2 chunks (same id, chunk_seq order) joined."""
    out, chunks = [], {}
    for t, m in p.timed("STATUSTEXT"):
        if m.id == 0:
            out.append((t, m.text))
        else:
            chunks.setdefault(m.id, (t, []))[1].append(m.text)
    out += [(t, "".join(parts)) for t, parts in chunks.values()]
    return sorted(out)


def test_mavlink_level_calibration_reports_running_and_its_result(tmp_path):
    """MAV_CMD_PREFLIGHT_CALIBRATION param5 = 2 (QGroundControl's "level horizon"):
    ACCEPTED, CALIBRATION_RUNNING in the attitude status until it ends, a STATUSTEXT with
    the trim, the parameter saved; a second request, or the IMU calibration (param5 = 1),
    while it runs is TEMPORARILY_REJECTED and the simple accelerometer calibration
    (param5 = 4) is UNSUPPORTED."""
    cfg = tmp_path / "gimbal.toml"
    cfg.touch()
    p = Peer()

    def cmd(param5):
        def send(app, world):
            p.send(mavlink.MAVLink_command_long_message(
                1, 154, mavlink.MAV_CMD_PREFLIGHT_CALIBRATION, 0, 0, 0, 0, 0, param5, 0, 0
            ))  # fmt: skip

        return send

    p.at(1200, cmd(4))  # after the boot gyro calibration's hold
    p.at(1210, cmd(2))
    p.at(1230, cmd(2))
    p.at(1240, cmd(1))
    run(p, 12.0, scenario="calibration", config_path=str(cfg))
    acks = [
        (t, m.result) for t, m in p.timed("COMMAND_ACK")
        if m.command == mavlink.MAV_CMD_PREFLIGHT_CALIBRATION
    ]  # fmt: skip
    assert [r for _, r in acks] == [
        mavlink.MAV_RESULT_UNSUPPORTED,
        mavlink.MAV_RESULT_ACCEPTED,
        mavlink.MAV_RESULT_TEMPORARILY_REJECTED,
        mavlink.MAV_RESULT_TEMPORARILY_REJECTED,
    ]
    texts = [(t, x) for t, x in _statustexts(p) if "level calibration" in x]
    done = [t for t, x in texts if "trim roll" in x]
    assert len(done) == 1 and "saved to" in texts[-1][1]
    started = acks[1][0]
    cal = mavlink.GIMBAL_DEVICE_ERROR_FLAGS_CALIBRATION_RUNNING
    att = p.timed("GIMBAL_DEVICE_ATTITUDE_STATUS")
    during = [m.failure_flags & cal for t, m in att if started + 1e8 < t < done[0] - 1e8]
    after = [m.failure_flags & cal for t, m in att if t > done[0] + 2e8]
    assert during and all(during) and after and not any(after)
    assert "AHRS_TRIM_X" in cfg.read_text()


def test_calibrate_level_command_saves_the_trim_and_says_so(tmp_path, capsys):
    import json

    from skyline_gimbal.cli import main

    cfg = tmp_path / "new" / "gimbal.toml"
    cfg.parent.mkdir()
    rc = main(["calibrate", "level", "--board", "sim", "--params", str(cfg),
               "--seed", str(SEED), "--log", str(tmp_path / "cal.mcap")])  # fmt: skip
    assert rc == 0
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert res["ok"] and res["saved_to"] == str(cfg)
    table = build_param_table()
    table.load_toml(cfg)
    assert table.get("AHRS_TRIM_X") == pytest.approx(res["trim_x_rad"])


# A field rig with its accelerometer errors fixed: the zero-g offset before the BNO055's own
# calibration and what that calibration leaves (skyline_sim/realism.py), mg, chip axes.
RAW_MG, RESIDUAL_MG = (60.0, -45.0, 70.0), (20.0, -15.0, 10.0)


def _imu_bench(**realism):
    from dataclasses import replace

    from skyline_sim.realism import RealismConfig

    bench = load_scenario("calibration_imu")
    fixed = dict(bench.realism.overrides)  # the bench's motors off
    fixed.update(accel_offset_raw_mg=RAW_MG, accel_offset_mg=RESIDUAL_MG)
    fixed.update(imu_mount_deg=(0.0, 0.0, 0.0), **realism)
    return replace(bench, realism=RealismConfig("field", tuple(fixed.items())))


def test_imu_calibration_saves_the_chips_profile_and_removes_what_it_leaves(tmp_path):
    """`calibrate imu` on the six-position bench: the BNO055 emulator calibrates itself
    from the same positions (CALIB_STAT accelerometer 3); its profile is saved (BNO_*) and
    the host's fit finds the raw zero-g offset to 1 mg and a scale of 1 to 0.2 %. A run
    with the saved file has the chip compensating from boot (the profile written back) and
    the host's INS_ACCOFFS removing the residual: the accelerometer at rest reads g·up to
    1.5 mg; without the file it shows the raw offset."""
    cfg = tmp_path / "gimbal.toml"
    cfg.touch()
    seen = {}
    summ = run_scenario(_imu_bench(), None, tmp_path / "imu.mcap", seed=SEED,
                        config_path=str(cfg), procedure="imu",
                        on_tick=lambda tick, app, world: seen.update(world=world))  # fmt: skip
    (res,) = summ.procedures
    assert res["ok"] and res["saved_to"] == str(cfg), res
    assert res["chip_calib_stat"] & 0x0C == 0x0C  # the chip's accelerometer: calibrated
    raw = np.array(RAW_MG) * 1e-3 * 9.80665
    assert np.allclose(res["accel_offset_raw_m_s2"], raw, atol=1e-3 * 9.80665)
    assert np.allclose(res["accel_scale"], 1.0, atol=0.002)
    chip = seen["world"].bno
    assert np.allclose(chip.acc_est, raw - np.array(RESIDUAL_MG) * 1e-3 * 9.80665, atol=1e-6)
    assert [m.data for m in read_log(tmp_path / "imu.mcap").topic("/calibration")][0]["ok"]

    table = build_param_table()
    table.load_toml(cfg)
    assert table.get("BNO_CAL_SET") == 1 and table.get("BNO_ACC_RAD") == 1000
    level = load_scenario("calibration")
    from dataclasses import replace

    level = replace(level, realism=_imu_bench().realism, duration_s=4.0)
    errs = {}
    for name, params in (("raw", None), ("calibrated", table)):
        got = {}

        def keep(tick, app, world, got=got):
            if tick > 400 and app.status.imu_estimate is not None:
                got.setdefault("a", []).append(np.array(world.bno.regs[0x08:0x0E]))
                got["chip"] = world.bno
                got["ins"] = app.imu._acc_ofs

        run_scenario(level, params, None, seed=SEED, on_tick=keep)
        regs = np.array([np.frombuffer(bytes(r), "<i2") for r in got["a"]], float) / 100.0
        a = regs.mean(axis=0) - (0 if got["ins"] is None else got["ins"])
        errs[name] = (a - np.array([0.0, 0.0, 9.80665])) / 9.80665 * 1e3  # mg
        if name == "calibrated":  # the chip compensates with the restored profile
            assert np.allclose(got["chip"].acc_est, [table.get(f"BNO_ACC_OFS_{x}") / 100.0
                                                     for x in "XYZ"])  # fmt: skip
    print(f"accelerometer at rest, mg: raw {errs['raw']}, calibrated {errs['calibrated']}")
    assert np.allclose(errs["raw"], RAW_MG, atol=3.0)
    assert np.all(np.abs(errs["calibrated"]) < 1.5)


def test_six_position_fit_recovers_offset_and_scale_and_refuses_bad_data():
    from firmware_app.estimation.accel_cal import FACES, SixPositionCalibration, solve_six_position

    g = 9.80665
    b, s = np.array([0.3, -0.2, 0.5]), np.array([1.01, 0.99, 1.005])
    rng = np.random.default_rng(1)
    faces = {}
    for axis, sign in FACES:
        up = np.zeros(3)
        up[axis] = sign
        tilt = rng.normal(0, 0.08, 3)  # held by hand: up to ~10° off the axis
        d = up + tilt
        d /= np.linalg.norm(d)
        faces[(axis, sign)] = g * d / s + b
    res = solve_six_position(faces)
    assert res.ok and np.allclose(res.offset, b, atol=1e-6) and np.allclose(res.scale, s)
    broken = dict(faces)
    broken[(2, 1)] = faces[(2, 1)] * 1.4  # one position read 1.4 g
    assert not solve_six_position(broken).ok

    cal = SixPositionCalibration()  # positions found in the data, the chip's offset added
    off = np.array([0.1, 0.0, -0.1])
    cal.chip_offset = off
    t = 0
    # a position seen twice counts once; one whose window the chip's offset changed under
    # (the confirming read differs) is measured again
    for key, after in [((2, 1), off), ((2, 1), off), ((0, -1), off + 0.2), ((0, -1), None)]:
        for _ in range(300):
            t += 10_000_000
            cal.add(t, (0.0, 0.0, 0.0), faces[key] - cal.chip_offset)
        if after is not None:
            cal.confirm(after)
        for k in range(20):  # moved to the next position
            t += 10_000_000
            cal.add(t, (0.5 * (k % 2), 0.0, 0.0), (0.0, 0.0, 0.0))
    assert sorted(cal.faces) == [(2, 1)] and cal.pending is not None
    assert cal.confirm(cal.chip_offset) == (0, -1)
    assert np.allclose(cal.faces[(2, 1)], faces[(2, 1)])
    assert np.allclose(cal.faces[(0, -1)], faces[(0, -1)])
    cal.add(t + int(200e9), (0.0, 0.0, 0.0), (0.0, 0.0, g))
    assert cal.result is not None and not cal.result.ok and "upside down" in cal.result.reason


def test_calibrate_imu_command_saves_the_profile_and_the_offsets(tmp_path, capsys):
    import json

    from skyline_gimbal.cli import main

    cfg = tmp_path / "gimbal.toml"
    rc = main(["calibrate", "imu", "--board", "sim", "--params", str(cfg), "--seed", "7"])
    assert rc == 0
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert res["procedure"] == "imu" and res["ok"] and res["saved_to"] == str(cfg)
    table = build_param_table()
    table.load_toml(cfg)
    assert table.get("BNO_CAL_SET") == 1
    assert table.get("INS_ACCOFFS_X") == pytest.approx(res["accel_offset_m_s2"][0])
    assert (
        list(table.get(f"BNO_{f}") for f in ("ACC_OFS_X", "ACC_OFS_Y", "ACC_OFS_Z"))
        == (res["chip_profile"][:3])
    )


def test_mavlink_imu_calibration_runs_to_its_result(tmp_path):
    """MAV_CMD_PREFLIGHT_CALIBRATION param5 = 1 on the six-position bench: ACCEPTED, a
    STATUSTEXT per position taken, CALIBRATION_RUNNING until the result, the BNO055
    profile and the offsets saved."""
    cfg = tmp_path / "gimbal.toml"
    cfg.touch()
    p = Peer()
    p.at(400, lambda app, world: p.send(mavlink.MAVLink_command_long_message(
        1, 154, mavlink.MAV_CMD_PREFLIGHT_CALIBRATION, 0, 0, 0, 0, 0, 1, 0, 0)))  # fmt: skip
    run(p, 75.0, scenario="calibration_imu", config_path=str(cfg), seed=SEED)
    acks = [m.result for _, m in p.timed("COMMAND_ACK")
            if m.command == mavlink.MAV_CMD_PREFLIGHT_CALIBRATION]  # fmt: skip
    assert acks == [mavlink.MAV_RESULT_ACCEPTED]
    texts = [(t, x) for t, x in _statustexts(p) if "IMU calibration" in x]
    assert sum("positions; still to do" in x for _, x in texts) == 5
    done = [t for t, x in texts if "profile saved" in x]
    assert len(done) == 1 and "saved to" in texts[-1][1]
    cal = mavlink.GIMBAL_DEVICE_ERROR_FLAGS_CALIBRATION_RUNNING
    att = p.timed("GIMBAL_DEVICE_ATTITUDE_STATUS")
    during = [m.failure_flags & cal for t, m in att if 3e9 < t < done[0] - 1e8]
    after = [m.failure_flags & cal for t, m in att if t > done[0] + 2e8]
    assert during and all(during) and after and not any(after)
    table = build_param_table()
    table.load_toml(cfg)
    assert table.get("BNO_CAL_SET") == 1 and table.get("INS_ACCSCAL_Z") != 1.0
