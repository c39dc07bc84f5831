"""Dynamixel XM430 servos over Protocol 2.0 (OpenCR pass-through or U2D2), via dynamixel-sdk.

Takes a dynamixel-sdk `PortHandler` (or anything with its methods: the simulator's
in-process transport, or a real pty). Goal positions go out with GroupSyncWrite, present
velocity + position come back with one GroupSyncRead. Timeouts and CRC errors are counted,
never raised, and reported after `report_after` consecutive failures.
Control table: ROBOTIS e-Manual, XM430-W350 (Protocol 2.0).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from firmware_app.records import ServoCommand, ServoState

ADDR_OPERATING_MODE = 11
ADDR_TORQUE_ENABLE = 64
ADDR_HARDWARE_ERROR = 70
ADDR_POSITION_D = 80
ADDR_POSITION_I = 82
ADDR_POSITION_P = 84
ADDR_PROFILE_ACCELERATION = 108
ADDR_PROFILE_VELOCITY = 112
ADDR_GOAL_POSITION = 116
ADDR_PRESENT_VELOCITY = 128
ADDR_PRESENT_POSITION = 132
ADDR_PRESENT_VOLTAGE = 144
MODE_POSITION = 3

TICKS_PER_REV = 4096
RAD_PER_TICK = 2.0 * math.pi / TICKS_PER_REV
RPM_PER_UNIT = 0.229  # Present/Profile Velocity unit
RAD_S_PER_UNIT = RPM_PER_UNIT * 2.0 * math.pi / 60.0
VOLT_PER_UNIT = 0.1

# Hardware Error Status bits (addr 70)
HW_ERR_INPUT_VOLTAGE = 0x01
HW_ERR_OVERHEATING = 0x04
HW_ERR_ENCODER = 0x08
HW_ERR_SHOCK = 0x10
HW_ERR_OVERLOAD = 0x20


class DynamixelError(RuntimeError):
    pass


@dataclass
class DynamixelStats:
    writes: int = 0
    reads: int = 0
    timeouts: int = 0
    corrupt: int = 0
    other_errors: int = 0
    consecutive_failures: int = 0
    reported: int = 0


class DynamixelBus:
    """Two-axis bus: `ids[0]` drives roll, `ids[1]` pitch."""

    def __init__(
        self,
        port_handler: Any,
        ids: tuple[int, int] = (1, 2),
        baudrate: int = 1_000_000,
        *,
        center_ticks: tuple[int, int] = (2048, 2048),
        direction: tuple[int, int] = (1, 1),
        profile_velocity: int = 0,
        hw_error_every: int = 20,
        report_after: int = 5,
    ) -> None:
        import dynamixel_sdk as sdk

        self._sdk = sdk
        self.port = port_handler
        self.ids = tuple(ids)
        self.baudrate = baudrate
        self.center = center_ticks
        self.direction = direction
        self.profile_velocity = profile_velocity
        self.ph = sdk.PacketHandler(2.0)
        self.stats = DynamixelStats()
        self.hw_error = 0
        self.hw_error_axes = [0, 0]  # Hardware Error Status per axis (roll, pitch)
        self.reboots = 0
        self.voltage_v = 0.0
        self.torque_on = False
        self.hw_error_every = hw_error_every
        self.report_after = report_after
        self.fault_message: str | None = None
        self._sync_write = sdk.GroupSyncWrite(port_handler, self.ph, ADDR_GOAL_POSITION, 4)
        self._sync_read = sdk.GroupSyncRead(port_handler, self.ph, ADDR_PRESENT_VELOCITY, 8)
        for i in self.ids:
            self._sync_read.addParam(i)

    # ----- conversions ----------------------------------------------------------------------
    def angle_to_ticks(self, axis: int, angle_rad: float) -> int:
        t = self.center[axis] + self.direction[axis] * angle_rad / RAD_PER_TICK
        return int(round(min(TICKS_PER_REV - 1, max(0, t))))

    def ticks_to_angle(self, axis: int, ticks: int) -> float:
        return (ticks - self.center[axis]) * RAD_PER_TICK * self.direction[axis]

    # ----- init -----------------------------------------------------------------------------
    def open(self) -> None:
        sdk = self._sdk
        if hasattr(self.port, "openPort") and not getattr(self.port, "is_open", True):
            if not self.port.openPort():
                raise DynamixelError(f"cannot open Dynamixel port {self.port.getPortName()}")
        if hasattr(self.port, "setBaudRate") and not self.port.setBaudRate(self.baudrate):
            raise DynamixelError(f"cannot set baud rate {self.baudrate}")
        for i in self.ids:
            for _attempt in range(3):  # a servo may miss one ping while it boots
                model, res, err = self.ph.ping(self.port, i)
                if res == sdk.COMM_SUCCESS:
                    break
            if res != sdk.COMM_SUCCESS:
                raise DynamixelError(f"servo id {i} does not answer: {self.ph.getTxRxResult(res)}")
        for i in self.ids:
            self._write1(i, ADDR_TORQUE_ENABLE, 0)
            self._write1(i, ADDR_OPERATING_MODE, MODE_POSITION)
            self._write4(i, ADDR_PROFILE_VELOCITY, self.profile_velocity)
        self.set_torque(True)

    def _write1(self, dxl_id: int, addr: int, value: int) -> None:
        for _attempt in range(3):  # init only: retry a lost status packet
            res, err = self.ph.write1ByteTxRx(self.port, dxl_id, addr, value)
            if res == self._sdk.COMM_SUCCESS:
                break
        if res != self._sdk.COMM_SUCCESS or err:
            raise DynamixelError(f"servo {dxl_id} write @{addr} failed: {self._why(res, err)}")

    def _write4(self, dxl_id: int, addr: int, value: int) -> None:
        for _attempt in range(3):
            res, err = self.ph.write4ByteTxRx(self.port, dxl_id, addr, value)
            if res == self._sdk.COMM_SUCCESS:
                break
        if res != self._sdk.COMM_SUCCESS or err:
            raise DynamixelError(f"servo {dxl_id} write @{addr} failed: {self._why(res, err)}")

    def _why(self, res: int, err: int) -> str:
        if res != self._sdk.COMM_SUCCESS:
            return self.ph.getTxRxResult(res)
        return self.ph.getRxPacketError(err)

    def set_torque(self, on: bool) -> bool:
        ok = True
        for i in self.ids:
            res, err = self.ph.write1ByteTxRx(self.port, i, ADDR_TORQUE_ENABLE, 1 if on else 0)
            ok &= self._count(res)
        self.torque_on = on and ok
        return ok

    # ----- loop -----------------------------------------------------------------------------
    def write(self, cmd: ServoCommand) -> None:
        """Send both goal positions in one Sync Write (no status packet: broadcast)."""
        if cmd.torque_on != self.torque_on:
            self.set_torque(cmd.torque_on)
        if not cmd.torque_on:
            return
        sw = self._sync_write
        sw.clearParam()
        for axis, angle in enumerate((cmd.roll_rad, cmd.pitch_rad)):
            if not math.isfinite(angle):
                return  # the controller never sends this; refuse rather than guess
            t = self.angle_to_ticks(axis, angle)
            sw.addParam(self.ids[axis], list(t.to_bytes(4, "little")))
        self.stats.writes += 1
        # A broadcast write gets no reply: it proves nothing about the servos, so it must
        # not reset the failure count that the reads build up.
        self._count(sw.txPacket(), proves_link=False)

    def read_state(self) -> ServoState | None:
        sdk = self._sdk
        self.stats.reads += 1
        if self.hw_error_every and self.stats.reads % self.hw_error_every == 0:
            self._poll_hw_error()
        res = self._sync_read.txRxPacket()
        if not self._count(res):
            return None
        vals = []
        for axis, i in enumerate(self.ids):
            if not self._sync_read.isAvailable(i, ADDR_PRESENT_VELOCITY, 8):
                self._count(sdk.COMM_RX_CORRUPT)
                return None
            vel = _signed32(self._sync_read.getData(i, ADDR_PRESENT_VELOCITY, 4))
            pos = _signed32(self._sync_read.getData(i, ADDR_PRESENT_POSITION, 4))
            vals.append(
                (self.ticks_to_angle(axis, pos), vel * RAD_S_PER_UNIT * self.direction[axis])
            )
        return ServoState(
            t_ns=0,
            roll_rad=vals[0][0],
            pitch_rad=vals[1][0],
            roll_vel_rad_s=vals[0][1],
            pitch_vel_rad_s=vals[1][1],
            hw_error=self.hw_error,
            voltage_v=self.voltage_v,
        )

    def _poll_hw_error(self) -> None:
        err_all = 0
        for axis, i in enumerate(self.ids):
            value, res, _err = self.ph.read1ByteTxRx(self.port, i, ADDR_HARDWARE_ERROR)
            if self._count(res):
                self.hw_error_axes[axis] = value
                err_all |= value
        v, res, _ = self.ph.read2ByteTxRx(self.port, self.ids[0], ADDR_PRESENT_VOLTAGE)
        if self._count(res):
            self.voltage_v = v * VOLT_PER_UNIT
        self.hw_error = err_all

    def reboot(self, axis: int) -> bool:
        """Protocol 2.0 REBOOT of one servo: the only way to clear its Hardware Error Status
        (e-Manual). The servo restarts with RAM at defaults (torque off): call `restore`
        once it is back (the app waits SRV_REBOOT_S)."""
        res, _err = self.ph.reboot(self.port, self.ids[axis])
        ok = self._count(res)
        if ok:
            self.reboots += 1
        return ok

    def restore(self, axis: int) -> bool:
        """After a reboot: profile velocity and torque as before; re-read the error status."""
        dxl_id = self.ids[axis]
        try:
            self._write4(dxl_id, ADDR_PROFILE_VELOCITY, self.profile_velocity)
            self._write1(dxl_id, ADDR_TORQUE_ENABLE, 1 if self.torque_on else 0)
        except DynamixelError:
            return False
        self._poll_hw_error()
        return self.hw_error_axes[axis] == 0

    def _count(self, res: int, proves_link: bool = True) -> bool:
        sdk = self._sdk
        if res == sdk.COMM_SUCCESS:
            if proves_link:
                self.stats.consecutive_failures = 0
            return True
        if res == sdk.COMM_RX_TIMEOUT:
            self.stats.timeouts += 1
        elif res == sdk.COMM_RX_CORRUPT:
            self.stats.corrupt += 1
        else:
            self.stats.other_errors += 1
        self.stats.consecutive_failures += 1
        if self.stats.consecutive_failures == self.report_after:
            self.stats.reported += 1
            self.fault_message = (
                f"servo bus: {self.stats.consecutive_failures} consecutive failures "
                f"(last: {self.ph.getTxRxResult(res)})"
            )
        return False

    @property
    def healthy(self) -> bool:
        return self.stats.consecutive_failures < self.report_after and self.hw_error == 0

    def close(self) -> None:
        try:
            self.set_torque(False)
        finally:
            if hasattr(self.port, "closePort") and getattr(self.port, "is_open", False):
                self.port.closePort()


def open_port(device: str) -> Any:
    """A dynamixel-sdk `PortHandler` on `device` whose reads wait for the reply in
    `select()` instead of polling.

    The SDK opens the port non-blocking (pyserial `timeout=0`) and its `rxPacket` calls
    `readPort` in a loop until the status packet is complete or the packet timeout
    (~34 ms) passes: a busy-wait that holds the CPU and the GIL for the whole round trip.
    Measured over a pty with the emulator in another process (a write + a Sync Read of
    two servos): 790-900 µs of CPU per transaction polling, 370-380 µs waiting, same wall
    time and no reply lost. The waiting version sleeps with the GIL released until bytes
    arrive or the packet's deadline passes; the SDK's timeout logic is unchanged, except
    that it reads the monotonic clock (the SDK's `time.time()` jumps with NTP)."""
    import select

    import dynamixel_sdk as sdk

    from firmware_app.clock import perf_ns

    class WaitingPortHandler(sdk.PortHandler):
        def getCurrentTime(self) -> float:  # noqa: N802 (SDK API), ms
            return perf_ns() / 1e6

        def readPort(self, length: int):  # noqa: N802 (SDK API)
            data = self.ser.read(length)
            if data or length <= 0:
                return data
            left_ms = self.packet_timeout - self.getTimeSinceStart()
            if left_ms > 0:
                select.select([self.ser.fileno()], [], [], left_ms / 1000.0)
            return self.ser.read(length)

    return WaitingPortHandler(device)


def _signed32(v: int) -> int:
    return v - (1 << 32) if v & 0x8000_0000 else v
