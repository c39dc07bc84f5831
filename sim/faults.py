"""Timed fault injection for HIL scenarios (`[[faults]] t_s, kind, duration_s, ...`).

Faults act in the emulated devices, where they happen in reality: a silent chip NACKs,
a reset chip goes quiet for 650 ms and comes back in CONFIG mode, a bad cable corrupts
CRCs. The firmware's responses are issue 7's; this module only makes the faults happen.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from firmware_app.drivers.dynamixel import HW_ERR_OVERLOAD
from sim.scenario import Fault, ScenarioError


@dataclass(frozen=True)
class FaultKind:
    doc: str
    keys: tuple[str, ...] = ()


FAULT_KINDS: dict[str, FaultKind] = {
    "imu_silent": FaultKind("BNO055 stops answering on the bus"),
    "imu_stuck": FaultKind("BNO055 data registers freeze"),
    "imu_garbage": FaultKind("BNO055 returns random bytes"),
    "imu_reset": FaultKind("BNO055 resets (650 ms silent, then CONFIG mode)"),
    "imu_gyro_bias": FaultKind("gyro bias step (deg_s, default 2 deg/s)", ("deg_s",)),
    "i2c_errors": FaultKind("every I2C transfer NACKs (OSError)"),
    "baro_silent": FaultKind("BMP280 stops answering"),
    "baro_spike": FaultKind("pressure offset (pa, default 500 Pa)", ("pa",)),
    "camera_blackout": FaultKind("frames are black"),
    "camera_frozen": FaultKind("the same frame repeats"),
    "servo_unplugged": FaultKind("servo (axis 0 roll, 1 pitch) disappears from the bus", ("axis",)),
    "servo_overload": FaultKind("servo raises Overload; Shutdown turns its torque off", ("axis",)),
    "servo_crc": FaultKind("servo status packets arrive with bad CRCs", ("axis",)),
    "servo_timeout": FaultKind("servo does not answer (timeouts)", ("axis",)),
}


def validate_faults(faults: tuple[Fault, ...], where: str) -> None:
    for f in faults:
        kind = FAULT_KINDS.get(f.kind)
        if kind is None:
            raise ScenarioError(
                f"{where}: unknown fault kind {f.kind!r} (known: {', '.join(FAULT_KINDS)})"
            )
        extra = {k for k, _ in f.params} - set(kind.keys)
        if extra:
            raise ScenarioError(f"{where}: fault {f.kind!r} takes no {sorted(extra)}")
        if f.t_s < 0 or f.duration_s < 0 or not math.isfinite(f.t_s + f.duration_s):
            raise ScenarioError(f"{where}: fault {f.kind!r} needs t_s, duration_s >= 0")


class FaultInjector:
    def __init__(self, world: Any, faults: tuple[Fault, ...]) -> None:
        validate_faults(faults, world.scenario.source or world.scenario.name)
        self.world = world
        self.faults = faults
        self._active = [False] * len(faults)
        self._done = [False] * len(faults)
        self.log: list[tuple[int, str, str]] = []  # (t_ns, kind, "start"|"end")

    def update(self, t_ns: int) -> None:
        t = t_ns * 1e-9
        for i, f in enumerate(self.faults):
            if self._done[i]:
                continue
            if not self._active[i] and t >= f.t_s:
                self._active[i] = True
                self._apply(f, True, t_ns)
                self.log.append((t_ns, f.kind, "start"))
                if f.duration_s == 0 and f.kind in ("imu_reset", "servo_overload", "imu_gyro_bias"):
                    self._done[i] = True  # one-shot or persistent
            elif self._active[i] and t >= f.t_s + f.duration_s:
                self._apply(f, False, t_ns)
                self._active[i] = False
                self._done[i] = True
                self.log.append((t_ns, f.kind, "end"))

    def _apply(self, f: Fault, on: bool, t_ns: int) -> None:
        w = self.world
        p = dict(f.params)
        axis = int(p.get("axis", 1))
        k = f.kind
        if k == "imu_silent":
            w.bno.silent = on
        elif k == "imu_stuck":
            w.bno.stuck = on
        elif k == "imu_garbage":
            w.bno.garbage = on
        elif k == "imu_reset" and on:
            w.bno.reset(t_ns)
        elif k == "imu_gyro_bias":
            w.bno.gyro_bias_step = np.full(3, math.radians(float(p.get("deg_s", 2.0)))) * on
        elif k == "i2c_errors":
            w.i2c.fail_reads = 10**9 if on else 0
        elif k == "baro_silent":
            w.bmp.silent = on
        elif k == "baro_spike":
            w.bmp.spike_pa = float(p.get("pa", 500.0)) if on else 0.0
        elif k == "camera_blackout" and w.camera is not None:
            w.camera.blackout = on
        elif k == "camera_frozen" and w.camera is not None:
            w.camera.frozen = on
        elif k == "servo_unplugged":
            w.servos[axis].unplugged = on
        elif k == "servo_overload" and on:
            w.servos[axis].hardware_error(HW_ERR_OVERLOAD)
        elif k == "servo_crc":
            w.servos[axis].corrupt_next = 10**9 if on else 0
        elif k == "servo_timeout":
            w.servos[axis].drop_next = 10**9 if on else 0
