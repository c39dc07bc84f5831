"""The gimbal's MAVLink endpoint in lockstep with the HIL sim: a pymavlink peer on an
in-memory link, so every exchange is deterministic. (The same endpoint against real peers
over UDP is in test_peers.py.)"""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
import tomllib
from pymavlink.dialects.v20 import common as mavlink

from firmware_app.app import build_param_table
from firmware_app.estimation.geometry import quat_to_euler_zyx
from firmware_app.flightlog import iter_records, read_log
from firmware_app.telemetry.links import LinkError, MemoryTransport, open_link
from firmware_app.telemetry.mavlink_gimbal import (
    COMP_ID,
    legacy_286_crc_extra,
    signing_key_from_config,
)
from skyline_sim.hil import run_scenario
from skyline_sim.scenario import load_scenario

KEY = signing_key_from_config("skyline test key")


class Peer:
    """A pymavlink endpoint on the far side of a memory link, driven once per tick."""

    def __init__(self, sysid=255, compid=190, key: bytes | None = None):
        self.gimbal_end, self.end = MemoryTransport.pair()
        self.mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self.mav.robust_parsing = True
        if key is not None:
            self.mav.signing.secret_key = key
            self.mav.signing.sign_outgoing = True
            self.mav.signing.timestamp = 1
        self.got: list[tuple[int, object]] = []
        self.script: dict[int, list] = {}
        self.every: list = []

    def send(self, msg) -> None:
        self.end.write(msg.pack(self.mav))
        self.mav.seq = (self.mav.seq + 1) % 256

    def at(self, tick: int, fn) -> None:
        self.script.setdefault(tick, []).append(fn)

    def on_tick(self, tick, app, world) -> None:
        data = self.end.read(1 << 20)
        for m in self.mav.parse_buffer(data) or [] if data else []:
            self.got.append((world.t_ns, m))
        for fn in self.every:
            fn(tick, app, world)
        for fn in self.script.pop(tick, []):
            fn(app, world)

    def of(self, kind: str) -> list:
        return [m for _, m in self.got if m.get_type() == kind]

    def timed(self, kind: str) -> list[tuple[int, object]]:
        return [(t, m) for t, m in self.got if m.get_type() == kind]


def run(peer: Peer, duration_s: float, tmp_path=None, scenario="gentle", params=None, **kw):
    log = tmp_path / "run.mcap" if tmp_path is not None else None
    summ = run_scenario(
        load_scenario(scenario),
        params,
        log,
        duration_s=duration_s,
        camera=False,
        mavlink=peer.gimbal_end,
        on_tick=peer.on_tick,
        **kw,
    )
    return summ, log


def test_discovery_information_and_rates():
    p = Peer()
    p.at(
        300,
        lambda app, w: p.send(p.mav.command_long_encode(1, COMP_ID, 512, 0, 283, 0, 0, 0, 0, 0, 0)),
    )
    p.at(
        310,
        lambda app, w: p.send(p.mav.command_long_encode(1, COMP_ID, 512, 0, 280, 0, 0, 0, 0, 0, 0)),
    )
    p.at(
        320,
        lambda app, w: p.send(
            p.mav.command_long_encode(1, COMP_ID, 512, 0, 9999, 0, 0, 0, 0, 0, 0)
        ),
    )
    run(p, 5.0)
    hb = p.of("HEARTBEAT")
    assert 4 <= len(hb) <= 6  # 1 Hz
    assert hb[-1].type == mavlink.MAV_TYPE_GIMBAL
    assert hb[-1].autopilot == mavlink.MAV_AUTOPILOT_INVALID
    assert hb[-1].system_status == mavlink.MAV_STATE_ACTIVE
    assert hb[-1].get_srcComponent() == COMP_ID == 154
    acks = p.of("COMMAND_ACK")
    assert [(a.command, a.result) for a in acks] == [
        (512, mavlink.MAV_RESULT_ACCEPTED),
        (512, mavlink.MAV_RESULT_ACCEPTED),
        (512, mavlink.MAV_RESULT_UNSUPPORTED),
    ]
    assert acks[0].target_system == 255 and acks[0].target_component == 190
    info = p.of("GIMBAL_DEVICE_INFORMATION")
    assert len(info) == 1
    i = info[0]
    assert i.vendor_name == "skyline-gimbal" and i.model_name and i.firmware_version
    want = (
        mavlink.GIMBAL_DEVICE_CAP_FLAGS_HAS_ROLL_AXIS
        | mavlink.GIMBAL_DEVICE_CAP_FLAGS_HAS_ROLL_LOCK
        | mavlink.GIMBAL_DEVICE_CAP_FLAGS_HAS_PITCH_AXIS
        | mavlink.GIMBAL_DEVICE_CAP_FLAGS_HAS_PITCH_LOCK
    )
    assert i.cap_flags & want == want and i.cap_flags2 & want == want
    assert not i.cap_flags & mavlink.GIMBAL_DEVICE_CAP_FLAGS_HAS_YAW_AXIS
    assert i.pitch_min == pytest.approx(-math.radians(45)) and i.roll_max == pytest.approx(
        math.radians(45)
    )
    mgr = p.of("GIMBAL_MANAGER_INFORMATION")
    assert len(mgr) == 1 and mgr[0].gimbal_device_id == COMP_ID
    # The ACK precedes the message it announces.
    types = [m.get_type() for _, m in p.got]
    assert types.index("COMMAND_ACK") < types.index("GIMBAL_DEVICE_INFORMATION")
    # Attitude status at 20 Hz of sim time, yaw in the vehicle frame, the estimate.
    st = p.timed("GIMBAL_DEVICE_ATTITUDE_STATUS")
    t = np.array([x[0] for x in st]) * 1e-9
    assert 19.0 <= (len(t) - 1) / (t[-1] - t[0]) <= 21.0
    last = st[-1][1]
    assert last.flags & mavlink.GIMBAL_DEVICE_FLAGS_YAW_IN_VEHICLE_FRAME
    assert last.flags & mavlink.GIMBAL_DEVICE_FLAGS_PITCH_LOCK  # stabilising
    assert abs(np.linalg.norm(last.q) - 1.0) < 1e-5 and last.failure_flags == 0
    assert len(p.of("GIMBAL_MANAGER_STATUS")) >= 20  # 5 Hz


def test_set_attitude_steps_retract_neutral_and_frames(tmp_path):
    """284 with ROLL_LOCK|PITCH_LOCK from a pymavlink 'autopilot' that also streams 286:
    pitch steps in MAVLink's sign (+ up) reach the camera in the sim's truth."""
    p = Peer(sysid=1, compid=1)
    steps = [(1.0, -30.0), (4.0, 20.0), (7.0, 0.0)]
    state = {"pitch": 0.0, "flags": 4 | 8}

    def stream(tick, app, world):
        if tick % 10 == 0:  # 20 Hz, as PX4's output_mavlink does
            th = math.radians(state["pitch"])
            q = [math.cos(th / 2), 0.0, math.sin(th / 2), 0.0]
            p.send(
                p.mav.gimbal_device_set_attitude_encode(
                    1, COMP_ID, state["flags"], q, *[math.nan] * 3
                )
            )
            p.send(
                p.mav.autopilot_state_for_gimbal_device_encode(
                    1, COMP_ID, world.t_ns // 1000, [1, 0, 0, 0], 0, 0, 0, 0, 0, 0, 0, 0, 0
                )
            )
        if tick % 200 == 0:
            p.send(p.mav.heartbeat_encode(2, 12, 0, 0, 4))  # quadrotor, PX4

    p.every.append(stream)
    for t, pitch in steps:
        p.at(int(t * 200), lambda app, w, pitch=pitch: state.update(pitch=pitch))
    p.at(int(10.0 * 200), lambda app, w: state.update(flags=mavlink.GIMBAL_DEVICE_FLAGS_RETRACT))
    p.at(int(12.0 * 200), lambda app, w: state.update(flags=mavlink.GIMBAL_DEVICE_FLAGS_NEUTRAL))
    summ, log = run(p, 14.0, tmp_path)
    res = read_log(log)
    truth = list(iter_records(res, "/sim/truth"))
    tt = np.array([r["t_ns"] for r in truth]) * 1e-9
    cam_pitch = -np.degrees([r["cam_pitch_rad"] for r in truth])  # FLU → MAVLink sign
    jp = np.degrees([r["joint_pitch_rad"] for r in truth])
    jr = np.degrees([r["joint_roll_rad"] for r in truth])
    for (t0, target), t1 in zip(steps, [s[0] for s in steps[1:]] + [10.0]):
        win = (tt > t0 + 2.0) & (tt < t1)
        assert np.all(np.abs(cam_pitch[win] - target) < 2.0), (target, cam_pitch[win].min())
    retract = (tt > 11.5) & (tt < 12.0)
    assert np.allclose(jp[retract], 45.0, atol=1.0)
    neutral = tt > 13.5
    assert np.allclose(jp[neutral], 0.0, atol=1.0) and np.allclose(jr[neutral], 0.0, atol=1.0)
    # Vehicle state arrived and was used; the autopilot's sysid (1) was kept; flags follow.
    cmds = list(iter_records(res, "/telemetry/command"))
    assert [c["mode"] for c in cmds][-2:] == ["retract", "neutral"]
    st = p.of("GIMBAL_DEVICE_ATTITUDE_STATUS")
    assert st[-1].flags & mavlink.GIMBAL_DEVICE_FLAGS_NEUTRAL
    # Reported attitude (MAVLink convention) follows the truth within a degree at t≈9 s.
    mid = [m for t, m in p.timed("GIMBAL_DEVICE_ATTITUDE_STATUS") if 8.5e9 < t < 9.5e9]
    q = np.array(mid[-1].q)
    pitch_rep = math.degrees(math.asin(2 * (q[0] * q[2] - q[3] * q[1])))
    assert abs(pitch_rep - 0.0) < 1.0


def test_sysid_adoption_and_mount_control_and_rates():
    p = Peer(sysid=7, compid=1)
    p.at(100, lambda app, w: p.send(p.mav.heartbeat_encode(1, 3, 0, 0, 4)))  # ArduPilot plane
    # DO_MOUNT_CONTROL pitch -20 deg (earth frame), as MAVProxy's `gimbal angle` sends it.
    p.at(
        300,
        lambda app, w: p.send(p.mav.command_long_encode(7, COMP_ID, 205, 0, -20, 0, 0, 0, 0, 0, 2)),
    )
    seen = {}
    p.at(800, lambda app, w: seen.update(sp=app.setpoint))
    # Rate control: NaN quaternion, pitch rate +10 deg/s (up) for 1 s then silence.
    for k in range(20):
        p.at(
            1000 + 10 * k,
            lambda app, w: p.send(
                p.mav.gimbal_device_set_attitude_encode(
                    7, COMP_ID, 4 | 8, [math.nan] * 4, 0, math.radians(10), math.nan
                )
            ),
        )
    p.at(1600, lambda app, w: seen.update(after_rate=app.setpoint))
    # ATTITUDE from the autopilot is the vehicle attitude when no 286 arrives.
    p.at(1700, lambda app, w: p.send(p.mav.attitude_encode(0, 0.1, -0.05, 1.0, 0, 0, 0)))
    p.at(1710, lambda app, w: seen.update(vehicle=app.mavlink.vehicle))
    p.at(1800, lambda app, w: seen.update(later=app.setpoint))
    run(p, 9.5)
    hb = p.of("HEARTBEAT")
    assert hb[0].get_srcSystem() == 1 and hb[-1].get_srcSystem() == 7
    assert any("sysid 1 -> 7" in s.text for s in p.of("STATUSTEXT"))
    assert seen["sp"] == pytest.approx((0.0, math.radians(20)))  # FLU: + is down
    # 10 deg/s upward from 20 deg down while the stream lasts (0.95 s) and until it is
    # stale (MAV_CMD_TIMEOUT), then it stops where it is.
    moved = 10.0 * (0.95 + build_param_table().get("MAV_CMD_TIMEOUT"))
    assert math.degrees(seen["after_rate"][1]) == pytest.approx(20.0 - moved, abs=0.5)
    assert seen["later"] == seen["after_rate"]
    v = seen["vehicle"]
    assert v.source == "ATTITUDE"
    yaw, pitch, roll = quat_to_euler_zyx(v.q_ned)
    assert (roll, pitch, yaw) == pytest.approx((0.1, -0.05, 1.0))


def test_param_protocol_and_save(tmp_path):
    cfg = tmp_path / "gimbal.toml"
    cfg.write_text('[mavlink]\nurl = "udpout:127.0.0.1:14550"\n\n[CTL]\nRLL_P = 0.5\n')
    table = build_param_table()
    table.load_toml(cfg)
    p = Peer()
    n = len(table)
    p.at(100, lambda app, w: p.send(p.mav.param_request_list_encode(1, COMP_ID)))
    p.at(400, lambda app, w: p.send(p.mav.param_set_encode(1, COMP_ID, b"CTL_RLL_P", 0.8, 9)))
    p.at(420, lambda app, w: p.send(p.mav.param_set_encode(1, COMP_ID, b"CTL_RLL_P", 99.0, 9)))
    p.at(440, lambda app, w: p.send(p.mav.param_set_encode(1, COMP_ID, b"NO_SUCH_PARAM", 1.0, 9)))
    p.at(460, lambda app, w: p.send(p.mav.param_set_encode(1, COMP_ID, b"PF_N", 300.0, 9)))
    p.at(480, lambda app, w: p.send(p.mav.param_set_encode(1, COMP_ID, b"PF_N", 300.5, 6)))
    p.at(500, lambda app, w: p.send(p.mav.param_set_encode(1, COMP_ID, b"MAV_ATT_RATE", 10, 6)))
    p.at(520, lambda app, w: p.send(p.mav.param_request_read_encode(1, COMP_ID, b"PF_N", -1)))
    p.at(
        540,
        lambda app, w: p.send(p.mav.command_long_encode(1, COMP_ID, 245, 0, 1, 0, 0, 0, 0, 0, 0)),
    )
    seen = {}
    p.at(410, lambda app, w: seen.update(p410=app.params.get("CTL_RLL_P")))
    p.at(600, lambda app, w: seen.update(p600=app.controller.params.roll_pid.kp))
    summ, log = run(p, 6.0, tmp_path, params=table, config_path=str(cfg))
    values = p.of("PARAM_VALUE")
    listed = {v.param_index: v for v in values[:n]}
    assert sorted(listed) == list(range(n)) and all(v.param_count == n for v in values)
    assert {v.param_id for v in listed.values()} == set(table.names())
    for v in listed.values():  # stable indices: the table's order
        assert table.name_at(v.param_index) == v.param_id
    echoes = [v for v in values[n:] if v.param_id == "CTL_RLL_P"]
    assert [round(v.param_value, 3) for v in echoes] == [0.8, 0.8]  # set, then rejected 99
    assert seen["p600"] == pytest.approx(0.8)  # applied to the running controller
    texts = [s.text for s in p.of("STATUSTEXT")]
    assert any("out of range" in t for t in texts)
    assert any("unknown parameter NO_SUCH_PARAM" in t for t in texts)
    assert any("wrong type" in t for t in texts)  # PF_N is INT32, sent as REAL32
    pf = [v for v in values[n:] if v.param_id == "PF_N"]
    assert [v.param_value for v in pf] == [400, 400, 400]  # both rejected, then read
    assert p.of("COMMAND_ACK")[-1].result == mavlink.MAV_RESULT_ACCEPTED
    saved = tomllib.loads(cfg.read_text())
    assert saved["CTL_RLL_P"] == pytest.approx(0.8) and saved["MAV_ATT_RATE"] == 10
    assert saved["mavlink"]["url"] == "udpout:127.0.0.1:14550"  # settings kept
    ev = [e for e in iter_records(read_log(log), "/params/events") if e["source"] == "mavlink"]
    assert [(e["name"], e["new"]) for e in ev] == [("CTL_RLL_P", 0.8), ("MAV_ATT_RATE", 10)]
    st = p.timed("GIMBAL_DEVICE_ATTITUDE_STATUS")
    late = np.array([t for t, _ in st if t > 3.0e9]) * 1e-9
    assert 9.5 <= (len(late) - 1) / (late[-1] - late[0]) <= 10.5


def test_legacy_286_crc_extra_is_accepted():
    """AUTOPILOT_STATE_FOR_GIMBAL_DEVICE from a pre-2020 dialect (no estimator_status or
    landed_state in the base fields, another CRC-extra) is decoded, not dropped."""
    import struct

    from pymavlink.generator.mavcrc import x25crc

    # Our mavgen-style CRC-extra computation gives today's value for today's layout.
    from firmware_app.telemetry.mavlink_gimbal import _crc_extra

    today = [
        ("uint64_t", "time_boot_us", 0),
        ("float", "q", 4),
        ("uint32_t", "q_estimated_delay_us", 0),
        ("float", "vx", 0),
        ("float", "vy", 0),
        ("float", "vz", 0),
        ("uint32_t", "v_estimated_delay_us", 0),
        ("float", "feed_forward_angular_velocity_z", 0),
        ("uint16_t", "estimator_status", 0),
        ("uint8_t", "target_system", 0),
        ("uint8_t", "target_component", 0),
        ("uint8_t", "landed_state", 0),
    ]
    assert _crc_extra("AUTOPILOT_STATE_FOR_GIMBAL_DEVICE", today) == 210
    legacy = legacy_286_crc_extra()
    assert legacy != 210
    th = math.radians(10)
    payload = struct.pack(
        "<Q4fIfffIfBB", 5, math.cos(th / 2), math.sin(th / 2), 0, 0, 0, 0, 0, 0, 0, 0, 1, COMP_ID
    )
    hdr = struct.pack("<BBBBBBBHB", 0xFD, len(payload), 0, 0, 0, 1, 1, 286 & 0xFFFF, 0)
    crc = x25crc(hdr[1:] + payload)
    crc.accumulate([legacy])
    frame = hdr + payload + struct.pack("<H", crc.crc)
    p = Peer(sysid=1, compid=1)
    got = {}
    p.at(100, lambda app, w: p.end.write(frame))
    p.at(120, lambda app, w: got.update(v=app.mavlink.vehicle, c=app.mavlink.counters))
    run(p, 1.0)
    assert got["c"].rx_legacy_286 == 1 and got["c"].rx_bad_crc == 0
    yaw, pitch, roll = quat_to_euler_zyx(got["v"].q_ned)
    assert math.degrees(roll) == pytest.approx(10.0, abs=1e-3)


def test_signing_rejects_unsigned_commands_and_signs_telemetry():
    bad = Peer()  # no key
    good = Peer(key=KEY)
    # The same gimbal end for both would need a hub; run them one after the other.
    for peer in (bad, good):
        peer.at(
            300,
            lambda app, w, peer=peer: peer.send(
                peer.mav.command_long_encode(1, COMP_ID, 205, 0, -20, 0, 0, 0, 0, 0, 2)
            ),
        )
        got = {}
        peer.at(400, lambda app, w, got=got: got.update(sp=app.setpoint, c=app.mavlink.counters))
        run(peer, 2.5, signing_key=KEY)
        peer.result = got
    assert bad.result["sp"] == (0.0, 0.0)  # ignored
    assert bad.result["c"].rx_rejected_signature >= 1
    assert bad.of("COMMAND_ACK") == []
    assert good.result["sp"] == pytest.approx((0.0, math.radians(20)))
    assert good.of("COMMAND_ACK")[0].result == mavlink.MAV_RESULT_ACCEPTED
    # Telemetry is signed, and the keyed peer verified it.
    assert all(m._header.incompat_flags & mavlink.MAVLINK_IFLAG_SIGNED for m in bad.of("HEARTBEAT"))
    assert good.mav.signing.goodsig_count > 10 and good.mav.signing.badsig_count == 0


def test_manager_configure_and_pitchyaw_like_mavsdk():
    p = Peer(sysid=245, compid=190)
    other = (1, 1)
    # take_control: DO_GIMBAL_MANAGER_CONFIGURE with our ids, param7 the device id.
    p.at(
        200,
        lambda app, w: p.send(
            p.mav.command_long_encode(1, COMP_ID, 1001, 0, 245, 190, 245, 190, 0, 0, COMP_ID)
        ),
    )
    p.at(
        300,
        lambda app, w: p.send(
            p.mav.command_long_encode(
                1, COMP_ID, 1000, 0, -25, 0, math.nan, math.nan, 12, 0, COMP_ID
            )
        ),
    )
    # Someone else, not in control, is denied.
    p2 = mavlink.MAVLink(None, srcSystem=other[0], srcComponent=other[1])
    p.at(
        400,
        lambda app, w: p.end.write(
            p2.command_long_encode(
                1, COMP_ID, 1000, 0, 10, 0, math.nan, math.nan, 12, 0, COMP_ID
            ).pack(p2)
        ),
    )
    seen = {}
    p.at(500, lambda app, w: seen.update(sp=app.setpoint, mgr=app.mavlink.manager.primary))
    run(p, 3.0)
    acks = [(a.command, a.result) for a in p.of("COMMAND_ACK")]
    assert acks[:2] == [(1001, 0), (1000, 0)]
    assert seen["mgr"] == (245, 190) and seen["sp"] == pytest.approx((0.0, math.radians(25)))
    st = p.of("GIMBAL_MANAGER_STATUS")[-1]
    assert (st.primary_control_sysid, st.primary_control_compid) == (245, 190)
    assert st.gimbal_device_id == COMP_ID


def test_link_urls():
    with pytest.raises(LinkError, match="expected udpout:HOST:PORT"):
        open_link("udpout:localhost")
    with pytest.raises(LinkError, match="unknown link"):
        open_link("zmq:127.0.0.1:5")  # a scheme we do not speak (tcp: is tested on loopback)
    with pytest.raises(LinkError, match="/dev/nope"):
        open_link("/dev/nope:115200")
    t = open_link("udpin:127.0.0.1:0")
    assert t.read(100) == b""
    t.close()
    a, b = MemoryTransport.pair()
    a.capacity = 10
    b.write(b"x" * 11)
    assert a.read(100) == b"" and a.stats.rx_dropped_bytes == 11


def test_faults_make_heartbeat_critical_with_failure_flags_and_statustext():
    from skyline_sim.scenario import parse_scenario

    sc = parse_scenario(
        {
            "scenario": {"name": "f", "duration_s": 4.0, "seed": 1},
            "camera": {"enabled": False},
            "faults": [
                {"t_s": 1.5, "kind": "imu_silent", "duration_s": 1.2},
                {"t_s": 1.5, "kind": "servo_unplugged", "duration_s": 1.2},
            ],
        }
    )
    p = Peer()
    p.at(100, lambda app, w: app.set_mode("hold"))
    run_scenario(sc, duration_s=4.0, camera=False, mavlink=p.gimbal_end, on_tick=p.on_tick)
    hb = p.timed("HEARTBEAT")
    status = {round(t * 1e-9): m.system_status for t, m in hb}
    assert status[1] == mavlink.MAV_STATE_ACTIVE
    assert mavlink.MAV_STATE_CRITICAL in {s for t, s in status.items() if 2 <= t <= 3}
    assert status[max(status)] == mavlink.MAV_STATE_ACTIVE  # recovered
    flags = [
        m.failure_flags for t, m in p.timed("GIMBAL_DEVICE_ATTITUDE_STATUS") if 2.0e9 < t < 2.6e9
    ]
    want = (
        mavlink.GIMBAL_DEVICE_ERROR_FLAGS_COMMS_ERROR
        | mavlink.GIMBAL_DEVICE_ERROR_FLAGS_SOFTWARE_ERROR
    )
    assert flags and all(f & want == want for f in flags)
    assert any(f & mavlink.GIMBAL_DEVICE_ERROR_FLAGS_MOTOR_ERROR for f in flags)
    texts = [(s.severity, s.text) for s in p.of("STATUSTEXT")]
    assert (mavlink.MAV_SEVERITY_INFO, "mode stabilize -> hold") in texts
    assert any(sev == mavlink.MAV_SEVERITY_CRITICAL and t.startswith("health") for sev, t in texts)


def test_serial_link_over_a_pty():
    import os

    from firmware_app.telemetry.links import SerialTransport

    master, slave = os.openpty()
    try:
        t = open_link(f"{os.ttyname(slave)}:921600")
        assert isinstance(t, SerialTransport)
        t.write(b"\xfdhello")
        assert os.read(master, 100) == b"\xfdhello"
        os.write(master, b"abc")
        # The pty hands the bytes over asynchronously: poll (non-blocking reads) until
        # all three arrive or 5 s pass, rather than for a fixed number of spins.
        got = b""
        deadline = time.monotonic() + 5.0
        while len(got) < 3 and time.monotonic() < deadline:
            got += t.read(100)
            time.sleep(0.002)
        assert got == b"abc"
        t.close()
    finally:
        os.close(master)
        os.close(slave)


def test_cli_mavlink_settings_from_config(tmp_path, capsys):
    from skyline_gimbal.cli import main

    cfg = tmp_path / "c.toml"
    cfg.write_text('[mavlink]\nurl = "udpout:127.0.0.1:1"\nsigning_key = "pass"\nbogus = 1\n')
    assert main(["run", "--scenario", "hover", "--duration", "0.1", "--params", str(cfg)]) == 2
    assert "unknown setting 'bogus'" in capsys.readouterr().err
    cfg.write_text('[mavlink]\nurl = "tcp:x"\n')
    assert main(["run", "--scenario", "hover", "--duration", "0.1", "--params", str(cfg)]) == 2
    assert "bad TCP link 'tcp:x'" in capsys.readouterr().err
    log = tmp_path / "ok.mcap"
    cfg.write_text(f'[mavlink]\nurl = "udpout:127.0.0.1:9"\nsigning_key = "{"ab" * 32}"\n')
    args = ["run", "--scenario", "hover", "--duration", "2.5", "--no-camera", "--log", str(log)]
    assert main([*args, "--params", str(cfg)]) == 0
    assert any(m.topic == "/telemetry/mavlink" for m in read_log(log).messages)
