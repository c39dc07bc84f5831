import math
import time

import pytest

from firmware_app.drivers.dynamixel import (
    ADDR_HARDWARE_ERROR,
    HW_ERR_OVERLOAD,
    DynamixelBus,
    DynamixelError,
    open_port,
)
from firmware_app.records import ServoCommand
from skyline_sim.devices.dynamixel import (
    DynamixelBusEmulator,
    PtyBridge,
    SimPortHandler,
    Xm430,
    build_packet,
    crc16,
    stuff,
    unstuff,
)


def test_crc16_matches_the_emanual_example():
    # e-Manual Protocol 2.0 ping example: FF FF FD 00 01 03 00 01 → CRC 0x4E19 (19 4E).
    pkt = bytes.fromhex("FFFFFD0001030001")
    assert crc16(pkt) == 0x4E19
    assert build_packet(1, 0x01, b"") == bytes.fromhex("FFFFFD000103000119 4E".replace(" ", ""))


def test_byte_stuffing_round_trip():
    raw = bytes.fromhex("FFFFFD01FFFFFDFF")
    s = stuff(raw)
    assert s.count(b"\xff\xff\xfd\xfd") == 2 and unstuff(s) == raw


def _bus(port=None):
    servos = [Xm430(1), Xm430(2)]
    emu = DynamixelBusEmulator(servos)
    port = port or SimPortHandler(emu)
    drv = DynamixelBus(port, (1, 2))
    drv.open()
    return servos, emu, drv


def _follow(servos):
    """Let the emulated servos reach their goals (the physics does this in HIL)."""
    for s in servos:
        s.set(132, s.get(116))


def test_sync_write_and_read_round_trip_inprocess():
    servos, emu, drv = _bus()
    assert all(s.torque for s in servos)
    drv.write(ServoCommand(0, math.radians(10.0), math.radians(-20.0)))
    assert servos[0].get(116) == 2048 + round(math.radians(10) / (2 * math.pi / 4096))
    _follow(servos)
    st = drv.read_state()
    assert st.roll_rad == pytest.approx(math.radians(10.0), abs=2 * math.pi / 4096)
    assert st.pitch_rad == pytest.approx(math.radians(-20.0), abs=2 * math.pi / 4096)


@pytest.mark.parametrize("handler", ["sdk", "waiting"])
def test_sync_write_and_read_round_trip_over_a_real_pty(handler):
    import dynamixel_sdk

    emu = DynamixelBusEmulator([Xm430(1), Xm430(2)])
    bridge = PtyBridge(emu)
    try:
        if handler == "sdk":
            port = dynamixel_sdk.PortHandler(bridge.slave_name)
        else:
            port = open_port(bridge.slave_name)
        drv = DynamixelBus(port, (1, 2))
        drv.open()
        drv.write(ServoCommand(0, math.radians(5.0), math.radians(7.5)))
        servos = list(emu.servos.values())
        deadline = time.monotonic() + 2.0  # the bridge thread handles the broadcast write
        while servos[1].get(116) == 2048 and time.monotonic() < deadline:
            time.sleep(0.005)
        with bridge.locked():
            _follow(servos)
        for _ in range(20):  # the SDK's wall-clock timeouts can expire on a loaded machine
            st = drv.read_state()
            if st is not None:
                break
        assert st is not None
        assert st.roll_rad == pytest.approx(math.radians(5.0), abs=2 * math.pi / 4096)
        assert st.pitch_rad == pytest.approx(math.radians(7.5), abs=2 * math.pi / 4096)
        drv.close()
    finally:
        bridge.stop()


def test_waiting_port_times_out_on_a_silent_servo_and_recovers():
    """The select() wait honours the SDK's packet deadline: a servo that does not answer
    is a counted timeout (not a hang), and the next transaction goes through."""
    emu = DynamixelBusEmulator([Xm430(1), Xm430(2)])
    bridge = PtyBridge(emu)
    try:
        drv = DynamixelBus(open_port(bridge.slave_name), (1, 2))
        drv.open()
        servos = list(emu.servos.values())
        with bridge.locked():
            servos[1].drop_next = 1
        t0 = time.monotonic()
        assert drv.read_state() is None
        assert time.monotonic() - t0 < 1.0  # the packet timeout is ~34 ms
        assert drv.stats.timeouts + drv.stats.corrupt >= 1
        for _ in range(20):
            st = drv.read_state()
            if st is not None:
                break
        assert st is not None
        drv.close()
    finally:
        bridge.stop()


def test_bad_crc_and_truncated_replies_are_counted_and_survived():
    servos, emu, drv = _bus()
    servos[1].corrupt_next = 3
    assert drv.read_state() is None
    assert drv.stats.corrupt + drv.stats.timeouts >= 1
    servos[0].drop_next = 1  # no answer: a timeout
    assert drv.read_state() is None
    for _ in range(5):
        if drv.read_state() is not None:
            break
    assert drv.read_state() is not None
    assert drv.stats.consecutive_failures == 0


def test_consecutive_failures_are_reported():
    servos, emu, drv = _bus()
    servos[1].unplugged = True
    for _ in range(6):
        assert drv.read_state() is None
    assert drv.stats.reported == 1 and "consecutive failures" in drv.fault_message
    assert not drv.healthy


def test_hardware_error_is_surfaced_and_torque_drops():
    servos, emu, drv = _bus()
    servos[0].hardware_error(HW_ERR_OVERLOAD)
    assert not servos[0].torque  # Shutdown register: overload turns torque off
    for _ in range(drv.hw_error_every):
        drv.read_state()
    assert drv.hw_error & HW_ERR_OVERLOAD and not drv.healthy
    assert servos[0].table[ADDR_HARDWARE_ERROR] == HW_ERR_OVERLOAD


def test_missing_servo_at_open_is_a_clear_error():
    emu = DynamixelBusEmulator([Xm430(1)])
    with pytest.raises(DynamixelError, match="servo id 2 does not answer"):
        DynamixelBus(SimPortHandler(emu), (1, 2)).open()


def test_eeprom_locked_with_torque_on_and_goal_limits():
    s = Xm430(1)
    s.write(64, b"\x01")
    assert s.write(11, b"\x03") == 0x07  # access error
    assert s.write(116, (5000).to_bytes(4, "little")) == 0x06  # beyond max position limit
