"""In-process I2C bus with smbus2.SMBus's method names, routing to register devices.

A missing address, a device in reset or an injected fault raises OSError(EREMOTEIO), the
error Linux's i2c-dev returns for a NACK, so the real drivers see what they would see."""

from __future__ import annotations

import errno
from typing import Protocol


class I2cDevice(Protocol):
    def read_regs(self, reg: int, n: int) -> bytes: ...

    def write_reg(self, reg: int, value: int) -> None: ...


class SimI2cBus:
    def __init__(self) -> None:
        self.devices: dict[int, I2cDevice] = {}
        self.fail_reads = 0  # fault injection: the next N transfers NACK
        self.transfers = 0

    def attach(self, address: int, device: I2cDevice) -> None:
        self.devices[address] = device

    def _dev(self, address: int) -> I2cDevice:
        self.transfers += 1
        if self.fail_reads > 0:
            self.fail_reads -= 1
            raise OSError(errno.EREMOTEIO, "Remote I/O error (injected)")
        dev = self.devices.get(address)
        if dev is None:
            raise OSError(errno.EREMOTEIO, f"Remote I/O error (no device at 0x{address:02X})")
        return dev

    # smbus2.SMBus API subset
    def read_byte_data(self, i2c_addr: int, register: int, force: bool | None = None) -> int:
        return self._dev(i2c_addr).read_regs(register, 1)[0]

    def read_i2c_block_data(
        self, i2c_addr: int, register: int, length: int, force=None
    ) -> list[int]:
        if not 1 <= length <= 32:
            raise ValueError("Desired block length over 32 bytes")
        return list(self._dev(i2c_addr).read_regs(register, length))

    def write_byte_data(self, i2c_addr: int, register: int, value: int, force=None) -> None:
        self._dev(i2c_addr).write_reg(register, value & 0xFF)

    def write_i2c_block_data(
        self, i2c_addr: int, register: int, data: list[int], force=None
    ) -> None:
        dev = self._dev(i2c_addr)
        for i, b in enumerate(data):
            dev.write_reg(register + i, b & 0xFF)

    def close(self) -> None:
        pass
