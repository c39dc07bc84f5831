"""Dynamixel XM430-W350 emulator, Protocol 2.0 (ROBOTIS e-Manual), several servos on a bus.

Packets FF FF FD 00 | ID | LEN_L LEN_H | INST | PARAMS | CRC_L CRC_H, CRC-16 polynomial 0x8005
(the e-Manual's CRC table), header byte stuffing (FF FF FD → FF FF FD FD). Instructions:
PING, READ, WRITE, REBOOT, SYNC READ, SYNC WRITE. Status packets carry the error byte; its
bit 7 (alert) is set while Hardware Error Status is non-zero.

Transports: `SimPortHandler` (in-process, PortHandler-compatible, deterministic) and
`PtyBridge` (a real pseudo-terminal, for the unmodified dynamixel-sdk PortHandler).
The servo output follows Goal Position through the MuJoCo position actuator, limited by
Profile Velocity, with a small backlash.
"""

from __future__ import annotations

import math
import os
import struct
import threading
from typing import Any

from firmware_app.drivers.dynamixel import (
    ADDR_GOAL_POSITION,
    ADDR_HARDWARE_ERROR,
    ADDR_PRESENT_POSITION,
    ADDR_PRESENT_VELOCITY,
    ADDR_PRESENT_VOLTAGE,
    ADDR_PROFILE_VELOCITY,
    ADDR_TORQUE_ENABLE,
    RAD_PER_TICK,
    RAD_S_PER_UNIT,
)

INST_PING, INST_READ, INST_WRITE, INST_REBOOT = 0x01, 0x02, 0x03, 0x08
INST_SYNC_READ, INST_SYNC_WRITE, INST_STATUS = 0x82, 0x83, 0x55
ERR_RESULT_FAIL, ERR_INSTRUCTION, ERR_CRC, ERR_DATA_RANGE = 0x01, 0x02, 0x03, 0x04
ERR_DATA_LENGTH, ERR_DATA_LIMIT, ERR_ACCESS, ERR_ALERT = 0x05, 0x06, 0x07, 0x80
BROADCAST = 0xFE
TABLE_SIZE = 147
MODEL_XM430_W350 = 1020

# (address, size, initial value, writable) for the fields the emulator knows.
_TABLE = {
    0: (2, MODEL_XM430_W350, False),
    6: (1, 48, False),
    7: (1, 1, True),
    8: (1, 3, True),
    9: (1, 250, True),
    10: (1, 0, True),
    11: (1, 3, True),
    13: (1, 2, True),
    31: (1, 80, True),
    32: (2, 160, True),
    34: (2, 95, True),
    36: (2, 885, True),
    44: (4, 200, True),
    48: (4, 4095, True),
    52: (4, 0, True),
    63: (1, 52, True),
    64: (1, 0, True),
    65: (1, 0, True),
    68: (1, 2, True),
    70: (1, 0, False),
    76: (2, 1920, True),
    78: (2, 100, True),
    80: (2, 0, True),
    82: (2, 0, True),
    84: (2, 800, True),
    88: (2, 0, True),
    90: (2, 0, True),
    98: (1, 0, True),
    100: (2, 885, True),
    102: (2, 1193, True),
    104: (4, 0, True),
    108: (4, 0, True),
    112: (4, 0, True),
    116: (4, 2048, True),
    120: (2, 0, False),
    122: (1, 0, False),
    123: (1, 0, False),
    124: (2, 0, False),
    126: (2, 0, False),
    128: (4, 0, False),
    132: (4, 2048, False),
    136: (4, 0, False),
    140: (4, 0, False),
    144: (2, 120, False),
    146: (1, 30, False),
}
EEPROM_END = 64  # addresses below are writable only with torque off


def _crc_table() -> list[int]:
    table = []
    for i in range(256):
        crc = i << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x8005) if crc & 0x8000 else (crc << 1)
        table.append(crc & 0xFFFF)
    return table


_CRC = _crc_table()


def crc16(data: bytes | bytearray) -> int:
    crc = 0
    for b in data:
        crc = ((crc << 8) ^ _CRC[((crc >> 8) ^ b) & 0xFF]) & 0xFFFF
    return crc


def stuff(payload: bytes) -> bytes:
    out = bytearray()
    i = 0
    while i < len(payload):
        out.append(payload[i])
        if len(out) >= 3 and out[-3:] == b"\xff\xff\xfd":
            out.append(0xFD)
        i += 1
    return bytes(out)


def unstuff(payload: bytes) -> bytes:
    out = bytearray()
    i = 0
    while i < len(payload):
        out.append(payload[i])
        if (
            len(out) >= 3
            and out[-3:] == b"\xff\xff\xfd"
            and i + 1 < len(payload)
            and payload[i + 1] == 0xFD
        ):
            i += 1  # drop the stuffing byte
        i += 1
    return bytes(out)


def build_packet(dxl_id: int, inst: int, params: bytes) -> bytes:
    body = stuff(bytes([inst]) + params)
    length = len(body) + 2
    pkt = bytearray(b"\xff\xff\xfd\x00") + bytes([dxl_id, length & 0xFF, length >> 8]) + body
    c = crc16(pkt)
    return bytes(pkt + bytes([c & 0xFF, c >> 8]))


class Xm430:
    """One servo's control table and output state."""

    def __init__(self, dxl_id: int, backlash_rad: float = math.radians(0.15)) -> None:
        self.table = bytearray(TABLE_SIZE)
        for addr, (size, value, _w) in _TABLE.items():
            self.table[addr : addr + size] = int(value).to_bytes(size, "little", signed=value < 0)
        self.table[7] = dxl_id
        self.backlash_rad = backlash_rad
        self.target_rad = 0.0  # profile-limited target sent to the physics
        self._last_dir = 0
        self.unplugged = False
        self.corrupt_next = 0  # fault injection: corrupt the next N status packets
        self.drop_next = 0  # fault injection: do not answer the next N packets

    @property
    def id(self) -> int:
        return self.table[7]

    def get(self, addr: int) -> int:
        size = _TABLE[addr][0]
        return int.from_bytes(self.table[addr : addr + size], "little", signed=size == 4)

    def set(self, addr: int, value: int) -> None:
        size = _TABLE[addr][0]
        self.table[addr : addr + size] = int(value).to_bytes(size, "little", signed=size == 4)

    @property
    def torque(self) -> bool:
        return bool(self.table[ADDR_TORQUE_ENABLE])

    def error_byte(self) -> int:
        return ERR_ALERT if self.table[ADDR_HARDWARE_ERROR] else 0

    def write(self, addr: int, data: bytes) -> int:
        """Write `data` at `addr`; returns a Protocol 2.0 error number (0 = ok)."""
        if addr + len(data) > TABLE_SIZE:
            return ERR_DATA_LENGTH
        fld = _TABLE.get(addr)
        if fld is None:
            return ERR_ACCESS
        if len(data) < fld[0]:
            return ERR_DATA_LENGTH
        a = addr
        while a < addr + len(data):
            f = _TABLE.get(a)
            if f is None or not f[2]:
                return ERR_ACCESS
            if a < EEPROM_END and self.torque:
                return ERR_ACCESS  # EEPROM is locked while torque is on
            a += f[0]
        if addr == ADDR_GOAL_POSITION:
            goal = int.from_bytes(data[:4], "little", signed=True)
            if not (self.get(52) <= goal <= self.get(48)):
                return ERR_DATA_LIMIT
        if addr == ADDR_TORQUE_ENABLE and data[0] and self.table[ADDR_HARDWARE_ERROR]:
            return ERR_RESULT_FAIL  # torque cannot be enabled while a hardware error stands
        self.table[addr : addr + len(data)] = data
        return 0

    def update(
        self, dt_s: float, joint_rad: float, joint_vel: float, center: int, direction: int
    ) -> float:
        """Advance the output target one step; refresh present values. Returns the target."""
        goal_ticks = self.get(ADDR_GOAL_POSITION)
        goal_rad = (goal_ticks - center) * RAD_PER_TICK * direction
        pv = self.get(ADDR_PROFILE_VELOCITY)
        vmax = pv * RAD_S_PER_UNIT if pv > 0 else math.inf
        step = goal_rad - self.target_rad
        if abs(step) > vmax * dt_s:
            step = math.copysign(vmax * dt_s, step)
        self.target_rad += step
        if step != 0.0:
            d = 1 if step > 0 else -1
            self._last_dir = d
        # Backlash: the output lags the motor by half the dead band in the direction of travel.
        out = self.target_rad - 0.5 * self.backlash_rad * self._last_dir
        ticks = center + direction * joint_rad / RAD_PER_TICK
        self.set(ADDR_PRESENT_POSITION, int(round(ticks)))
        self.set(ADDR_PRESENT_VELOCITY, int(round(direction * joint_vel / RAD_S_PER_UNIT)))
        self.set(ADDR_PRESENT_VOLTAGE, 120)
        self.table[122] = 1 if abs(goal_rad - joint_rad) > 2 * RAD_PER_TICK else 0
        return out

    def hardware_error(self, bits: int) -> None:
        """Raise Hardware Error Status bits; Shutdown (addr 63) turns torque off (e-Manual)."""
        self.table[ADDR_HARDWARE_ERROR] |= bits
        if bits & self.table[63]:
            self.table[ADDR_TORQUE_ENABLE] = 0

    def reboot(self) -> None:
        self.table[ADDR_HARDWARE_ERROR] = 0
        self.table[ADDR_TORQUE_ENABLE] = 0


class DynamixelBusEmulator:
    """Bytes in, status packets out. Addresses several Xm430 by id."""

    def __init__(self, servos: list[Xm430]) -> None:
        self.servos = {s.id: s for s in servos}
        self.rx_errors = 0
        self.packets = 0
        self._buf = bytearray()

    def feed(self, data: bytes) -> bytes:
        """Process host bytes; returns the bytes the servos answer (possibly nothing)."""
        self._buf += data
        out = bytearray()
        while True:
            i = self._buf.find(b"\xff\xff\xfd\x00")
            if i < 0:
                del self._buf[: max(0, len(self._buf) - 3)]
                return bytes(out)
            if i:
                del self._buf[:i]
            if len(self._buf) < 7:
                return bytes(out)
            length = self._buf[5] | (self._buf[6] << 8)
            total = 7 + length
            if len(self._buf) < total:
                return bytes(out)
            pkt = bytes(self._buf[:total])
            del self._buf[:total]
            self.packets += 1
            if crc16(pkt[:-2]) != (pkt[-2] | (pkt[-1] << 8)):
                self.rx_errors += 1
                dxl_id = pkt[4]
                if dxl_id in self.servos:
                    out += self._status(self.servos[dxl_id], ERR_CRC, b"")
                continue
            out += self._handle(pkt[4], unstuff(pkt[7:-2]))

    def _status(self, s: Xm430, err: int, params: bytes) -> bytes:
        if s.unplugged:
            return b""
        if s.drop_next > 0:
            s.drop_next -= 1
            return b""
        pkt = build_packet(s.id, INST_STATUS, bytes([err | s.error_byte()]) + params)
        if s.corrupt_next > 0:
            s.corrupt_next -= 1
            pkt = pkt[:-1] + bytes([pkt[-1] ^ 0x5A])
        return pkt

    def _handle(self, dxl_id: int, body: bytes) -> bytes:
        inst, p = body[0], body[1:]
        if inst == INST_SYNC_WRITE:
            if len(p) < 4:
                return b""
            addr, size = struct.unpack_from("<HH", p)
            k = 4
            while k + 1 + size <= len(p):
                s = self.servos.get(p[k])
                if s is not None and not s.unplugged:
                    s.write(addr, bytes(p[k + 1 : k + 1 + size]))
                k += 1 + size
            return b""
        if inst == INST_SYNC_READ:
            if len(p) < 4:
                return b""
            addr, size = struct.unpack_from("<HH", p)
            out = bytearray()
            for sid in p[4:]:
                s = self.servos.get(sid)
                if s is not None:
                    out += self._status(s, 0, bytes(s.table[addr : addr + size]))
            return bytes(out)
        targets = list(self.servos.values()) if dxl_id == BROADCAST else [self.servos.get(dxl_id)]
        out = bytearray()
        for s in targets:
            if s is None or s.unplugged:
                continue
            if inst == INST_PING:
                params = struct.pack("<HB", s.get(0), s.table[6])
                out += self._status(s, 0, params)
            elif inst == INST_READ:
                addr, size = struct.unpack_from("<HH", p)
                if addr + size > TABLE_SIZE:
                    out += self._status(s, ERR_DATA_LENGTH, b"")
                else:
                    out += self._status(s, 0, bytes(s.table[addr : addr + size]))
            elif inst == INST_WRITE:
                addr = struct.unpack_from("<H", p)[0]
                err = s.write(addr, bytes(p[2:]))
                if dxl_id != BROADCAST:
                    out += self._status(s, err, b"")
            elif inst == INST_REBOOT:
                s.reboot()
                out += self._status(s, 0, b"")
            else:
                out += self._status(s, ERR_INSTRUCTION, b"")
        return bytes(out)


class SimPortHandler:
    """dynamixel-sdk PortHandler look-alike over the in-process emulator (deterministic).

    Replies are produced synchronously when a packet is written, so `isPacketTimeout()` is
    True exactly when the servo did not answer: no wall-clock waits, no flakiness."""

    def __init__(self, bus: DynamixelBusEmulator, port_name: str = "sim:dxl") -> None:
        self.bus = bus
        self.port_name = port_name
        self.is_open = False
        self.is_using = False
        self.baudrate = 1_000_000
        self._rx = bytearray()
        self.tx_time_per_byte = 0.0

    def openPort(self) -> bool:  # noqa: N802 (dynamixel-sdk API names)
        self.is_open = True
        return True

    def closePort(self) -> None:  # noqa: N802
        self.is_open = False

    def clearPort(self) -> None:  # noqa: N802
        self._rx.clear()

    def setPortName(self, name: str) -> None:  # noqa: N802
        self.port_name = name

    def getPortName(self) -> str:  # noqa: N802
        return self.port_name

    def setBaudRate(self, baudrate: int) -> bool:  # noqa: N802
        self.baudrate = baudrate
        return True

    def getBaudRate(self) -> int:  # noqa: N802
        return self.baudrate

    def getBytesAvailable(self) -> int:  # noqa: N802
        return len(self._rx)

    def readPort(self, length: int) -> bytes:  # noqa: N802
        out = bytes(self._rx[:length])
        del self._rx[:length]
        return out

    def writePort(self, packet) -> int:  # noqa: N802
        data = bytes(packet)
        self._rx += self.bus.feed(data)
        return len(data)

    def setPacketTimeout(self, packet_length: int) -> None:  # noqa: N802
        pass

    def setPacketTimeoutMillis(self, msec: float) -> None:  # noqa: N802
        pass

    def isPacketTimeout(self) -> bool:  # noqa: N802
        return len(self._rx) == 0


class PtyBridge:
    """Serves an emulator on a real pseudo-terminal: open `slave_name` with the real driver
    (dynamixel-sdk's PortHandler, pyserial for the BNO055's UART). `bus.feed(bytes)`
    returns the reply bytes; a thread moves them; stop() ends it. Bridges of one world can
    share a lock, held also while the world touches the emulators."""

    def __init__(self, bus: Any, lock: threading.Lock | None = None, name: str = "pty") -> None:
        import tty

        self.bus = bus
        self.master_fd, slave_fd = os.openpty()
        tty.setraw(slave_fd)
        self.slave_name = os.ttyname(slave_fd)
        self._slave_fd = slave_fd  # kept open so the pty stays up
        self._lock = lock or threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        import select

        while not self._stop.is_set():
            r, _, _ = select.select([self.master_fd], [], [], 0.05)
            if not r:
                continue
            try:
                data = os.read(self.master_fd, 4096)
            except OSError:
                return
            with self._lock:
                reply = self.bus.feed(data)
            if reply:
                os.write(self.master_fd, reply)

    def locked(self) -> threading.Lock:
        """Hold this while touching the emulated servos from another thread."""
        return self._lock

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=1.0)
        for fd in (self.master_fd, self._slave_fd):
            try:
                os.close(fd)
            except OSError:
                pass
