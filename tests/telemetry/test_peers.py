"""The gimbal against real MAVLink peers on 127.0.0.1: pymavlink (as autopilot and GCS),
MAVProxy 1.8.75 in daemon mode, MAVSDK 4.1.0's Gimbal plugin. Each test starts the HIL
sim as a process in --realtime with a UDP link, drives it from the peer, stops it and
checks the flight log. These run in wall-clock time (about 20-30 s each)."""

from __future__ import annotations

import math
import os
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink

from firmware_app.flightlog import iter_records, read_log
from tests.telemetry.conftest import PEERS, gimbal_process, wait_for

COMP = 154


class PymavPeer:
    """pymavlink on a UDP socket, with a receive thread that keeps every message."""

    def __init__(self, url: str, sysid: int, compid: int):
        os.environ["MAVLINK20"] = "1"
        self.conn = mavutil.mavlink_connection(
            url, source_system=sysid, source_component=compid, dialect="common"
        )
        self.msgs: list[tuple[float, object]] = []
        self.lock = threading.Lock()
        self.stop = threading.Event()
        self.t = threading.Thread(target=self._rx, daemon=True)
        self.t.start()

    def _rx(self):
        while not self.stop.is_set():
            m = self.conn.recv_match(blocking=True, timeout=0.05)
            if m is not None and m.get_srcComponent() == COMP:
                with self.lock:
                    self.msgs.append((time.monotonic(), m))

    def of(self, kind: str, since: float = 0.0) -> list:
        with self.lock:
            return [m for t, m in self.msgs if m.get_type() == kind and t >= since]

    def timed(self, kind: str) -> list[tuple[float, object]]:
        with self.lock:
            return [(t, m) for t, m in self.msgs if m.get_type() == kind]

    def close(self):
        self.stop.set()
        self.t.join(2)
        self.conn.close()


def _steps_reached(log_path, targets_deg, within_s=2.0, tol_deg=2.0):
    """For each accepted command (sim time, from the log), the camera's true pitch
    (MAVLink sign) must be within tol of the target by `within_s` after it, and stay there
    until the next command. Returns the per-step settling times."""
    res = read_log(log_path)
    every = list(iter_records(res, "/telemetry/command"))
    cmds = [c for c in every if c["mode"] == "stabilize"]
    truth = list(iter_records(res, "/sim/truth"))
    tt = np.array([r["t_ns"] for r in truth]) * 1e-9
    pitch = -np.degrees([r["cam_pitch_rad"] for r in truth])
    got = [round(-math.degrees(c["pitch_rad"]), 3) for c in cmds]
    if targets_deg[0] == 0.0 and len(got) == len(targets_deg) - 1:
        targets_deg = targets_deg[1:]  # a first 0 deg is no change: nothing is logged
    assert got == pytest.approx(targets_deg, abs=0.01), got
    settle = []
    for i, c in enumerate(cmds):
        t0 = c["t_ns"] * 1e-9
        later = [d["t_ns"] for d in every if d["t_ns"] > c["t_ns"]]
        t1 = later[0] * 1e-9 if later else tt[-1]
        target = targets_deg[i]
        inside = np.abs(pitch - target) <= tol_deg
        after = (tt >= t0) & (tt < t1)
        first = np.argmax(inside & after)
        assert inside[first] and tt[first] - t0 <= within_s, (target, pitch[after][-1])
        hold = (tt >= t0 + within_s) & (tt < t1)
        assert np.all(inside[hold]), (target, pitch[hold].min(), pitch[hold].max())
        settle.append(tt[first] - t0)
    return settle


def test_pymavlink_autopilot_and_gcs(tmp_path, udp_port):
    """pymavlink as the autopilot (heartbeat, 286 and 284 at 20 Hz) and as a GCS:
    discovery, 283 with an ACK, the 285 rate in real time, the pitch steps of MAVSDK's
    gimbal_device_tester within our +-45 deg, RETRACT and NEUTRAL."""
    steps = [0.0, -30.0, -45.0, 20.0, 0.0]
    with gimbal_process(tmp_path, f"udpin:127.0.0.1:{udp_port}", 60, scenario="hover") as (
        proc,
        log,
    ):
        ap = PymavPeer(f"udpout:127.0.0.1:{udp_port}", 1, 1)
        state = {"pitch": None, "flags": 4 | 8, "run": True}

        def autopilot():
            k = 0
            while state["run"]:
                mav = ap.conn.mav
                if k % 20 == 0:
                    mav.heartbeat_send(
                        mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, 0, 0, 4
                    )
                mav.autopilot_state_for_gimbal_device_send(
                    1, COMP, k * 50_000, [1, 0, 0, 0], 0, 0, 0, 0, 0, 0, 0, 0, 0
                )
                if state["pitch"] is not None:
                    th = math.radians(state["pitch"])
                    q = [math.cos(th / 2), 0.0, math.sin(th / 2), 0.0]
                    mav.gimbal_device_set_attitude_send(1, COMP, state["flags"], q, *[math.nan] * 3)
                k += 1
                time.sleep(0.05)

        th = threading.Thread(target=autopilot, daemon=True)
        th.start()
        try:
            assert wait_for(lambda: ap.of("HEARTBEAT"), 30), "no heartbeat from the gimbal"
            hb = ap.of("HEARTBEAT")[-1]
            assert (hb.type, hb.autopilot) == (
                mavlink.MAV_TYPE_GIMBAL,
                mavlink.MAV_AUTOPILOT_INVALID,
            )
            # GCS role: request GIMBAL_DEVICE_INFORMATION.
            ap.conn.mav.command_long_send(1, COMP, 512, 0, 283, 0, 0, 0, 0, 0, 0)
            assert wait_for(lambda: ap.of("GIMBAL_DEVICE_INFORMATION"), 5)
            ack = [a for a in ap.of("COMMAND_ACK") if a.command == 512]
            assert ack and ack[0].result == mavlink.MAV_RESULT_ACCEPTED
            # 285 rate over 3 s of wall clock.
            t0 = time.monotonic()
            time.sleep(3.0)
            n285 = len(ap.of("GIMBAL_DEVICE_ATTITUDE_STATUS", since=t0))
            rate = n285 / (time.monotonic() - t0)
            assert rate >= 10.0, rate
            for target in steps:
                state["pitch"] = target
                time.sleep(3.0)
            state["flags"] = mavlink.GIMBAL_DEVICE_FLAGS_RETRACT
            time.sleep(2.5)
            retract = ap.of("GIMBAL_DEVICE_ATTITUDE_STATUS")[-1]
            state["flags"] = mavlink.GIMBAL_DEVICE_FLAGS_NEUTRAL
            time.sleep(2.5)
            neutral = ap.of("GIMBAL_DEVICE_ATTITUDE_STATUS")[-1]
        finally:
            state["run"] = False
            th.join(2)
            ap.close()
    assert proc.returncode == 0, (tmp_path / "gimbal.stderr").read_text()
    print(f"285 rate {rate:.1f} Hz in --realtime")
    assert retract.flags & mavlink.GIMBAL_DEVICE_FLAGS_RETRACT
    assert neutral.flags & mavlink.GIMBAL_DEVICE_FLAGS_NEUTRAL
    settle = _steps_reached(log, steps)
    print("settling times (s):", [round(s, 2) for s in settle])
    res = read_log(log)
    cmds = list(iter_records(res, "/telemetry/command"))
    assert [c["mode"] for c in cmds][-2:] == ["retract", "neutral"]
    truth = list(iter_records(res, "/sim/truth"))
    t_retract = next(c["t_ns"] for c in cmds if c["mode"] == "retract")
    t_neutral = next(c["t_ns"] for c in cmds if c["mode"] == "neutral")
    jp_r = [r["joint_pitch_rad"] for r in truth if t_retract + 1.5e9 < r["t_ns"] < t_neutral]
    jp_n = [r["joint_pitch_rad"] for r in truth if r["t_ns"] > t_neutral + 1.5e9]
    assert np.allclose(np.degrees(jp_r), 45.0, atol=1.0)
    assert np.allclose(np.degrees(jp_n), 0.0, atol=1.0)


def _mavproxy(tmp_path, port: int):
    cmdf = tmp_path / "mavproxy.cmds"
    cmdf.write_text("")
    env = dict(os.environ, SG_CMD_FILE=str(cmdf), PYTHONPATH=str(PEERS))
    exe = os.path.join(os.path.dirname(sys.executable), "mavproxy.py")
    proc = subprocess.Popen(
        [
            sys.executable,
            exe,
            f"--master=udpin:127.0.0.1:{port}",
            "--daemon",
            "--default-modules=param,gimbal",
            "--target-system=1",
            "--target-component=154",
            "--state-basedir",
            str(tmp_path / "mavproxy"),
            "--aircraft",
            "gimbal",
            "--cmd",
            "module load sg_cmdpipe",
        ],
        cwd=tmp_path,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    out: list[str] = []

    def reader():
        for line in proc.stdout:
            out.append(line.rstrip())

    threading.Thread(target=reader, daemon=True).start()
    return proc, cmdf, out


def test_mavproxy_daemon_params_and_gimbal(tmp_path, udp_port):
    """MAVProxy --daemon --default-modules=param,gimbal: `param fetch` from component 154
    returns every declared parameter, `param set` changes the running loop, `gimbal angle`
    moves the camera."""
    from firmware_app.app import build_param_table

    names = set(build_param_table().names())
    with gimbal_process(tmp_path, f"udpout:127.0.0.1:{udp_port}", 60, scenario="hover") as (
        gproc,
        log,
    ):
        mp, cmdf, out = _mavproxy(tmp_path, udp_port)

        def say(cmd):
            with open(cmdf, "a") as f:
                f.write(cmd + "\n")

        try:
            assert wait_for(lambda: any("Detected vehicle 1:154" in x for x in out), 40), out
            assert wait_for(lambda: any("Loaded module sg_cmdpipe" in x for x in out), 10)
            say("param fetch")
            assert wait_for(
                lambda: any(f"Received {len(names)} parameters" in x for x in out), 20
            ), out
            say("param set CTL_RLL_P 0.7")
            say("param set MNT_PIT_MAX 99")  # out of range: refused by the gimbal
            say("gimbal angle 0 -25 0")
            assert wait_for(lambda: any("DO_MOUNT_CONTROL: ACCEPTED" in x for x in out), 10), out
            time.sleep(3.0)
            say("param fetch CTL_RLL_P")
            assert wait_for(lambda: any("CTL_RLL_P" in x and "0.7" in x for x in out), 10), out
        finally:
            mp.terminate()
            try:
                mp.wait(10)
            except subprocess.TimeoutExpired:
                mp.kill()
    parm = list((tmp_path / "mavproxy").rglob("mav_1_154.parm"))
    assert parm, "MAVProxy saved no parameter file for 1:154"
    fetched = {line.split()[0] for line in parm[0].read_text().splitlines() if line.strip()}
    assert fetched == names
    res = read_log(log)
    ev = [e for e in iter_records(res, "/params/events") if e["source"] == "mavlink"]
    assert [(e["name"], e["new"]) for e in ev] == [("CTL_RLL_P", 0.7)]
    texts = [t["text"] for t in iter_records(res, "/status/text")]
    cmds = list(iter_records(res, "/telemetry/command"))
    assert cmds and cmds[-1]["pitch_rad"] == pytest.approx(math.radians(25))
    truth = list(iter_records(res, "/sim/truth"))
    late = [r["cam_pitch_rad"] for r in truth if r["t_ns"] > cmds[-1]["t_ns"] + 2e9]
    assert late and np.allclose(np.degrees(late), 25.0, atol=2.0)
    print("MAVProxy:", [x for x in out if "param" in x.lower() or "ACK" in x][-6:], texts[-3:])


def test_mavsdk_gimbal_plugin(tmp_path, udp_port):
    """MAVSDK 4.1.0 (ctypes, bundled library): the Gimbal plugin lists our gimbal,
    take_control then set_angles moves it, and the attitude it reports matches the log."""
    from mavsdk import ComponentType, Configuration, Mavsdk
    from mavsdk.plugins.gimbal import ControlMode, Gimbal, GimbalMode, SendMode

    with gimbal_process(tmp_path, f"udpout:127.0.0.1:{udp_port}", 60, scenario="hover") as (
        proc,
        log,
    ):
        sdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
        try:
            sdk.add_any_connection(f"udpin://127.0.0.1:{udp_port}")
            assert wait_for(lambda: sdk.get_systems(), 40, 0.2), "MAVSDK saw no system"
            system = sdk.get_systems()[0]
            gimbal = Gimbal(system)
            gl = wait_for(lambda: gimbal.gimbal_list().gimbals, 15, 0.2)
            assert gl, "MAVSDK's Gimbal plugin listed no gimbal"
            item = gl[0]
            assert item.gimbal_manager_component_id == COMP and item.gimbal_device_id == COMP
            assert item.vendor_name == "skyline-gimbal"
            gimbal.take_control(item.gimbal_id, ControlMode.PRIMARY)
            gimbal.set_angles(item.gimbal_id, 0.0, -30.0, 0.0, GimbalMode.YAW_FOLLOW, SendMode.ONCE)
            time.sleep(3.0)
            att = gimbal.get_attitude(item.gimbal_id)
            status = gimbal.get_control_status(item.gimbal_id)
            t_att = att.timestamp_us
        finally:
            sdk.destroy()
    assert status.control_mode == ControlMode.PRIMARY
    assert att.euler_angle_forward.pitch_deg == pytest.approx(-30.0, abs=2.0)
    # The attitude MAVSDK reports is the estimate we logged at that time_boot_ms.
    res = read_log(log)
    est = list(iter_records(res, "/estimate/imu"))
    t = np.array([e["t_ns"] for e in est])
    # time_boot_ms counts from the first telemetry tick; match the nearest estimate.
    first_tel = min(m.log_time_ns for m in res.messages if m.topic == "/loop")
    k = int(np.argmin(np.abs(t - (first_tel + t_att * 1000))))
    logged_pitch = -math.degrees(est[k]["pitch_rad"])
    assert att.euler_angle_forward.pitch_deg == pytest.approx(logged_pitch, abs=0.3)
    assert att.euler_angle_forward.roll_deg == pytest.approx(
        math.degrees(est[k]["roll_rad"]), abs=0.3
    )
